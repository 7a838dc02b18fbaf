"""Owned outputs: a stage replaces only what it wrote itself, and never leaves half an output.

Every writer (stages, the evaluation command, the report, bench) opens its outputs as one
transaction::

    with StageOutputs("tracking", [Output("tracking.out_dir", path, DIRECTORY), ...]) as outs:
        write_json(outs["tracking.out_dir"] / "tracks.json", ...)   # staged siblings
    # here every output has been swapped in, or none has

On entry (before any work): a lock beside each output (a second run fails at once, naming the
holder), leftovers of a killed run of the same stage repaired, everything already at an output
path checked to be this stage's own (a directory carries our marker naming the stage; a file is
of the kind the stage writes) and the old output checked removable, staged siblings created
(the probe that the place is writable). On a clean exit the swap: per output, the old one is
renamed aside and the new one renamed in; a transaction record beside the outputs says how far
the swap got, so a run killed at any point is rolled back (or, once committed, forward) by the
next run of the stage; only then are the old ones deleted. On an exception nothing at an output
path changes and the staged siblings go.

Siblings are named ``.<name>.tracklmm-<what>`` (ignored by git and DVC): ``-lock``, and per
transaction ``-<txn>.new`` (staged), ``-<txn>.old`` (moved aside) and ``-<txn>.txn`` (the record).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import secrets
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from tracklmm.errors import InputError, StageFailure

MARKER = ".tracklmm-output.json"
TAG = ".tracklmm-"
REPORT_HEADER = "<!-- written by the tracklmm report stage; every run replaces this file -->"


@dataclass(frozen=True)
class Kind:
    """What a stage writes at an output path, and how to recognise one it wrote before."""

    name: str
    suffix: str | None  # a file output's suffix; None for a directory
    recognise: Callable[[Path], bool] | None = None

    @property
    def is_directory(self) -> bool:
        return self.suffix is None


def _json(path: Path):
    try:
        with open(path, encoding="utf-8") as handle:
            return json.load(handle)
    except (OSError, ValueError):
        return None


def _first_line(path: Path, size: int = 4096) -> bytes:
    try:
        with open(path, "rb") as handle:
            return handle.read(size).split(b"\n", 1)[0]
    except OSError:
        return b""


DIRECTORY = Kind("output directory", None)
# Every metrics file the stages write is a JSON object labelled with its data (synthetic or not).
METRICS = Kind(
    "metrics JSON (an object with 'synthetic_world')",
    ".json",
    lambda p: isinstance(data := _json(p), dict) and "synthetic_world" in data,
)
# A records file can be large: recognised by how our writer starts it (a list of objects, id first).
RECORDS = Kind(
    "JSON list of records", ".json", lambda p: _first_line(p, 64).replace(b" ", b"")[:7] in (b"[]", b'[{"id":')
)
MARKDOWN_REPORT = Kind("tracklmm Markdown report", ".md", lambda p: _first_line(p) == REPORT_HEADER.encode())
PNG = Kind("PNG image", ".png", lambda p: _first_line(p, 8) == b"\x89PNG\r")


def csv_with_header(header: list[str]) -> Kind:
    line = ",".join(header).encode()
    return Kind(f"CSV with header {line.decode()}", ".csv", lambda p: _first_line(p).rstrip(b"\r") == line)


def markdown_titled(title_prefix: str) -> Kind:
    return Kind(
        f"Markdown starting {title_prefix!r}", ".md", lambda p: _first_line(p).startswith(title_prefix.encode())
    )


def json_object_with(*keys: str) -> Kind:
    return Kind(
        f"JSON object with {', '.join(map(repr, keys))}",
        ".json",
        lambda p: isinstance(data := _json(p), dict) and all(k in data for k in keys),
    )


@dataclass(frozen=True)
class Output:
    key: str  # the params key (or option) that names the path: every message names it
    path: Path
    kind: Kind


class Interrupted(BaseException):
    """SIGTERM, raised like KeyboardInterrupt so that cleanup runs and no ``except Exception`` eats it."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def sibling(path: Path, what: str) -> Path:
    return path.parent / f".{path.name}{TAG}{what}"


def _absolute(path: Path) -> Path:
    return Path(os.path.abspath(path))


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


# ----------------------------------------------------------------------------------- locking
class _Lock:
    """An exclusive ``flock`` on ``.<name>.tracklmm-lock`` holding the owner's pid; removed on release."""

    def __init__(self, output: Output, stage: str):
        self.path = sibling(_absolute(output.path), "lock")
        while True:
            fd = _try_lock(self.path, create_error=True)
            if fd is None:
                try:
                    holder = self.path.read_text(errors="replace").strip() or "another process"
                except FileNotFoundError:
                    continue  # released meanwhile: try again
                raise StageFailure(
                    f"{output.key}: {output.path} is being written by {holder}; wait for it "
                    "to finish (two runs of a stage never share outputs)"
                )
            try:  # the file we locked may have been removed by the holder that just released it
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"process {os.getpid()} ({stage})".encode())
        self.fd = fd

    def release(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self.fd)


def _try_lock(path: Path, *, create_error: bool = False) -> int | None:
    """A non-blocking exclusive lock on a lock file, as an open descriptor; None: a live process
    holds it (or, unless ``create_error``, the file cannot be created)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        if create_error:
            raise
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


# ----------------------------------------------------------------------------------- signals
_deferred: list[int] | None = None


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """SIGINT / SIGTERM wait until the block is done (the swap is never cut in half by Ctrl-C);
    a signal that came meanwhile is delivered after it. Only the main thread can set handlers."""
    global _deferred
    if threading.current_thread() is not threading.main_thread() or _deferred is not None:
        yield
        return
    pending: list[int] = []
    _deferred = pending
    previous = {
        s: signal.signal(s, lambda signum, frame: pending.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield
    finally:
        _deferred = None
        for s, handler in previous.items():
            signal.signal(s, handler)
        for s in dict.fromkeys(pending):
            signal.raise_signal(s)


# ------------------------------------------------------------------------------ transactions
def _write_record(path: Path, record: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as handle:
        json.dump(record, handle, indent=1)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _roll_back(record: dict) -> None:
    """Undo a transaction: every output back to what it was before it began."""
    for entry in record["outputs"]:
        final, staged, aside = Path(entry["final"]), Path(entry["staged"]), Path(entry["aside"])
        if record["state"] == "swapping":
            moved_in = not staged.exists() and not staged.is_symlink()
            if aside.exists():
                if moved_in and final.exists():
                    _remove(final)  # the new one, swapped in before the run stopped
                if not final.exists():
                    os.rename(aside, final)
            elif moved_in and entry["had_old"] is False and final.exists():
                _remove(final)  # there was nothing before: the new one goes
        if staged.exists() or staged.is_symlink():
            _remove(staged)


def _finish(record: dict) -> None:
    """A committed transaction: the new outputs stand, the old ones go."""
    for entry in record["outputs"]:
        for leftover in (Path(entry["aside"]), Path(entry["staged"])):
            if leftover.exists() or leftover.is_symlink():
                _remove(leftover)


def recover(stage: str, directories: list[Path], held: set[Path]) -> int:
    """Repair what killed runs of ``stage`` left in ``directories``; returns how many transactions.

    A record is touched only when no live process holds any of its outputs' locks (``held`` are
    the lock files this run holds itself)."""
    repaired = 0
    for directory in dict.fromkeys(directories):
        if not directory.is_dir():
            continue
        for record_path in sorted(directory.glob(f".*{TAG}*.txn")):
            record = _json(record_path)
            if not isinstance(record, dict) or record.get("stage") != stage:
                continue
            locks = [Path(e["lock"]) for e in record.get("outputs", [])]
            fds = []
            try:
                for lock in locks:
                    if lock in held:
                        continue
                    fd = _try_lock(lock)
                    if fd is None:
                        break
                    fds.append((lock, fd))
                else:
                    (_finish if record["state"] == "committed" else _roll_back)(record)
                    record_path.unlink()
                    repaired += 1
            finally:
                for lock, fd in fds:
                    with contextlib.suppress(FileNotFoundError):
                        lock.unlink()
                    os.close(fd)
    return repaired


# ------------------------------------------------------------------------------- ownership
def refuse_unless_replaceable(output: Output, stage: str) -> None:
    """Refuse (InputError: exit 2, nothing touched) anything at the path this stage did not write."""
    path = output.path
    where = {"file": path, "field": output.key}
    if path.is_symlink():
        raise InputError(
            f"{stage} writes {output.kind.name} here, but the path is a symbolic link; refusing to replace it", **where
        )
    if not path.exists():
        return
    if output.kind.is_directory:
        if not path.is_dir():
            raise InputError(
                f"{stage} writes a directory here, but a file is in the way; refusing to replace it", **where
            )
        marker = _json(path / MARKER)
        if isinstance(marker, dict) and marker.get("stage") == stage:
            return
        if not any(path.iterdir()):
            return  # an empty directory holds nothing to lose
        owner = (
            f"the output of stage {marker.get('stage')!r}" if isinstance(marker, dict) else "not written by tracklmm"
        )
        raise InputError(
            f"this directory is {owner} (no {MARKER} naming {stage!r}); {stage} replaces only its own "
            "output: choose another path or move it away",
            **where,
        )
    if path.is_dir():
        raise InputError(
            f"{stage} writes a file ({output.kind.name}) here, but a directory is in the way; refusing to replace it",
            **where,
        )
    if output.kind.recognise is not None and not output.kind.recognise(path):
        raise InputError(
            f"this file is not {output.kind.name} as {stage} writes it; {stage} replaces only its own "
            "output: choose another path or move it away",
            **where,
        )


def _refuse_unless_removable(output: Output) -> None:
    """The old output can be moved aside and deleted (an immutable or read-only part would stop
    the swap half way): OS error, exit 1, before any work."""
    path = output.path
    if not path.exists():
        return
    directories = [path.parent] + ([Path(root) for root, _, _ in os.walk(path)] if path.is_dir() else [])
    for directory in directories:
        if not os.access(directory, os.W_OK | os.X_OK):
            raise OSError(errno.EACCES, "not writable, so the old output could not be replaced", str(directory))


# ------------------------------------------------------------------------------- the stage
class StageOutputs:
    """The outputs of one stage run, staged beside their final paths and swapped in together."""

    def __init__(self, stage: str, outputs: list[Output], *, digest: str = ""):
        self.stage, self.digest = stage, digest
        self.outputs = [Output(o.key, _absolute(o.path), o.kind) for o in outputs]
        self.txn = f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}-{secrets.token_hex(3)}"
        self._locks: list[_Lock] = []
        self._record_path: Path | None = None
        self._record: dict | None = None
        self._committed = False
        self._made: list[Path] = []  # parent directories this run created (removed again if it fails)

    # -- entry: everything that can fail before the work
    def __enter__(self) -> StageOutputs:
        try:
            for output in self.outputs:
                self._make_parents(output.path.parent)
            for output in sorted(self.outputs, key=lambda o: str(o.path)):
                self._locks.append(_Lock(output, self.stage))
            recover(self.stage, [o.path.parent for o in self.outputs], {lock.path for lock in self._locks})
            for output in self.outputs:
                refuse_unless_replaceable(output, self.stage)
                _refuse_unless_removable(output)
            self._stage_siblings()
        except BaseException:
            self._discard()
            raise
        return self

    def _make_parents(self, directory: Path) -> None:
        missing = []
        while not directory.exists() and directory != directory.parent:
            missing.append(directory)
            directory = directory.parent
        for path in reversed(missing):
            path.mkdir()
            self._made.append(path)

    def _stage_siblings(self) -> None:
        entries = []
        for output in self.outputs:
            entries.append(
                {
                    "key": output.key,
                    "final": str(output.path),
                    "staged": str(sibling(output.path, f"{self.txn}.new")),
                    "aside": str(sibling(output.path, f"{self.txn}.old")),
                    "lock": str(sibling(output.path, "lock")),
                    "had_old": None,
                }
            )
        first = self.outputs[0].path
        self._record = {
            "stage": self.stage,
            "txn": self.txn,
            "pid": os.getpid(),
            "state": "staging",
            "outputs": entries,
        }
        self._record_path = sibling(first, f"{self.txn}.txn")
        _write_record(self._record_path, self._record)  # the record first: a kill from here on is cleaned up
        for output, entry in zip(self.outputs, entries):
            staged = Path(entry["staged"])
            if output.kind.is_directory:
                staged.mkdir()
                (staged / MARKER).write_text(
                    json.dumps(
                        {
                            "stage": self.stage,
                            "output": output.key,
                            "params_digest": self.digest,
                            "txn": self.txn,
                            "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                        },
                        indent=1,
                    )
                    + "\n"
                )
            else:  # a probe: the place takes a file (the stage's own write replaces it)
                staged.write_bytes(b"")

    def paths(self) -> list[Path]:
        """The staged paths, in the order the outputs were given: write the outputs here."""
        return [Path(entry["staged"]) for entry in self._record["outputs"]]

    def __getitem__(self, key: str) -> Path:
        for output, entry in zip(self.outputs, self._record["outputs"]):
            if output.key == key:
                return Path(entry["staged"])
        raise KeyError(key)

    # -- exit: the swap, or nothing
    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if self._committed:
                return
            if exc_type is None:
                self.commit()
            else:
                self._discard()
        finally:
            self._release()

    def commit(self) -> None:
        """Swap every staged output in now (on a clean exit this happens by itself); what follows
        in the block (MLflow logging of what was written) no longer touches the outputs."""
        self._commit()
        self._committed = True

    def _commit(self) -> None:
        for output, entry in zip(self.outputs, self._record["outputs"]):
            staged = Path(entry["staged"])
            empty = not any(staged.iterdir()) if output.kind.is_directory else staged.stat().st_size == 0
            if empty or (output.kind.is_directory and [p.name for p in staged.iterdir()] == [MARKER]):
                self._discard()
                raise RuntimeError(f"{self.stage}: nothing was written for {output.key} ({output.path})")
        with signals_deferred():
            for entry in self._record["outputs"]:
                entry["had_old"] = Path(entry["final"]).exists()
            self._record["state"] = "swapping"
            _write_record(self._record_path, self._record)
            try:
                for entry in self._record["outputs"]:
                    final = Path(entry["final"])
                    if entry["had_old"]:
                        _rename(final, Path(entry["aside"]))
                    _rename(Path(entry["staged"]), final)
            except BaseException:
                _roll_back(self._record)
                self._record_path.unlink()
                raise
            self._record["state"] = "committed"
            _write_record(self._record_path, self._record)
            _finish(self._record)
            self._record_path.unlink()

    def _discard(self) -> None:
        if self._record is not None:
            with contextlib.suppress(OSError):
                _roll_back(self._record)
                self._record_path.unlink()
        self._release()
        for path in reversed(self._made):
            with contextlib.suppress(OSError):
                path.rmdir()  # only if still empty
        self._made = []

    def _release(self) -> None:
        for lock in self._locks:
            lock.release()
        self._locks = []


def _rename(source: Path, target: Path) -> None:
    """One step of the swap (a seam for the kill -9 tests)."""
    os.rename(source, target)


def owned_directory(path: Path) -> dict | None:
    """The marker of an output directory (None: not one of ours)."""
    marker = _json(Path(path) / MARKER)
    return marker if isinstance(marker, dict) else None
