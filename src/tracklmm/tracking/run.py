"""The tracking stage: detections -> tracks -> AMOTA -> per-question key-object windows.

Writes under ``out_dir``: ``detections.json`` (simulated detector only), ``tracks.json``
(nuScenes tracking-results format, every sample of every split), ``windows.json`` (GT and
tracker key-object windows per QA id of the DriveLM sets and the annotation data); and the
devkit's tracking metrics on ``eval_split`` to ``metrics`` (dvc metrics), also logged to MLflow.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
from pathlib import Path

import numpy as np

from tracklmm.config import Params
from tracklmm.data.ctag import parse_ctags
from tracklmm.data.index import DataIndex, load_index
from tracklmm.errors import InputError
from tracklmm.io import read_json, write_json
from tracklmm.layout import open_outputs
from tracklmm.tracking.boxes import TRACKING_CLASSES, FrameBoxes
from tracklmm.tracking.detections import DetectorNoise, load_results, results_file, simulate_detections
from tracklmm.tracking.keyobjects import KeyObjectConfig, build_frame, match_ctags, select
from tracklmm.tracking.tracker import TrackerConfig, track_scene

TARGET_MATCH_M = 2.0  # a tracker track this close to a GT target stands for it


def scene_samples(nusc, scene_token: str) -> list[str]:
    tokens, token = [], nusc.get("scene", scene_token)["first_sample_token"]
    while token:
        tokens.append(token)
        token = nusc.get("sample", token)["next"]
    return tokens


def run_tracker(nusc, scenes: list[str], detections: dict[str, FrameBoxes], config: TrackerConfig,
                timing: dict | None = None) -> dict[str, FrameBoxes]:
    """Track every scene; ``timing`` (if given) receives the tracker's own seconds and frames."""
    import time

    tracks = {}
    spent, frames_done = 0.0, 0
    for scene in scenes:
        samples = scene_samples(nusc, scene)
        frames = []
        for token in samples:
            boxes = detections[token]
            boxes = boxes.subset(np.isin(boxes.name.astype(str), TRACKING_CLASSES))
            frames.append((nusc.get("sample", token)["timestamp"] / 1e6, boxes))
        start = time.perf_counter()
        results = track_scene(frames, config)
        spent += time.perf_counter() - start
        frames_done += len(frames)
        for token, result in zip(samples, results):
            result.track_id = np.array([f"{scene[:8]}-{tid}" for tid in result.track_id], dtype=object)
            tracks[token] = result
    if timing is not None:
        timing.update(tracker_s=spent, frames=frames_done)
    return tracks


def evaluate_tracks(index: DataIndex, tracks_path: Path, split_name: str, out_dir: Path) -> dict:
    """The devkit's tracking evaluation (AMOTA, AMOTP, MOTA, IDS, ...) on one split."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.tracking.evaluate import TrackingEval

    with contextlib.redirect_stdout(io.StringIO()):
        evaluator = TrackingEval(config_factory("tracking_nips_2019"), str(tracks_path), eval_set=split_name,
                                 output_dir=str(out_dir), nusc_version=index.version, nusc_dataroot=str(index.dataroot),
                                 verbose=False)
        metrics, _ = evaluator.evaluate()
    summary = metrics.serialize()
    keys = ("amota", "amotp", "recall", "motar", "mota", "motp", "mt", "ml", "faf", "tp", "fp", "fn", "ids", "frag")

    def finite(value):  # the devkit reports NaN for a class without ground truth in the split
        return float(value) if np.isfinite(value) else None

    return {key: finite(summary[key]) for key in keys if key in summary} | {
        "per_class_amota": {name: finite(v) for name, v in summary["label_metrics"]["amota"].items()}}


def _questions(drivelm_dir: Path, annotation_path: Path) -> tuple[list[dict], list[dict]]:
    drivelm = []
    for name in ("train_llama.json", "val_llama.json", "test_llama.json", "base_llama.json"):
        path = drivelm_dir / name
        if path.is_file():
            drivelm.extend(read_json(path, what="DriveLM LLaMA-format set"))
    annotation = read_json(annotation_path, what="annotation QAs") if annotation_path.is_file() else []
    return drivelm, annotation


def build_windows(nusc, tracks: dict[str, FrameBoxes], drivelm: list[dict], annotation: list[dict],
                  cfg: KeyObjectConfig) -> tuple[dict, dict]:
    frames, pools, questions = {}, {}, {}
    stats = {"questions": 0, "ctags": 0, "ctags_unmatched_gt": 0, "ctags_unmatched_tracker": 0,
             "targets_unmatched_tracker": 0}

    def frame_of(sample_token: str):
        if sample_token not in frames:
            frames[sample_token], pools[sample_token] = build_frame(nusc, sample_token, tracks, cfg)
        return pools[sample_token]

    for record in drivelm:
        sample = record["sample_token"]
        pool = frame_of(sample)
        tags = parse_ctags(record["conversations"][0]["value"], field=f"{record['id']}.question")
        entry = {"sample_token": sample}
        for source in ("gt", "tracker"):
            forced = match_ctags(nusc, sample, pool[source], tags)
            stats[f"ctags_unmatched_{source}"] += sum(m is None for m in forced)
            entry[source] = select(pool[source], forced, cfg.max_objects)
        stats["ctags"] += len(tags)
        questions[record["id"]] = entry
    for record in annotation:
        sample = record["sample_token"]
        pool = frame_of(sample)
        for qa in record["qa"]:
            forced_gt, forced_tracker = [], []
            if qa["target"] != "ego":
                instance = record["objects"][qa["target"]]["instance_token"]
                if instance in pool["gt"].ids:
                    gt_index = pool["gt"].ids.index(instance)
                    forced_gt.append(gt_index)
                    if len(pool["tracker"].ids):
                        gaps = np.linalg.norm(pool["tracker"].centers[:, :2] - pool["gt"].centers[gt_index, :2], axis=1)
                        nearest = int(gaps.argmin())
                        forced_tracker.append(nearest if gaps[nearest] <= TARGET_MATCH_M else None)
                    if not forced_tracker or forced_tracker[0] is None:
                        stats["targets_unmatched_tracker"] += 1
            questions[qa["id"]] = {"sample_token": sample, "gt": select(pool["gt"], forced_gt, cfg.max_objects),
                                   "tracker": select(pool["tracker"], forced_tracker, cfg.max_objects)}
    stats["questions"] = len(questions)
    stats["frames"] = len(frames)
    return {"window": cfg.window, "max_objects": cfg.max_objects, "frames": frames, "questions": questions}, stats


def run_tracking(params: Params, progress: bool = True) -> dict:
    cfg = params.tracking
    if params.mlflow.enabled:  # an unreachable store fails the stage before any work or output
        from tracklmm.runs.mlflow_runs import use_experiment

        use_experiment(params.mlflow.experiment)
    index = load_index(cfg.index)
    split_name = cfg.devkit_eval_split or index.splits.get(cfg.eval_split, {}).get("devkit_split")
    if split_name is None:
        raise InputError("no devkit split name for the evaluation split; set tracking.devkit_eval_split",
                         field="tracking.devkit_eval_split")
    nusc = index.open_nuscenes()
    scenes = [token for split in ("train", "val", "test", "base") if split in index.splits
              for token in index.scene_tokens(split)]
    samples = [token for scene in scenes for token in scene_samples(nusc, scene)]
    outputs: dict[str, dict] = {}

    if cfg.external_tracks:
        tracks = load_results(cfg.external_tracks, samples, tracking=True)
        source = f"external:{Path(cfg.external_tracks).name}"
    else:
        if cfg.detections == "simulated":
            noise = DetectorNoise(**cfg.simulated_detector.model_dump())
            detections = simulate_detections(nusc, samples, noise, params.seed)
            outputs["detections.json"] = results_file(detections, tracking=False)
        else:
            detections = load_results(cfg.detections, samples, tracking=False)
    key_cfg = KeyObjectConfig(**cfg.key_objects.model_dump())
    drivelm, annotation = _questions(Path(cfg.drivelm_dir), Path(cfg.annotation))

    with open_outputs(params, "tracking") as outs:
        if not cfg.external_tracks:
            tracker = cfg.tracker
            timing: dict = {}
            tracks = run_tracker(nusc, scenes, detections,
                                 TrackerConfig(dict(tracker.gates), tracker.max_age, tracker.matching, tracker.motion),
                                 timing)
            source = f"{cfg.detections} detections, {tracker.matching} {tracker.motion} tracker"
        outputs["tracks.json"] = results_file(tracks, tracking=True)
        windows, window_stats = build_windows(nusc, tracks, drivelm, annotation, key_cfg)
        outputs["windows.json"] = windows
        staged = outs["tracking.out_dir"]
        for name, content in outputs.items():
            write_json(staged / name, content)
        with tempfile.TemporaryDirectory() as scratch:  # the devkit's own output carries timestamps: not an out
            metrics = evaluate_tracks(index, staged / "tracks.json", split_name, Path(scratch))
        summary = {"synthetic_world": index.synthetic, "source": source, "eval_split": split_name, **metrics,
                   "key_objects": window_stats}
        if not cfg.external_tracks:
            summary["tracker_ms_per_frame"] = 1000 * timing["tracker_s"] / max(timing["frames"], 1)
        write_json(outs["tracking.metrics"], summary, indent=1)
    if params.mlflow.enabled:  # what was written, after the swap
        from tracklmm.runs.mlflow_runs import log_stage_run

        log_stage_run("tracking", experiment=params.mlflow.experiment, params=cfg.model_dump(),
                      metrics={k: v for k, v in metrics.items() if isinstance(v, float)},
                      tags={"data_source": "synthetic" if index.synthetic else "nuscenes", "tracks": source},
                      artifacts=[Path(cfg.metrics)])
    return summary
