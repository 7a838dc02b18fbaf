"""README numbers come from the metrics (issue 20): its results block is the report rendered from
metrics/report.json, which holds the evaluation metrics files' own numbers; its tables of seeds
and ablations are the files the report tools wrote. No number in those blocks can drift."""

from __future__ import annotations

import json
import re

from conftest import REPO

from tracklmm.outputs import REPORT_HEADER
from tracklmm.report.table import _slim, render

README = (REPO / "README.md").read_text()


def block(name: str) -> str:
    match = re.search(rf"<!-- {name}:begin -->\n(.*?)<!-- {name}:end -->", README, re.S)
    assert match, f"README has no {name} block"
    return match.group(1)


def test_the_readme_results_are_the_report_of_the_committed_metrics():
    summary = json.loads((REPO / "metrics" / "report.json").read_text())
    text = render(summary)
    assert (REPO / "reports" / "results.md").read_text() == REPORT_HEADER + "\n" + text
    assert block("results") == text.split("\n", 1)[1].lstrip("\n")  # the title line is the README's heading
    for variant, row in summary["rows"].items():
        metrics = json.loads((REPO / "metrics" / "evaluation" / f"{variant}.json").read_text())
        assert row == _slim(metrics), variant


def test_the_readme_tables_of_seeds_and_ablations_are_the_written_files():
    for name in ("seeds", "ablations"):
        assert block(name) == (REPO / "reports" / f"{name}.md").read_text(), name
