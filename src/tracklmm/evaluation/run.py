"""The evaluation stage: answers for one fine-tuned variant, the DriveLM metric, MLflow.

Writes ``<out_dir>/<variant>/predictions.json`` (DriveLM prediction format), ``submission.json``
(the challenge's wrapper around it) and
``<metrics_dir>/<variant>.json`` (dvc metrics; labelled synthetic / stand-in judge where so), logs
the scores to the variant's fine-tuning MLflow run and tags its registered version with the final
score. Moving the ``champion`` alias is ``python -m tracklmm.promote``'s, an explicit step: a stage
DVC may skip as cached has no side effects beyond its outputs.
"""

from __future__ import annotations

import json
from pathlib import Path

from tracklmm.config import Evaluation, MLflowSettings, Training, judge_key_missing
from tracklmm.data.index import load_index
from tracklmm.errors import InputError
from tracklmm.evaluation.files import (
    check_predictions_cover,
    has_answers,
    load_questions,
    predictions_of,
    question_tags,
    submission,
)
from tracklmm.evaluation.inference import cached_features, generate_answers, load_bundle_tokenizer
from tracklmm.evaluation.judges import EmbeddingJudge, NoJudge, OpenAIJudge
from tracklmm.evaluation.metric import evaluate
from tracklmm.inputs import examples as ex
from tracklmm.io import write_json
from tracklmm.layout import Upstream, open_outputs
from tracklmm.model.checkpoint import inference_device, load_model
from tracklmm.runs.mlflow_runs import logging_after_the_swap, use_experiment
from tracklmm.runs.registry import registered_name
from tracklmm.tracking.keyobjects import TrackWindows


def make_judge(cfg):
    if cfg.judge == "none":
        return NoJudge()
    if cfg.judge == "embedding":
        return EmbeddingJudge()
    return OpenAIJudge(
        base_url=cfg.judge_url,
        model=cfg.judge_model,
        api_key_env=cfg.judge_key_env,
        cache=cfg.judge_cache,
        temperature=cfg.judge_temperature,
    )


def run_evaluation(
    evaluation: Evaluation, training: Training, mlflow: MLflowSettings, upstream: Upstream, *, variant: str
) -> dict:
    cfg = evaluation
    if mlflow.enabled:  # an unreachable store fails the stage before any work or output
        use_experiment(mlflow.experiment)
    index = load_index(upstream.index)
    checkpoint = upstream.finetuned / variant / "checkpoint"
    if not (checkpoint / "config.json").is_file():
        raise InputError("no fine-tuned checkpoint for this variant (run finetuning first)", file=checkpoint)
    questions_path = upstream.drivelm_dir / f"{cfg.split}_questions.json"
    questions = load_questions(questions_path)
    scored = has_answers(questions, file=questions_path)
    if scored and cfg.judge == "openai" and (missing := judge_key_missing(cfg.judge_key_env)):
        raise InputError(missing, file=questions_path, field="evaluation.judge_key_env")
    examples = ex.drivelm_examples(upstream.drivelm_dir / f"{cfg.split}_llama.json")
    device, dtype = inference_device()
    model = load_model(checkpoint, device=device, dtype=dtype)
    tokenizer = load_bundle_tokenizer(checkpoint)
    if model.cfg.variant == "video":
        examples = ex.with_video_frames(examples, index.open_nuscenes(), model.cfg.video_frames)

    windows = TrackWindows.load(upstream.windows) if model.cfg.variant == "tracks" else None
    with open_outputs("evaluation", evaluation, variant) as outs:
        features = cached_features(training.feature_cache, index.dataroot, model.cfg.clip, examples, device=device)
        answers, timing = generate_answers(
            model,
            tokenizer,
            examples,
            features=features,
            windows=windows,
            batch_size=cfg.batch_size,
            max_new_tokens=cfg.max_new_tokens,
            max_length=training.finetuning.max_length,
            track_source=cfg.track_source,
            mcq=cfg.mcq_answer,
        )
        predictions = predictions_of(examples, answers)
        check_predictions_cover(questions, predictions, file=questions_path)
        data = "synthetic world" if index.synthetic else "nuScenes"
        if scored:
            judge = make_judge(cfg)
            try:
                result = evaluate(
                    questions,
                    {p["id"]: p["answer"] for p in predictions},
                    judge=judge,
                    mode=cfg.mode,
                    preset=cfg.preset,
                    judge_failures=cfg.judge_failures,
                )
            except InputError as err:  # a ground-truth problem found while scoring: the questions file's
                raise InputError(err.message, file=err.file or questions_path, field=err.field) from None
            result["label"] = f"{data}, {judge.backend} judge{' (stand-in)' if judge.stand_in else ''}"
        else:
            result = {
                "scored": False,
                "label": f"{data}, not scored",
                "reason": "a questions-only file (the challenge's test set): its answers are held by the challenge "
                "server; submission.json is what to send",
                "counts": {"questions": len(predictions), "by_tag": question_tags(questions)},
            }
        result.update(
            variant=variant,
            split=cfg.split,
            synthetic_world=index.synthetic,
            runtime=timing,
            track_source=cfg.track_source,
            tracker_tracks_are_gt=cfg.track_source == "tracker"
            and bool(windows)
            and cfg.split in windows.content.get("gt_only_splits", []),
        )
        out_dir, metrics_path = outs["out_dir"], outs["metrics"]
        write_json(out_dir / "predictions.json", predictions, indent=1)
        wrapper = cfg.submission.model_dump()
        method = f"{wrapper['method']}-{variant}"
        write_json(out_dir / "submission.json", submission(wrapper, method, predictions), indent=1)
        write_json(metrics_path, result, indent=1)
    if mlflow.enabled:
        with logging_after_the_swap():
            _log(mlflow.experiment, checkpoint, variant, result)
    return result


def _log(experiment: str, checkpoint: Path, variant: str, result: dict) -> None:
    # mlflow (~1.3 s to import) only where a run is logged or read
    from mlflow.tracking import MlflowClient

    use_experiment(experiment)
    meta = json.loads((checkpoint / "config.json").read_text())
    run_id = meta.get("mlflow_run_id")
    client = MlflowClient()
    if not result.get("scored", True):
        if run_id:
            client.set_tag(run_id, f"eval_{result['split']}", "predictions only (questions-only file, not scored)")
        return
    final = result["final"]["score"]
    metrics = {
        "eval_final": final,
        "eval_accuracy": result["accuracy"],
        "eval_judge": result["judge"]["score"],
        "eval_match": result["match"]["score"],
        "eval_match_f1": result["match"]["f1_mean"],
    }
    low_high = {"eval_final": result["final"].get("ci95"), "eval_accuracy": result.get("accuracy_ci95")}
    for kind, entry in result["by_kind"].items():
        name = f"eval_accuracy_{kind.replace(' ', '_').replace('/', '_')}"
        chosen = entry.get("unfiltered", entry)  # fixed mode: every question of the kind (ours)
        metrics[name] = chosen["accuracy"]
        low_high[name] = chosen.get("accuracy_ci95")
    for name, bounds in low_high.items():
        if bounds:
            metrics[f"{name}_ci_low"], metrics[f"{name}_ci_high"] = bounds
    if run_id:
        for key, value in metrics.items():
            if value is not None:
                client.log_metric(run_id, key, float(value))
        client.set_tag(
            run_id, "eval_judge", result["judge"]["backend"] + (" (stand-in)" if result["judge"]["stand_in"] else "")
        )
    name = registered_name("finetuning", variant)
    versions = [v for v in client.search_model_versions(f"name='{name}'") if v.run_id == run_id]
    if not versions:
        return
    version = max(versions, key=lambda v: int(v.version))
    client.set_model_version_tag(name, version.version, "final_score", str(final))
    client.set_model_version_tag(name, version.version, "final_partial", str(bool(result["final"]["partial"])).lower())
    client.set_model_version_tag(name, version.version, "eval_split", result["split"])
