"""The ablation comparison, read back from MLflow: one row per evaluated fine-tuning run.

Every fine-tuning run carries its variant and ablation label as tags (``mlflow.ablation``
in params.yaml, set per ``dvc exp run``) and the evaluation stage's scores as ``eval_*``
metrics; this is what notebooks/compare_ablations.ipynb tabulates and plots.
"""

from __future__ import annotations

METRICS = ("eval_final", "eval_accuracy", "eval_motion_accuracy", "eval_judge", "eval_match")


def evaluated_runs(experiment: str, tracking_uri: str | None = None) -> list[dict]:
    """Newest first; runs that were never evaluated are left out."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        return []
    runs = client.search_runs([found.experiment_id], filter_string="tags.stage = 'finetuning'",
                              order_by=["attributes.start_time DESC"], max_results=1000)
    rows = []
    for run in runs:
        if "eval_final" not in run.data.metrics:
            continue
        tags = run.data.tags
        rows.append({"run_id": run.info.run_id, "ablation": tags.get("ablation", ""), "variant": tags.get("variant", ""),
                     "dvc_experiment": tags.get("dvc_experiment", ""), "data": tags.get("data_source", ""),
                     "judge_backend": tags.get("eval_judge", ""),
                     **{name.removeprefix("eval_"): run.data.metrics.get(name) for name in METRICS}})
    return rows


def latest_per_ablation(rows: list[dict]) -> list[dict]:
    """The newest run of each (ablation, variant): reruns do not stack up in the table."""
    seen, out = set(), []
    for row in rows:
        key = (row["ablation"], row["variant"])
        if key not in seen:
            seen.add(key)
            out.append(row)
    return sorted(out, key=lambda r: (r["ablation"], r["variant"]))


def markdown_table(rows: list[dict]) -> str:
    columns = ["ablation", "variant", "final", "accuracy", "motion_accuracy", "judge", "match", "data", "judge_backend"]
    lines = ["| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]
    for row in rows:
        cells = [f"{row[c]:.3f}" if isinstance(row[c], float) else str(row[c] or "-") for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
