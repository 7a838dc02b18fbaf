"""One Markdown table and one bar plot across the evaluated variants, labelled with their data
and judge (a synthetic world and a stand-in judge are never presented as the paper's setting)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tracklmm.config import Report, Training
from tracklmm.errors import InputError
from tracklmm.evaluation.breakdown import RESAMPLES, accuracy_items
from tracklmm.evaluation.files import load_questions
from tracklmm.io import read_json, write_json
from tracklmm.layout import Upstream, open_outputs

# The report's first line: a reader of reports/results.md learns where it comes from.
REPORT_HEADER = "<!-- written by the tracklmm report stage; every run replaces this file -->"


def _ci(entry) -> str:
    return f" [{entry[0]:.2f}, {entry[1]:.2f}]" if entry else ""


def _kind(m: dict, kind: str) -> dict | None:
    entry = (m.get("by_kind") or {}).get(kind)
    return entry.get("unfiltered", entry) if entry else None


def _kind_cell(m: dict, kind: str) -> str:
    entry = _kind(m, kind)
    if entry is None or entry.get("accuracy") is None:
        return "-"
    counted = entry.get("n", entry.get("scored"))
    return f"{entry['accuracy']:.3f}{_ci(entry.get('accuracy_ci95'))} ({entry['correct']}/{counted})"


COLUMNS = [
    ("Accuracy", lambda m: m["accuracy"], lambda m: f"{m['accuracy']:.3f}{_ci(m.get('accuracy_ci95'))}"),
    (
        "Moving status, all*",
        lambda m: (_kind(m, "moving status") or {}).get("accuracy"),
        lambda m: _kind_cell(m, "moving status"),
    ),
    (
        "Ego behaviour, all*",
        lambda m: (_kind(m, "ego behaviour") or {}).get("accuracy"),
        lambda m: _kind_cell(m, "ego behaviour"),
    ),
    ("Judge", lambda m: m["judge"]["score"], lambda m: f"{m['judge']['score']:.2f}"),
    ("B1", lambda m: m["language"]["Bleu_1"], lambda m: f"{m['language']['Bleu_1']:.3f}"),
    ("ROUGE-L", lambda m: m["language"]["ROUGE_L"], lambda m: f"{m['language']['ROUGE_L']:.3f}"),
    ("CIDEr", lambda m: m["language"]["CIDEr"], lambda m: f"{m['language']['CIDEr']:.3f}"),
    ("Match F1", lambda m: m["match"]["f1_mean"], lambda m: f"{m['match']['f1_mean']:.1f}"),
    ("Match", lambda m: m["match"]["score"], lambda m: f"{m['match']['score']:.2f}"),
    ("Final", lambda m: m["final"]["score"], lambda m: f"{m['final']['score']:.3f}{_ci(m['final'].get('ci95'))}"),
]
NAMES = {
    "image": "DriveLM (image)",
    "video": "DriveLM + video",
    "tracks": "Ours (tracks)",
    "tracks_nopretrain": "Ours, no pretraining",
}


def _cell(m: dict, value, render) -> str:
    try:
        return "-" if value(m) is None else render(m)
    except (KeyError, TypeError):
        return "-"


def paired_differences(correct: dict[str, dict[str, list[bool]]], pairs: list[tuple[str, str]]) -> dict:
    """Accuracy of ``a`` minus ``b`` per kind, over the same questions, with a 95 % paired
    bootstrap interval (questions resampled, both variants together)."""

    out = {}
    for a, b in pairs:
        if a not in correct or b not in correct:
            continue
        for kind in sorted(set(correct[a]) & set(correct[b])):
            diff = np.asarray(correct[a][kind], dtype=float) - np.asarray(correct[b][kind], dtype=float)
            rng = np.random.default_rng(0)
            means = diff[rng.integers(0, len(diff), size=(RESAMPLES, len(diff)))].mean(axis=1)
            out[f"{a} - {b}: {kind}"] = {
                "difference": round(float(diff.mean()), 4),
                "n": len(diff),
                "ci95": [round(float(np.percentile(means, 2.5)), 4), round(float(np.percentile(means, 97.5)), 4)],
            }
    return out


def _correct_by_kind(questions: dict, predictions_path: Path) -> dict[str, list[bool]]:
    answers = {p["id"]: p["answer"] for p in json.loads(predictions_path.read_text())}
    out: dict[str, list[bool]] = {}
    for row in accuracy_items(questions, answers, set()):
        out.setdefault(row["kind"], []).append(row["correct"])
    return out


def _slim(m: dict) -> dict:
    """What the report shows of one variant's metrics (report.json keeps it: the README is
    rendered from that file alone)."""
    if not m.get("scored", True):
        return {key: m[key] for key in ("scored", "label", "split", "reason", "counts") if key in m}
    return {
        "scored": True,
        "label": m["label"],
        "split": m["split"],
        "accuracy": m["accuracy"],
        "accuracy_ci95": m.get("accuracy_ci95"),
        "by_kind": m.get("by_kind", {}),
        "judge": {
            "score": m["judge"]["score"],
            "stand_in": m["judge"]["stand_in"],
            "backend": m["judge"].get("backend"),
        },
        "language": {k: m["language"][k] for k in ("Bleu_1", "ROUGE_L", "CIDEr")},
        "match": {"f1_mean": m["match"]["f1_mean"], "score": m["match"]["score"]},
        "final": {"score": m["final"]["score"], "ci95": m["final"].get("ci95"), "partial": m["final"]["partial"]},
        "counts": m["counts"],
    }


_SCORED_FIELDS = (
    "label",
    "split",
    "accuracy",
    "judge.score",
    "judge.stand_in",
    "language.Bleu_1",
    "language.ROUGE_L",
    "language.CIDEr",
    "match.f1_mean",
    "match.score",
    "final.score",
    "final.partial",
    "counts.tag_0",
    "counts.dropped_by_graph",
)


def _checked_metrics(path: Path) -> dict:
    """One evaluation metrics file, refused (file and field named) when it lacks what the report shows."""
    metrics = read_json(path, what="evaluation metrics")
    if not isinstance(metrics, dict):
        raise InputError("an evaluation metrics file is one JSON object", file=path)
    for dotted in _SCORED_FIELDS if metrics.get("scored", True) else ("label", "split"):
        value = metrics
        for key in dotted.split("."):
            if not isinstance(value, dict) or key not in value:
                raise InputError("missing (is this file from the evaluation stage?)", file=path, field=dotted)
            value = value[key]
    return metrics


def build_summary(
    metrics_dir: str | Path,
    variants: list[str],
    *,
    predictions_dir: Path | None = None,
    questions_dir: Path | None = None,
) -> dict:
    """The table's numbers per variant; with the predictions and the DriveLM question files (of
    the one split every variant was evaluated on), the paired differences between variants."""
    rows = {}
    for variant in variants:
        path = Path(metrics_dir) / f"{variant}.json"
        if not path.is_file():
            raise InputError("no evaluation metrics for this variant (run the evaluation stage)", file=path)
        rows[variant] = _checked_metrics(path)
    scored = [v for v, m in rows.items() if m.get("scored", True)]
    splits = {m["split"] for m in rows.values()}
    questions_path = None
    if questions_dir is not None and len(splits) == 1:
        questions_path = Path(questions_dir) / f"{next(iter(splits))}_questions.json"
    differences = {}
    if predictions_dir is not None and questions_path is not None and questions_path.is_file() and len(scored) > 1:
        questions = load_questions(questions_path)
        correct = {
            v: _correct_by_kind(questions, Path(predictions_dir) / v / "predictions.json")
            for v in scored
            if (Path(predictions_dir) / v / "predictions.json").is_file()
        }
        pairs = [(a, b) for a in ("tracks", "tracks_nopretrain") for b in ("image", "video")] + [("video", "image")]
        differences = paired_differences(correct, pairs)
    return {
        "synthetic_world": any(m.get("synthetic_world", True) for m in rows.values()),
        "label": "; ".join(sorted({m["label"] for m in rows.values()})),
        "split": ", ".join(sorted({m["split"] for m in rows.values()})),
        "variants": {
            v: {c: _value(m, value) if v in scored else None for c, value, _ in COLUMNS} for v, m in rows.items()
        },
        "rows": {v: _slim(m) for v, m in rows.items()},
        "paired_differences": differences,
    }


def render(summary: dict) -> str:
    """The report's Markdown, from the summary alone (what report.json holds)."""
    rows = summary["rows"]
    unscored = [v for v, m in rows.items() if not m.get("scored", True)]
    scored = {v: m for v, m in rows.items() if v not in unscored}
    lines = [
        f"# Results ({summary['label']}; {summary['split']} split)",
        "",
        "| Method | " + " | ".join(c for c, _, _ in COLUMNS) + " |",
        "|---" * (len(COLUMNS) + 1) + "|",
    ]
    for variant, m in rows.items():
        cells = ["-" if variant in unscored else _cell(m, value, shown) for _, value, shown in COLUMNS]
        lines.append(f"| {NAMES.get(variant, variant)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Final = 0.4 judge/100 + 0.2 language + 0.2 match/100 + 0.2 accuracy (DriveLM challenge formula); "
        "[a, b]: 95 % bootstrap interval over questions.",
        "\\* ours, not the challenge's: every question of the kind scored, whatever the challenge's graph filter "
        "drops (fixed mode); correct / questions in brackets.",
    ]
    if scored:
        first = next(iter(scored.values()))
        counts = first["counts"]
        lines += [
            "",
            f"What the challenge's accuracy counts: {counts['tag_0']} accuracy questions scored, "
            f"{counts['dropped_by_graph']} questions dropped by its graph filter (QA 0's answer named no object "
            "within 16 px), per kind:",
            "",
            "| kind | in the file | scored by the challenge | dropped by its graph filter | majority-answer prior |",
            "|---|---|---|---|---|",
        ]
        for kind, entry in sorted(first.get("by_kind", {}).items()):
            lines.append(
                f"| {kind} | {entry['in_file']} | {entry['scored']} | {entry['dropped_by_graph']} | "
                f"{entry['prior_accuracy']:.3f} |"
            )
    if summary["paired_differences"]:
        lines += [
            "",
            "Paired differences in accuracy (ours, every question of the kind; 95 % paired bootstrap):",
            "",
            "| difference | kind | questions | accuracy difference [95 %] |",
            "|---|---|---|---|",
        ]
        for name, entry in summary["paired_differences"].items():
            pair, kind = name.split(": ")
            lines.append(f"| {pair} | {kind} | {entry['n']} | {entry['difference']:+.3f}{_ci(entry['ci95'])} |")
    if any(m["final"]["partial"] for m in scored.values()):
        lines.append(
            f"Partial finals (judge missing): {', '.join(v for v, m in scored.items() if m['final']['partial'])}."
        )
    if unscored:
        lines.append(
            f"Not scored ({', '.join(unscored)}): a questions-only file (the challenge's test set); its "
            "submission.json goes to the challenge server."
        )
    if any(m.get("judge", {}).get("stand_in") for m in scored.values()):
        lines.append(
            "The judge column comes from an offline stand-in judge, not ChatGPT: not comparable with the paper."
        )
    return "\n".join(lines) + "\n"


def _value(m: dict, value):
    try:
        return value(m)
    except (KeyError, TypeError):
        return None


def run_report(report: Report, training: Training, upstream: Upstream) -> dict:
    """The report stage: the table, its summary (dvc metrics) and the plot, as owned outputs, for
    every variant the pipeline fine-tunes and evaluates (``training.variants``)."""
    summary = build_summary(
        upstream.evaluation_metrics,
        training.variants,
        predictions_dir=upstream.evaluation_dir,
        questions_dir=upstream.drivelm_dir,
    )
    text = render(summary)
    # matplotlib only where a figure is drawn
    import matplotlib

    matplotlib.use("Agg")
    # matplotlib only where a figure is drawn
    import matplotlib.pyplot as plt

    with open_outputs("report", report) as outs:
        markdown_path, plot_path, summary_path = outs["markdown"], outs["plot"], outs["summary"]
        Path(markdown_path).write_text(REPORT_HEADER + "\n" + text)
        write_json(summary_path, summary, indent=1)
        metrics = ["Accuracy", "Moving status, all*", "Ego behaviour, all*", "Final"]
        rows = summary["variants"]
        fig, ax = plt.subplots(figsize=(7, 3.5))
        width = 0.8 / max(len(rows), 1)
        for n, (variant, values) in enumerate(rows.items()):
            ax.bar(
                [i + n * width for i in range(len(metrics))],
                [values[m] or 0 for m in metrics],
                width,
                label=NAMES.get(variant, variant),
            )
        ax.set_xticks([i + width * (len(rows) - 1) / 2 for i in range(len(metrics))], metrics)
        ax.set_ylim(0, 1)
        ax.set_title(text.splitlines()[0].removeprefix("# "), fontsize=8)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(plot_path, format="png", dpi=120)
        plt.close(fig)
    return summary
