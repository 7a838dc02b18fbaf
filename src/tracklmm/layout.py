"""Where every stage reads and writes, from the params: one table for the stages and the checks.

``stage_outputs`` is what a stage opens as its owned outputs (tracklmm.outputs); ``check_layout``
runs with the params, before any work, and refuses a layout in which an output would replace
something it must not: an output that equals, contains or lies inside the user's input (the
dataroot and DriveLM files, detections, weights), that equals or contains an input of another
stage, the working directory, the repository, the home directory or ``/``, an output inside the
project's own code, or two outputs that overlap. Paths are compared resolved (``..`` and
symbolic links followed).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from tracklmm.config import Params
from tracklmm.env import repo_root
from tracklmm.errors import InputError
from tracklmm.outputs import Output, StageOutputs

TRAINING_STAGES = {"base": "base", "pretraining": "pretraining", "finetuning": "finetuning"}
PROJECT_DIRS = (".git", ".dvc", "src", "stages", "tests", "params", "bench", "notebooks", "mlruns_config")


def stage_name(stage: str, variant: str | None = None) -> str:
    """The name DVC gives the stage (``finetuning@image``): the owner written into its outputs."""
    return f"{stage}@{variant}" if variant else stage


def training_run_label(stage: str, variant: str | None) -> str:
    return f"finetuning-{variant}" if stage == "finetuning" else stage


def stage_outputs(params: Params, stage: str, variant: str | None = None) -> dict[str, Output]:
    """Every path ``stage`` (one matrix entry for finetuning / evaluation) writes and replaces, by
    the name the stage writes it under."""
    if stage == "prepare":
        return {"out_dir": Output("prepare.out_dir", Path(params.prepare.out_dir), directory=True)}
    if stage == "annotation":
        cfg = params.annotation
        return {"out": Output("annotation.out", Path(cfg.out)), "stats": Output("annotation.stats", Path(cfg.stats))}
    if stage == "drivelm":
        cfg = params.drivelm
        return {
            "out_dir": Output("drivelm.out_dir", Path(cfg.out_dir), directory=True),
            "stats": Output("drivelm.stats", Path(cfg.stats)),
        }
    if stage == "tracking":
        cfg = params.tracking
        return {
            "out_dir": Output("tracking.out_dir", Path(cfg.out_dir), directory=True),
            "metrics": Output("tracking.metrics", Path(cfg.metrics)),
        }
    if stage in TRAINING_STAGES:
        settings = getattr(params.training, stage)
        out = Path(settings.out_dir) / (variant if stage == "finetuning" else "")
        label = training_run_label(stage, variant)
        metrics = Path(params.training.metrics_dir)
        return {
            "out_dir": Output(f"training.{stage}.out_dir", out, directory=True),
            "metrics": Output(f"training.metrics_dir ({label}.json)", metrics / f"{label}.json"),
            "loss": Output(f"training.metrics_dir ({label}_loss.csv)", metrics / f"{label}_loss.csv"),
        }
    if stage == "evaluation":
        cfg = params.evaluation
        return {
            "out_dir": Output("evaluation.out_dir", Path(cfg.out_dir) / variant, directory=True),
            "metrics": Output(f"evaluation.metrics_dir ({variant}.json)", Path(cfg.metrics_dir) / f"{variant}.json"),
        }
    if stage == "report":
        cfg = params.report
        return {
            "markdown": Output("report.markdown", Path(cfg.markdown)),
            "plot": Output("report.plot", Path(cfg.plot)),
            "summary": Output("report.summary", Path(cfg.summary)),
        }
    raise ValueError(f"unknown stage {stage!r}")


def all_outputs(params: Params) -> list[tuple[str, Output]]:
    """(stage name, output) for every stage of the pipeline these params describe."""
    variants = params.training.finetuning.variants
    entries = [(stage, None) for stage in ("prepare", "annotation", "drivelm", "tracking", "base", "pretraining")]
    entries += [(stage, v) for stage in ("finetuning", "evaluation") for v in variants] + [("report", None)]
    return [
        (stage_name(stage, variant), output)
        for stage, variant in entries
        for output in stage_outputs(params, stage, variant).values()
    ]


@dataclass(frozen=True)
class Read:
    key: str
    path: Path
    producer: str | None  # the stage whose output holds it; None: the user's own file


def inputs(params: Params) -> list[Read]:
    """Every path a stage reads; the user's files (producer None) are never written or replaced."""
    reads = []
    prep = params.prepare
    if prep.source == "nuscenes":
        real = prep.nuscenes
        reads += [
            Read("prepare.nuscenes.dataroot", Path(real.dataroot), None),
            Read("prepare.nuscenes.drivelm_train", Path(real.drivelm_train), None),
        ]
        reads += [
            Read(f"prepare.nuscenes.{key}", Path(value), None)
            for key, value in (("drivelm_test", real.drivelm_test), ("image_base", real.image_base))
            if value
        ]
    track = params.tracking
    if track.detections != "simulated":
        reads.append(Read("tracking.detections", Path(track.detections), None))
    if track.external_tracks:
        reads.append(Read("tracking.external_tracks", Path(track.external_tracks), None))
    base = params.training.base
    if base.source == "convert":
        reads += [
            Read(f"training.base.{key}", Path(value), None)
            for key, value in (
                ("llm_path", base.llm_path),
                ("adapter_checkpoint", base.adapter_checkpoint),
                ("tokenizer_path", base.tokenizer_path),
                ("clip_checkpoint", base.clip_checkpoint),
            )
            if value
        ]
    produced = {
        "prepare": ["annotation.index", "drivelm.index", "tracking.index", "training.index"],
        "drivelm": ["tracking.drivelm_dir", "training.drivelm_dir", "evaluation.questions_dir"],
        "annotation": ["tracking.annotation", "training.annotation"],
        "tracking": ["training.windows"],
        "finetuning": ["evaluation.models_dir"],
        "evaluation": ["report.metrics_dir"],
    }
    for producer, keys in produced.items():
        for key in keys:
            section, field = key.split(".")
            reads.append(Read(key, Path(getattr(getattr(params, section), field)), producer))
    return reads


def caches(params: Params) -> list[tuple[str, Path]]:
    """Places stages add files to and never clear: they may not overlap an output or an input either."""
    return [
        ("training.feature_cache", Path(params.training.feature_cache)),
        ("training.runs_dir", Path(params.training.runs_dir)),
        ("evaluation.judge_cache", Path(params.evaluation.judge_cache)),
    ]


def _real(path: Path) -> Path:
    return Path(os.path.realpath(path))


def _within(inner: Path, outer: Path) -> bool:
    """Both resolved (``_real``), so a string prefix is the containment test: walking
    ``inner.parents`` for the few thousand pairs a layout check compares took 15 of its 20 ms."""
    inner_text, outer_text = str(inner), str(outer)
    return inner_text == outer_text or inner_text.startswith(outer_text.rstrip("/") + "/")


def check_layout(params: Params, *, source: str = "params", cwd: Path | None = None) -> None:
    """Refuse, naming both keys, any output (or cache) that could replace what it must not."""
    cwd = Path.cwd() if cwd is None else cwd
    root = repo_root()
    written = [(stage, output.key, _real(output.path)) for stage, output in all_outputs(params)]
    written += [("cache", key, _real(path)) for key, path in caches(params)]
    protected = [
        ("the working directory", _real(cwd)),
        ("the repository", _real(root)),
        ("the home directory", _real(Path.home())),
        ("the params file", _real(Path(source))),
    ]
    project = [(f"the project's {name}/", _real(root / name)) for name in PROJECT_DIRS]
    reads = inputs(params)

    def refuse(key: str, message: str) -> None:
        raise InputError(message + "; nothing was written", file=source, field=key)

    for stage, key, path in written:
        for what, place in protected + project:
            if _within(place, path):
                refuse(key, f"{path} would {'be' if place == path else 'contain'} {what} ({place})")
        for what, place in project:
            if _within(path, place):
                refuse(
                    key, f"{path} lies inside {what}: outputs go to data/, models/, metrics/ or outside the checkout"
                )
        for read in reads:
            place = _real(read.path)
            if read.producer is None and _within(path, place) and path != place:
                refuse(key, f"{path} lies inside {read.key} ({place}), the user's input; an output never goes there")
            if _within(place, path) and (read.producer is None or not stage.startswith(read.producer)):
                whose = (
                    "the user's input"
                    if read.producer is None
                    else f"an input of a later stage (made by {read.producer})"
                )
                refuse(
                    key,
                    f"{path} would {'be' if place == path else 'contain'} {read.key} ({place}), {whose}; "
                    "an output never replaces an input",
                )
    for n, (_stage, key, path) in enumerate(written):
        for _other_stage, other_key, other in written[n + 1 :]:
            if _within(path, other) or _within(other, path):
                refuse(key, f"{path} overlaps {other_key} ({other}): two outputs (or caches) may not share a path")


def open_outputs(params: Params, stage: str, variant: str | None = None) -> StageOutputs:
    """The owned outputs of one stage run (enter it before the work, write into the staged paths)."""
    return StageOutputs(stage_name(stage, variant), stage_outputs(params, stage, variant))
