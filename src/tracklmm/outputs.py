"""Owned outputs: a writer replaces only what its own record says it wrote, and never half of it.

Every writer (the stages, the evaluation command, the report, bench) opens its outputs as one
transaction, addressed by name::

    with StageOutputs("tracking", {"out_dir": Output("tracking.out_dir", path, directory=True)}) as outs:
        write_json(outs["out_dir"] / "tracks.json", ...)   # a staged sibling of the final path
    # here every output has been swapped in, or none has

The guarantees, and the piece that serves each:

- *Never replace what the writer did not write* (``check_owned``): a directory output holds a
  record, ``.tracklmm-output.json``, naming its writer and every file with its sha256; a file
  output has a record beside it, ``.<name>.tracklmm-record``, with the writer and the file's
  sha256. Whatever is at an output path is replaced only if such a record names this writer and
  every byte still matches it; a file DVC restored (``dvc pull`` / ``checkout`` bring no record
  beside it) counts when dvc.lock lists it as this writer's out with the same md5. Anything else
  (a foreign file, whatever its first bytes; a file added to or changed in our directory; a
  symbolic link) stops the run before any work, naming the file.
- *One run at a time* (``filelock``): a lock per output path (in the temporary directory); a
  second run fails at once.
- *All old or all new* (the journal): new outputs are written to staged siblings; at the end a
  journal listing every rename is written, then old outputs are renamed aside and new ones in.
  A run killed before the journal leaves only staged siblings (dropped by the next run); one
  killed after it is rolled forward by the next run. A failure inside the swap undoes it.
- *Checks first*: locks, ownership, write permission on every directory the swap touches and
  the staged siblings are all made before the work starts.

Siblings are named ``.<name>.tracklmm-<what>`` (ignored by git and DVC).
"""

from __future__ import annotations

import contextlib
import errno
import functools
import hashlib
import json
import os
import secrets
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import filelock
import yaml

from tracklmm.env import repo_root
from tracklmm.errors import InputError, StageFailure

MARKER = ".tracklmm-output.json"
TAG = ".tracklmm-"


@dataclass(frozen=True)
class Output:
    key: str  # the params key (or option) that names the path: every message names it
    path: Path
    directory: bool = False


class Interrupted(BaseException):
    """SIGTERM, raised like KeyboardInterrupt so that cleanup runs and no ``except Exception`` eats it."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def sibling(path: Path, what: str) -> Path:
    return path.parent / f".{path.name}{TAG}{what}"


def record_path(path: Path) -> Path:
    """Where a file output's ownership record lives."""
    return sibling(path, "record")


def lock_path(path: Path) -> Path:
    """The lock of an output path: in the temporary directory, by the resolved path, so that a run
    refused before any work leaves nothing beside what it refused."""
    locks = Path(tempfile.gettempdir()) / f"tracklmm-locks-{os.getuid()}"
    locks.mkdir(mode=0o700, exist_ok=True)
    return locks / (hashlib.sha256(os.path.realpath(path).encode()).hexdigest()[:32] + ".lock")


def sha256(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def _read_json(path: Path):
    try:
        with open(path, encoding="utf-8") as handle:
            return json.load(handle)
    except (OSError, ValueError):
        return None


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _files(directory: Path) -> list[Path]:
    """Every entry under ``directory`` that is not a directory (symbolic links included), sorted."""
    found = []
    for root, dirs, names in os.walk(directory):
        found += [Path(root) / name for name in names]
        found += [Path(root) / name for name in dirs if (Path(root) / name).is_symlink()]
    return sorted(found)


# ------------------------------------------------------------------------------- ownership
def _fingerprint(path: Path) -> str:
    """A file's sha256; a symbolic link's target (never followed: it may point anywhere)."""
    return f"link:{os.readlink(path)}" if path.is_symlink() else sha256(path)


def directory_record(writer: str, directory: Path) -> dict:
    """The record a directory output carries: its writer and every file's fingerprint."""
    files = {str(p.relative_to(directory)): _fingerprint(p) for p in _files(directory) if p != directory / MARKER}
    return {"writer": writer, "files": files}


def _dvc_lock_md5(writer: str, path: Path, root: Path) -> str | None:
    """The md5 dvc.lock records for ``path`` as an out of stage ``writer`` (None: not there)."""
    lock = root / "dvc.lock"
    try:
        stat = lock.stat()
    except OSError:
        return None
    outs = _dvc_lock_outs(str(lock), stat.st_mtime_ns, stat.st_size).get(writer, {})
    return outs.get(os.path.realpath(path))


@functools.lru_cache(maxsize=4)
def _dvc_lock_outs(lock: str, mtime_ns: int, size: int) -> dict[str, dict[str, str]]:
    """{stage: {resolved out path: md5}} of a dvc.lock (read once per version of the file)."""
    try:
        with open(lock, encoding="utf-8") as handle:
            raw = yaml.load(handle, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except (OSError, ValueError, yaml.YAMLError):
        return {}
    stages = raw.get("stages") if isinstance(raw, dict) else None
    found: dict[str, dict[str, str]] = {}
    for name, stage in (stages or {}).items() if isinstance(stages, dict) else ():
        for entry in stage.get("outs", []) if isinstance(stage, dict) else ():
            if isinstance(entry, dict) and isinstance(entry.get("path"), str) and isinstance(entry.get("md5"), str):
                where = os.path.realpath(Path(lock).parent / entry["path"])
                found.setdefault(name, {})[where] = entry["md5"]
    return found


def check_owned(output: Output, writer: str, *, root: Path | None = None) -> None:
    """Refuse (InputError: exit 2, nothing touched) anything at the path ``writer`` has no record of."""
    path = output.path

    def refuse(message: str, file: Path = path) -> None:
        raise InputError(
            f"{message}; {writer} replaces only what it wrote: choose another path for {output.key} or move it away",
            file=file,
            field=output.key,
        )

    if path.is_symlink():
        refuse("a symbolic link is at this output path")
    if not path.exists():
        return
    if output.directory != path.is_dir():
        refuse(
            f"{writer} writes a {'directory' if output.directory else 'file'} here, but a "
            f"{'file' if output.directory else 'directory'} is in the way"
        )
    if output.directory:
        present = _files(path)
        if not present:
            return  # an empty directory holds nothing to lose
        record = _read_json(path / MARKER)
        if not isinstance(record, dict) or not isinstance(record.get("files"), dict):
            refuse(f"not an output of {writer} (no {MARKER} record listing its files)")
        if record.get("writer") != writer:
            refuse(f"the output of {record.get('writer')!r}, not of {writer}")
        for file in present:
            name = str(file.relative_to(path))
            if name == MARKER:
                continue
            if name not in record["files"]:
                refuse(f"not written by {writer} (its record {path / MARKER} does not list it)", file)
            if _fingerprint(file) != record["files"][name]:
                refuse(f"changed since {writer} wrote it (its sha256 differs from the record's)", file)
        return
    record = _read_json(record_path(path))
    if isinstance(record, dict) and "sha256" in record:
        if record.get("writer") != writer:
            refuse(f"the output of {record.get('writer')!r}, not of {writer}")
        if record["sha256"] != sha256(path):
            refuse(f"changed since {writer} wrote it (its sha256 differs from {record_path(path).name})")
        return
    md5 = _dvc_lock_md5(writer, path, repo_root() if root is None else root)
    if md5 is not None:
        with open(path, "rb") as handle:
            if hashlib.file_digest(handle, "md5").hexdigest() == md5:
                return
        refuse(f"changed since {writer} wrote it (its md5 differs from dvc.lock's)")
    refuse(f"not written by {writer} (no record of it: {record_path(path).name} or dvc.lock)")


def _check_removable(output: Output) -> None:
    """The old output can be moved aside and deleted (an immutable or read-only part would stop
    the swap half way): OS error, exit 1, before any work."""
    path = output.path
    if not path.exists():
        return
    directories = [path.parent] + ([Path(root) for root, _, _ in os.walk(path)] if path.is_dir() else [])
    for directory in directories:
        if not os.access(directory, os.W_OK | os.X_OK):
            raise OSError(errno.EACCES, "not writable, so the old output could not be replaced", str(directory))


# ------------------------------------------------------------------------------- the journal
def _write_journal(path: Path, journal: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as handle:
        json.dump(journal, handle, indent=1)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _rename(source: Path, target: Path) -> None:
    """One step of the swap (a seam for the kill -9 tests)."""
    os.rename(source, target)


def _roll_forward(journal: dict) -> None:
    """Finish a swap the journal decided: every staged path in place, every old one gone. Each
    step is idempotent, so a run killed in here is finished by the next one."""
    for final, staged, aside in journal["renames"]:
        final, staged, aside = Path(final), Path(staged), Path(aside)
        if staged.exists() or staged.is_symlink():
            if (final.exists() or final.is_symlink()) and not aside.exists():
                _rename(final, aside)
            _rename(staged, final)
    for _, _, aside in journal["renames"]:
        _remove(Path(aside))


def recover(outputs: list[Output]) -> int:
    """Repair what killed runs left beside ``outputs`` (whose locks the caller holds, so no live
    run owns those leftovers): journals are rolled forward, staged siblings without one are
    dropped. Returns how many journals were finished."""
    finished = 0
    finals = {str(o.path) for o in outputs}
    for directory in dict.fromkeys(o.path.parent for o in outputs):
        for journal_path in sorted(directory.glob(f".*{TAG}*.txn")):
            journal = _read_json(journal_path)
            if isinstance(journal, dict) and finals & {final for final, _, _ in journal.get("renames", [])}:
                _roll_forward(journal)
                journal_path.unlink()
                finished += 1
    for output in outputs:
        for leftover in output.path.parent.glob(f".{output.path.name}{TAG}*.new"):
            _remove(leftover)
    return finished


# ------------------------------------------------------------------------------- the writer
class StageOutputs:
    """The outputs of one run, staged beside their final paths and swapped in together."""

    def __init__(self, writer: str, outputs: dict[str, Output]):
        self.writer = writer
        self.outputs = {name: Output(o.key, Path(os.path.abspath(o.path)), o.directory) for name, o in outputs.items()}
        self.txn = secrets.token_hex(4)
        self._locks: list[filelock.FileLock] = []
        self._made: list[Path] = []  # parent directories this run created (removed again if it fails)
        self._committed = False

    def _staged(self, output: Output) -> Path:
        return sibling(output.path, f"{self.txn}.new")

    def __getitem__(self, name: str) -> Path:
        """The staged path of output ``name``: write it here."""
        return self._staged(self.outputs[name])

    def final(self, name: str) -> Path:
        """Where output ``name`` lands after the swap (for paths recorded relative to it)."""
        return self.outputs[name].path

    # -- entry: everything that can fail, before the work
    def __enter__(self) -> StageOutputs:
        try:
            outputs = sorted(self.outputs.values(), key=lambda o: str(o.path))
            for output in outputs:
                self._make_parents(output.path.parent)
                lock = filelock.FileLock(lock_path(output.path), timeout=0)
                try:
                    lock.acquire()
                except filelock.Timeout:
                    raise StageFailure(
                        f"{output.key}: {output.path} is being written by another run; wait for it to finish "
                        "(two runs never share outputs)"
                    ) from None
                self._locks.append(lock)
            recover(outputs)
            for output in outputs:
                check_owned(output, self.writer)
                _check_removable(output)
            for output in outputs:
                staged = self._staged(output)
                staged.mkdir() if output.directory else staged.write_bytes(b"")  # the place takes it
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

    # -- exit: the swap, or nothing
    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if not self._committed:
                self.commit() if exc_type is None else self._discard()
        except OSError as err:
            raise self._named(err) from None
        finally:
            self._release()
        if exc is not None and (named := self._named(exc)) is not exc:
            raise named from None

    def _named(self, err: BaseException) -> BaseException:
        """A write error that names no file (a full disk inside a library's write, ``json.dump``'s
        ENOSPC) names the output it was writing; a staged path is named by its final one."""
        if isinstance(err, OSError) and err.filename is not None:
            for output in self.outputs.values():
                staged = str(self._staged(output))
                if str(err.filename).startswith(staged):
                    final = str(output.path) + str(err.filename)[len(staged) :]
                    return OSError(err.errno, err.strerror, final)
            return err
        place = next(iter(self.outputs.values())).path
        if isinstance(err, OSError):
            return OSError(err.errno, err.strerror or str(err), str(place))
        if isinstance(err, Exception) and not isinstance(err, (InputError, StageFailure)):
            with contextlib.suppress(OSError):
                if shutil.disk_usage(place.parent).free < 1 << 20:  # what failed ran out of disk
                    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(place))
        return err

    def commit(self) -> None:
        """Record and swap every staged output in now (on a clean exit this happens by itself);
        what follows in the block (MLflow logging of what was written) no longer touches them."""
        renames: list[tuple[Path, Path, Path]] = []  # (final, staged, aside)
        try:
            for output in self.outputs.values():
                staged = self._staged(output)
                renames.append((output.path, staged, sibling(output.path, f"{self.txn}.old")))
                if output.directory:
                    record = directory_record(self.writer, staged)
                    if not record["files"]:
                        raise RuntimeError(f"{self.writer}: nothing was written for {output.key} ({output.path})")
                    (staged / MARKER).write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
                else:
                    if staged.stat().st_size == 0:
                        raise RuntimeError(f"{self.writer}: nothing was written for {output.key} ({output.path})")
                    staged_record = sibling(output.path, f"{self.txn}.record.new")
                    staged_record.write_text(json.dumps({"writer": self.writer, "sha256": sha256(staged)}) + "\n")
                    renames.append(
                        (record_path(output.path), staged_record, sibling(output.path, f"{self.txn}.record.old"))
                    )
        except BaseException:
            self._discard()
            raise
        journal_path = sibling(next(iter(self.outputs.values())).path, f"{self.txn}.txn")
        _write_journal(journal_path, {"writer": self.writer, "renames": [[str(p) for p in r] for r in renames]})
        undo = []  # from here on the new outputs are decided: a kill is rolled forward by the next run
        try:
            for final, staged, aside in renames:
                if final.exists() or final.is_symlink():
                    _rename(final, aside)
                    undo.append((aside, final))
                _rename(staged, final)
                undo.append((final, staged))
        except BaseException:  # failed in this process (not killed): every rename made is reversed
            for source, target in reversed(undo):
                _rename(source, target)
            journal_path.unlink()
            self._discard()
            raise
        for _, _, aside in renames:
            _remove(aside)
        journal_path.unlink()
        self._committed = True

    def _discard(self) -> None:
        """This run's staged siblings go, its locks are released, the parents it made removed."""
        with contextlib.suppress(OSError):
            for output in self.outputs.values():
                for leftover in output.path.parent.glob(f".{output.path.name}{TAG}{self.txn}.*"):
                    _remove(leftover)
        self._release()
        for path in reversed(self._made):
            with contextlib.suppress(OSError):
                path.rmdir()  # only if still empty
        self._made = []

    def _release(self) -> None:
        for lock in self._locks:
            lock.release()
        self._locks = []
