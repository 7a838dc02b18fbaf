"""One Markdown table and one bar plot across the evaluated variants, labelled with their data
and judge (a synthetic world and a stand-in judge are never presented as the paper's setting)."""

from __future__ import annotations

import json
from pathlib import Path

from tracklmm.config import Params
from tracklmm.errors import InputError
from tracklmm.io import write_json
from tracklmm.layout import open_outputs
from tracklmm.outputs import REPORT_HEADER

COLUMNS = [("Accuracy", lambda m: m["accuracy"], "{:.3f}"), ("Motion acc.", lambda m: m.get("accuracy_by_kind", {}).get("motion"), "{:.3f}"),
           ("Judge", lambda m: m["judge"]["score"], "{:.2f}"), ("B1", lambda m: m["language"]["Bleu_1"], "{:.3f}"),
           ("B2", lambda m: m["language"]["Bleu_2"], "{:.3f}"), ("B3", lambda m: m["language"]["Bleu_3"], "{:.3f}"),
           ("B4", lambda m: m["language"]["Bleu_4"], "{:.3f}"), ("ROUGE-L", lambda m: m["language"]["ROUGE_L"], "{:.3f}"),
           ("CIDEr", lambda m: m["language"]["CIDEr"], "{:.3f}"), ("Match", lambda m: m["match"]["score"], "{:.2f}"),
           ("Final", lambda m: m["final"]["score"], "{:.3f}")]
NAMES = {"image": "DriveLM (image)", "video": "DriveLM + video", "tracks": "Ours (tracks)",
         "tracks_nopretrain": "Ours, no pretraining"}


def _cell(value, fmt: str) -> str:
    return "-" if value is None else fmt.format(value)


def build_report(metrics_dir: str | Path, variants: list[str]) -> tuple[str, dict]:
    rows = {}
    for variant in variants:
        path = Path(metrics_dir) / f"{variant}.json"
        if not path.is_file():
            raise InputError("no evaluation metrics for this variant (run the evaluation stage)", file=path)
        rows[variant] = json.loads(path.read_text())
    labels = sorted({m["label"] for m in rows.values()})
    split = sorted({m["split"] for m in rows.values()})
    lines = [f"# Results ({'; '.join(labels)}; {', '.join(split)} split)", "",
             "| Method | " + " | ".join(c for c, _, _ in COLUMNS) + " |",
             "|---" * (len(COLUMNS) + 1) + "|"]
    unscored = [v for v, m in rows.items() if not m.get("scored", True)]
    for variant, m in rows.items():
        cells = [_cell(None if variant in unscored else get(m), fmt) for _, get, fmt in COLUMNS]
        lines.append(f"| {NAMES.get(variant, variant)} | " + " | ".join(cells) + " |")
    partial = [v for v, m in rows.items() if v not in unscored and m["final"]["partial"]]
    lines += ["", "Final = 0.4 judge/100 + 0.2 language + 0.2 match/100 + 0.2 accuracy (DriveLM challenge formula).",
              "Motion acc. = exact-match accuracy on the moving-status and ego-behaviour questions."]
    if partial:
        lines.append(f"Partial finals (judge missing): {', '.join(partial)}.")
    if unscored:
        lines.append(f"Not scored ({', '.join(unscored)}): a questions-only file (the challenge's test set); its "
                     "submission.json goes to the challenge server.")
    if any(m.get("judge", {}).get("stand_in") for m in rows.values()):
        lines.append("The judge column comes from an offline stand-in judge, not ChatGPT: not comparable with the paper.")
    summary = {"synthetic_world": any(m.get("synthetic_world", True) for m in rows.values()), "label": "; ".join(labels),
               "variants": {v: {c: None if v in unscored else get(m) for c, get, _ in COLUMNS} for v, m in rows.items()}}
    return "\n".join(lines) + "\n", summary


def write_report(params: Params) -> dict:
    """The report stage: the table, its summary (dvc metrics) and the plot, as owned outputs."""
    cfg = params.report
    text, summary = build_report(cfg.metrics_dir, cfg.variants)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open_outputs(params, "report") as outs:
        markdown_path, plot_path, summary_path = outs.paths()
        Path(markdown_path).write_text(REPORT_HEADER + "\n" + text)
        write_json(summary_path, summary, indent=1)
        metrics = ["Accuracy", "Motion acc.", "Final"]
        rows = summary["variants"]
        fig, ax = plt.subplots(figsize=(7, 3.5))
        width = 0.8 / max(len(rows), 1)
        for n, (variant, values) in enumerate(rows.items()):
            ax.bar([i + n * width for i in range(len(metrics))], [values[m] or 0 for m in metrics], width,
                   label=NAMES.get(variant, variant))
        ax.set_xticks([i + width * (len(rows) - 1) / 2 for i in range(len(metrics))], metrics)
        ax.set_ylim(0, 1)
        ax.set_title(text.splitlines()[0].removeprefix("# "), fontsize=8)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(plot_path, format="png", dpi=120)
        plt.close(fig)
    return summary
