"""The package sources pip is configured with (`pip config list`: index-url, extra-index-url,
find-links, from any scope or PIP_* variable), printed as uv's options: uv reads no pip
configuration, and a machine's package mirrors and local wheels are set there. Nothing is printed
where pip has none (both then use PyPI)."""

from __future__ import annotations

import shlex
import subprocess
import sys

OPTIONS = {"index-url": "--index-url", "extra-index-url": "--extra-index-url", "find-links": "--find-links"}


def uv_options(listing: str) -> list[str]:
    """``pip config list`` lines (``scope.key='value'``) as uv options, each source once, in order."""
    seen: dict[tuple[str, str], None] = {}
    for line in listing.splitlines():
        name, _, quoted = line.partition("=")
        option = OPTIONS.get(name.rsplit(".", 1)[-1])
        if option is None or not quoted:
            continue
        for source in " ".join(shlex.split(quoted)).split():
            seen[(option, source)] = None
    indexes = [(option, source) for option, source in seen if option == "--index-url"]
    rest = [(option, source) for option, source in seen if option != "--index-url"]
    return [part for option, source in indexes[-1:] + rest for part in (option, source)]


def main() -> int:
    listing = subprocess.run(
        [sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True, check=False
    ).stdout
    print(shlex.join(uv_options(listing)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
