"""Process environment shared by every entry point: offline, no telemetry, caches in the repo.

Called once by each stage (through ``tracklmm.cli``) and by the test suite; the Makefile exports
the same variables so that tools started outside Python (dvc, ray, mlflow) see them too.
"""

from __future__ import annotations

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
        **cache_dirs(root),
        "MLFLOW_TRACKING_URI": mlflow_tracking_uri(root),
        "TRACKLMM_ROOT": str(root),
    }
    for key, value in defaults.items():
        os.environ.setdefault(key, value)
    # Ray and matplotlib fail on a missing cache dir rather than creating it.
    for key in ("MPLCONFIGDIR", "RAY_TMPDIR"):
        Path(os.environ[key]).mkdir(parents=True, exist_ok=True)
