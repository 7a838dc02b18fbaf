"""The shared shape of every stage entry point: parse ``--params``, run, one-line errors."""

from __future__ import annotations

import argparse
import errno
import os
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from tracklmm import env, pipeline
from tracklmm.config import load_params
from tracklmm.errors import InputError, StageFailure
from tracklmm.io import write_json
from tracklmm.layout import check_layout
from tracklmm.outputs import Interrupted

# Full disk, file too large, no permission, read-only file system, quota: the user's storage, not a bug.
_WRITE_ERRORS = {errno.ENOSPC, errno.EFBIG, errno.EACCES, errno.EPERM, errno.EROFS, errno.EDQUOT}


def guarded(name: str, body: Callable[[], object], *, debug: bool = False) -> int:
    """Run one command's work; every way it can end is one line on stderr and an exit code.

    Bad input exits 2 with ``<name>: error: <file>: <field>: <message>``; a failure outside the
    input (out of training restarts, a full disk, a locked output) exits 1 with ``<name>: failed:
    ...``; SIGINT / SIGTERM exit 130 / 143 with ``<name>: interrupted``. Outputs are staged beside
    their final paths and swapped in only at the end (tracklmm.outputs), so none of these leaves
    half an output. ``debug`` shows the traceback instead."""
    previous = _raise_on_sigterm()
    try:
        body()
    except InputError as err:
        if debug:
            raise
        print(f"{name}: error: {err.render()}", file=sys.stderr)
        return 2
    except StageFailure as err:
        if debug:
            raise
        print(f"{name}: failed: {err.render()}", file=sys.stderr)
        return 1
    except OSError as err:
        if debug:
            raise
        what = "cannot write" if err.errno in _WRITE_ERRORS else "cannot use"
        print(f"{name}: failed: {what} {err.filename or 'a file'}: {err.strerror or err}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, Interrupted) as err:
        print(f"{name}: interrupted", file=sys.stderr)
        return 128 + (err.signum if isinstance(err, Interrupted) else signal.SIGINT)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0


def _raise_on_sigterm():
    """SIGTERM raises like Ctrl-C does, so cleanup runs (only the main thread may set handlers)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise Interrupted(signum)

    return signal.signal(signal.SIGTERM, handler)


def stage_main(
    name: str,
    *,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    options: Callable[[argparse.Namespace], dict] | None = None,
    show: Callable[[object], None] | None = None,
    argv: Sequence[str] | None = None,
) -> int:
    """Run one stage: parse ``--params``, check the params and where the stage would write, then
    ``pipeline.call(name, params, **options(args))``; ``show`` prints its result."""
    env.configure()
    parser = argparse.ArgumentParser(prog=f"stages/{name}.py", description=f"tracklmm {name} stage")
    parser.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    started = time.perf_counter()

    def body():
        params = load_params(args.params)
        check_layout(params, source=args.params)
        result = pipeline.call(name, params, **(options(args) if options else {}))
        if show is not None:
            show(result)

    code = guarded(name, body, debug=args.debug)
    if code == 0:
        record_runtime(time.perf_counter() - started)
    return code


def record_runtime(wall_s: float) -> None:
    """Under `dvc repro` (DVC sets DVC_STAGE and DVC_ROOT), keep the stage's wall time and peak
    RSS for bench/ (figure 6) in ``$DVC_ROOT/.cache/stage_runtime/<stage>.json``. Peak RSS is
    getrusage's: the largest single process among this one and its reaped children."""

    stage, root = os.environ.get("DVC_STAGE"), os.environ.get("DVC_ROOT")
    if not stage or not root:
        return
    peak_kb = max(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    )
    write_json(
        Path(root) / ".cache" / "stage_runtime" / f"{stage.replace('@', '-')}.json",
        {
            "stage": stage,
            "wall_s": round(wall_s, 1),
            "peak_rss_gb": round(peak_kb / 2**20, 3),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        },
        indent=1,
    )
