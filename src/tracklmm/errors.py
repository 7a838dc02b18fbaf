"""One exception type for bad user input, rendered by the CLI as a single line."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input that the user can fix: names the file and the field that is wrong."""

    def __init__(self, message: str, *, file: str | Path | None = None, field: str | None = None):
        self.message = message
        self.file = str(file) if file is not None else None
        self.field = field
        super().__init__(self.render())

    def render(self) -> str:
        where = ": ".join(part for part in (self.file, self.field) if part)
        return f"{where}: {self.message}" if where else self.message


class StageFailure(Exception):
    """A stage that could not finish for a reason outside the input (training out of restarts, a
    full disk): one sentence that says what happened and what was kept."""

    def render(self) -> str:
        return str(self)
