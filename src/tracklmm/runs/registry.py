"""Model registry: self-contained model bundles, registered with aliases, loaded back by URI.

A stage's checkpoint holds only the tensors its phase trained and points at its parents; a
bundle merges the lineage into one safetensors file with the tokenizer beside it. Each
registered version is an MLflow pyfunc model (serving/pyfunc_model.py) whose ``bundle``
artifact is that folder: ``models:/<name>@<alias>`` rebuilds the model anywhere, and
``mlflow models serve`` answers questions with it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from tracklmm.model.checkpoint import load_model, read_checkpoint, save_checkpoint


def export_bundle(checkpoint: str | Path, out: str | Path) -> Path:
    checkpoint, out = Path(checkpoint), Path(out)
    model = load_model(checkpoint)
    from tracklmm.model.checkpoint import lineage

    names = sorted({name for step in lineage(checkpoint) for name in read_checkpoint(step)[1]})
    meta, _ = read_checkpoint(checkpoint)
    save_checkpoint(model, out / "checkpoint", phase=meta.get("phase", ""), names=names,
                    extra={"parents": [], "tokenizer": "../tokenizer", "lineage": [str(p) for p in lineage(checkpoint)]})
    shutil.copytree((checkpoint / meta["tokenizer"]).resolve(), out / "tokenizer")
    return out


PYFUNC_CODE = Path(__file__).resolve().parent.parent / "serving" / "pyfunc_model.py"


def log_bundle_model(bundle: Path, model_config: dict):
    """Log the bundle as the active run's pyfunc model ``model``; returns MLflow's ModelInfo."""
    from importlib.metadata import version

    import mlflow

    requirements = [f"{name}=={version(name)}" for name in ("torch", "transformers", "safetensors", "open_clip_torch",
                                                             "nuscenes-devkit", "mlflow")]
    return mlflow.pyfunc.log_model(name="model", python_model=str(PYFUNC_CODE), artifacts={"bundle": str(bundle)},
                                   model_config=model_config, pip_requirements=requirements)


def download(uri: str) -> Path:
    """A registered bundle (``models:/name@alias`` or ``models:/name/version``) on local disk."""
    import mlflow

    root = Path(mlflow.artifacts.download_artifacts(uri))
    return root / "artifacts" / "bundle" if (root / "MLmodel").is_file() else root


def load_registered(uri: str, *, with_clip: bool = False):
    """(model, tokenizer) from a registered bundle."""
    from tracklmm.model.tokenizer import load_tokenizer

    root = download(uri)
    return load_model(root / "checkpoint", with_clip=with_clip), load_tokenizer(root / "tokenizer")


def bundle_config(root: Path) -> dict:
    return json.loads((root / "checkpoint" / "config.json").read_text())
