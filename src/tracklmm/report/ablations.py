"""The ablation comparison, read back from MLflow: one row per evaluated fine-tuning run.

Every fine-tuning run carries its variant and ablation label as tags (``mlflow.ablation``
in params.yaml, set per ``dvc exp run``) and the evaluation stage's scores as ``eval_*``
metrics; this is what notebooks/compare_ablations.ipynb tabulates and plots.
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

from tracklmm import env
from tracklmm.cli import guarded
from tracklmm.config import load_params
from tracklmm.layout import upstream
from tracklmm.outputs import Output, StageOutputs
from tracklmm.runs.mlflow_runs import data_digest

METRICS = (
    "eval_final",
    "eval_final_ci_low",
    "eval_final_ci_high",
    "eval_accuracy",
    "eval_accuracy_moving_status",
    "eval_accuracy_moving_status_ci_low",
    "eval_accuracy_moving_status_ci_high",
    "eval_accuracy_ego_behaviour",
    "eval_judge",
    "eval_match",
    "eval_match_f1",
)


def evaluated_runs(experiment: str, tracking_uri: str | None = None, *, data_digest: str | None = None) -> list[dict]:
    """Newest first; runs that were never evaluated are left out, and with ``data_digest`` the
    runs on other data (another world, an older version of it)."""
    # mlflow (~1.3 s to import) only where a run is logged or read
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        return []
    runs = client.search_runs(
        [found.experiment_id],
        filter_string="tags.stage = 'finetuning'",
        order_by=["attributes.start_time DESC"],
        max_results=1000,
    )
    rows = []
    for run in runs:
        tags = run.data.tags
        if "eval_final" not in run.data.metrics or (data_digest and tags.get("data_digest") != data_digest):
            continue
        rows.append(
            {
                "run_id": run.info.run_id,
                "ablation": tags.get("ablation", ""),
                "variant": tags.get("variant", ""),
                "dvc_experiment": tags.get("dvc_experiment", ""),
                "seed": tags.get("seed", ""),
                "data": tags.get("data_source", ""),
                "judge_backend": tags.get("eval_judge", ""),
                **{name.removeprefix("eval_"): run.data.metrics.get(name) for name in METRICS},
            }
        )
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


def _with_ci(row: dict, name: str) -> str:
    value, low, high = row.get(name), row.get(f"{name}_ci_low"), row.get(f"{name}_ci_high")
    if value is None:
        return "-"
    return f"{value:.3f} [{low:.2f}, {high:.2f}]" if low is not None and high is not None else f"{value:.3f}"


def markdown_table(rows: list[dict], *, first: str = "ablation") -> str:
    """One row per run: the moving-status accuracy over every such question (ours) and the final
    score, each with its 95 % bootstrap interval, and where the data and the judge came from
    (a synthetic world and a stand-in judge say so in every row)."""
    lines = [
        f"| {first} | variant | moving status, all* | ego behaviour, all* | accuracy | final | Match F1 | data "
        "| judge |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        f1 = row.get("match_f1")
        lines.append(
            f"| {row['ablation']} | {row['variant']} | {_with_ci(row, 'accuracy_moving_status')} | "
            f"{_with_ci(row, 'accuracy_ego_behaviour')} | {_with_ci(row, 'accuracy')} | {_with_ci(row, 'final')} | "
            f"{'-' if f1 is None else f'{f1:.1f}'} | {row['data'] or '-'} | {row['judge_backend'] or '-'} |"
        )
    return "\n".join(lines) + "\n"


SEED_PREFIX = "seed-"


def seeds_table(rows: list[dict]) -> str:
    """The default run and its fine-tuning seeds (ablations named seed-<n>), variant by variant,
    with the spread over seeds of the moving-status accuracy."""

    runs = [r for r in rows if r["ablation"] == "default" or r["ablation"].startswith(SEED_PREFIX)]
    lines = [
        markdown_table(sorted(runs, key=lambda r: (r["variant"], r["ablation"])), first="seed").rstrip("\n"),
        "",
        "| variant | seeds | moving status, all*: mean | min - max |",
        "|---|---|---|---|",
    ]
    for variant in sorted({r["variant"] for r in runs}):
        values = [
            r["accuracy_moving_status"]
            for r in runs
            if r["variant"] == variant and r["accuracy_moving_status"] is not None
        ]
        if values:
            lines.append(
                f"| {variant} | {len(values)} | {statistics.mean(values):.3f} | {min(values):.3f} - {max(values):.3f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """python -m tracklmm.report.ablations: reports/ablations.md and reports/seeds.md from MLflow
    (the runs of the params' experiment on the data the params point at)."""

    env.configure()
    parser = argparse.ArgumentParser(
        prog="python -m tracklmm.report.ablations", description=main.__doc__.splitlines()[0]
    )
    parser.add_argument("--params", default="params.yaml", help="its MLflow experiment and prepared data")
    parser.add_argument("--ablations", default="reports/ablations.md")
    parser.add_argument("--seeds", default="reports/seeds.md")
    args = parser.parse_args(argv)

    def body():
        params = load_params(args.params)
        found = evaluated_runs(
            params.mlflow.experiment, os.environ["MLFLOW_TRACKING_URI"], data_digest=data_digest(upstream(params).index)
        )
        rows = latest_per_ablation(found)
        ablations = [r for r in rows if not r["ablation"].startswith(SEED_PREFIX)]
        outputs = {
            "ablations": Output("--ablations", Path(args.ablations)),
            "seeds": Output("--seeds", Path(args.seeds)),
        }
        with StageOutputs("report ablations", outputs) as outs:
            outs["ablations"].write_text(markdown_table(ablations))
            outs["seeds"].write_text(seeds_table(rows))

    return guarded("ablations", body)


if __name__ == "__main__":
    raise SystemExit(main())
