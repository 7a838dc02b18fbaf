"""The shared shape of every stage entry point: parse ``--params``, run, one-line errors."""

from __future__ import annotations

import argparse
import errno
import os
import resource
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from tracklmm import env
from tracklmm.config import Params, load_params
from tracklmm.errors import InputError, StageFailure

# Full disk, file too large, no permission, read-only file system, quota: the user's storage, not a bug.
_WRITE_ERRORS = {errno.ENOSPC, errno.EFBIG, errno.EACCES, errno.EPERM, errno.EROFS, errno.EDQUOT}


def stage_main(
    name: str,
    run: Callable[[Params, argparse.Namespace], None],
    *,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    argv: Sequence[str] | None = None,
) -> int:
    """Run one stage; bad input exits 2 with ``<stage>: error: <file>: <field>: <message>``, a failure
    outside the input (out of training restarts, a full disk) exits 1 with ``<stage>: failed: ...``."""
    env.configure()
    parser = argparse.ArgumentParser(prog=f"stages/{name}.py", description=f"tracklmm {name} stage")
    parser.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    started = time.perf_counter()
    try:
        params = load_params(args.params)
        run(params, args)
    except InputError as err:
        if args.debug:
            raise
        print(f"{name}: error: {err.render()}", file=sys.stderr)
        return 2
    except StageFailure as err:
        if args.debug:
            raise
        print(f"{name}: failed: {err.render()}", file=sys.stderr)
        return 1
    except OSError as err:
        if args.debug or err.errno not in _WRITE_ERRORS:
            raise
        # Outputs are staged in temporary files and renamed on success, so nothing half-written remains.
        print(f"{name}: failed: cannot write {err.filename or 'an output'}: {err.strerror or err}", file=sys.stderr)
        return 1
    record_runtime(time.perf_counter() - started)
    return 0


def record_runtime(wall_s: float) -> None:
    """Under `dvc repro` (DVC sets DVC_STAGE and DVC_ROOT), keep the stage's wall time and peak
    RSS for bench/ (figure 6) in ``$DVC_ROOT/.cache/stage_runtime/<stage>.json``. Peak RSS is
    getrusage's: the largest single process among this one and its reaped children."""
    from tracklmm.io import write_json

    stage, root = os.environ.get("DVC_STAGE"), os.environ.get("DVC_ROOT")
    if not stage or not root:
        return
    peak_kb = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    write_json(Path(root) / ".cache" / "stage_runtime" / f"{stage.replace('@', '-')}.json",
               {"stage": stage, "wall_s": round(wall_s, 1), "peak_rss_gb": round(peak_kb / 2**20, 3),
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=1)
