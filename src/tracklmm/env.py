"""Process environment shared by every entry point: offline, no telemetry, caches in the repo.

Called once by each stage (through ``tracklmm.cli``) and by the test suite; the Makefile exports
the same variables so that tools started outside Python (dvc, ray, mlflow) see them too.
"""

from __future__ import annotations

import atexit
import functools
import gc
import hashlib
import os
import tempfile
from pathlib import Path

PACKAGE_CHECKOUT = Path(__file__).resolve().parents[2]


def repo_root() -> Path:
    """The checkout a command works in: ``$TRACKLMM_ROOT``, else the nearest directory at or above
    the working directory that holds ``dvc.yaml``, else the checkout this package came from. Not
    the package's own location alone: two checkouts may share one environment."""
    explicit = os.environ.get("TRACKLMM_ROOT")
    if explicit:
        return Path(explicit).resolve()
    here = Path.cwd().resolve()
    for directory in (here, *here.parents):
        if (directory / "dvc.yaml").is_file():
            return directory
    return PACKAGE_CHECKOUT


OFFLINE_AND_QUIET = {
    "HF_HUB_OFFLINE": "1",
    "TRANSFORMERS_OFFLINE": "1",
    "HF_DATASETS_OFFLINE": "1",
    "HF_HUB_DISABLE_TELEMETRY": "1",
    "DVC_NO_ANALYTICS": "1",
    "RAY_USAGE_STATS_ENABLED": "0",
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "DO_NOT_TRACK": "1",
    "MPLBACKEND": "Agg",
    "TOKENIZERS_PARALLELISM": "false",
}

# Ray Train's controller polls its workers every 2 s by default: each fit waits ~3.5 s of that at
# start and end (measured, bench/README.md). A local run polls often; a cluster may set its own.
RAY_TRAIN_TUNING = {"RAY_TRAIN_HEALTH_CHECK_INTERVAL_S": "0.25"}

# A local Ray (no address) is this machine alone: no preemptible node for Ray Train's preemption
# watcher (an actor process per fit) and no dashboard to show its metrics; and the raylet's idle
# workers, prestarted when the driver connects, have Ray's default runtime env, not the one Train
# gives its controller and what it starts (env vars of its own), so the fit's actors leave them idle.
# A local session's raylet dies when its Python agents have not written their ports within Ray's
# agent wait (seen at ~15 s, on 2 loaded cores: the agents are Python processes that import half
# of Ray); a busy laptop gets two minutes.
# Set by the launcher for local runs only, unless the user chose a value; a cluster keeps Ray's
# defaults.
LOCAL_RAY_TRAIN = {
    "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0",
    "RAY_TRAIN_METRICS_ENABLED": "0",
    "RAY_prestart_worker_first_driver": "0",
    "RAY_agent_register_timeout_ms": "120000",
}


# CPython collects its youngest generation every 700 new container objects. Importing torch,
# transformers, Ray and MLflow (~5,400 modules, ~1M objects) runs ~1,400 collections there, 8 of
# them full, and the interpreter's teardown walks the whole heap once more: 7.2 + 1.8 CPU s a
# process, 6.3 + 0.4 tuned (bench/results.md, figure 8). Every 100,000 still collects each cycle,
# 140 times less often; the older generations keep Python's ratios.
GC_THRESHOLDS = (100_000, 10, 10)


def tune_gc() -> None:
    """The collector for a process that imports the whole model stack: a stage, `ask`, the
    evaluation command, a local Ray session's workers (its set-up hook, training.launcher), the
    test suite. Also freezes the heap at exit, so that the interpreter's teardown does not walk it
    once more (~1.5 CPU s for a training stage): every atexit handler (Ray's shutdown, MLflow's)
    still runs, cycles left at exit are freed by the OS. Set by entry points, never on import."""
    gc.set_threshold(*GC_THRESHOLDS)
    _freeze_at_exit()


@functools.cache
def _freeze_at_exit() -> None:
    """Registered once per process, however many entry points it runs (the suite runs many)."""
    atexit.register(gc.freeze)


def cache_dirs(root: Path) -> dict[str, str]:
    """Caches that libraries would otherwise put under ~ (never ~/.cache); Ray's results go to
    the repo's runs/ (training.runs_dir), never ~/ray_results."""

    cache = root / ".cache"
    # Ray's session dir holds unix sockets, whose paths may not exceed 107 bytes: keep it short,
    # one per checkout.
    ray_tmp = Path(tempfile.gettempdir()) / f"tracklmm-ray-{hashlib.sha1(str(root).encode()).hexdigest()[:8]}"
    return {
        "HF_HOME": str(cache / "huggingface"),
        "TORCH_HOME": str(cache / "torch"),
        "MPLCONFIGDIR": str(cache / "matplotlib"),
        "RAY_TMPDIR": str(ray_tmp),
    }


def mlflow_tracking_uri(root: Path) -> str:
    """Absolute, so runs started by `dvc exp run --queue` (in a temporary copy) land in one store."""
    return f"sqlite:///{(root / 'mlruns' / 'mlflow.db').resolve()}"


def configure(root: Path | None = None) -> None:
    """Set the variables unless the user already chose a value (a cluster may set its own); the
    root is pinned in ``TRACKLMM_ROOT`` so that Ray workers and subprocesses agree on it."""
    root = repo_root() if root is None else Path(root).resolve()
    (root / "mlruns").mkdir(exist_ok=True)
    defaults = {
        **OFFLINE_AND_QUIET,
        **RAY_TRAIN_TUNING,
        **cache_dirs(root),
        "MLFLOW_TRACKING_URI": mlflow_tracking_uri(root),
        "TRACKLMM_ROOT": str(root),
    }
    for key, value in defaults.items():
        os.environ.setdefault(key, value)
    # Ray and matplotlib fail on a missing cache dir rather than creating it.
    for key in ("MPLCONFIGDIR", "RAY_TMPDIR"):
        Path(os.environ[key]).mkdir(parents=True, exist_ok=True)
