"""The results the docs state come from the metrics: README's results block is the report rendered
from metrics/report.json, which holds the evaluation metrics files' own numbers; the tables of
seeds and ablations (docs/ablations.md) are the files the report tools wrote; the sentences
around them are checked against those numbers."""

from __future__ import annotations

import json
import re

from conftest import REPO

from tracklmm.report.table import REPORT_HEADER, _slim, render

README = (REPO / "README.md").read_text()
ABLATIONS = (REPO / "docs" / "ablations.md").read_text()


def block(name: str, page: str = README) -> str:
    match = re.search(rf"<!-- {name}:begin -->\n(.*?)<!-- {name}:end -->", page, re.S)
    assert match, f"no {name} block"
    return match.group(1)


def test_the_readme_results_are_the_report_of_the_committed_metrics():
    summary = json.loads((REPO / "metrics" / "report.json").read_text())
    text = render(summary)
    assert (REPO / "reports" / "results.md").read_text() == REPORT_HEADER + "\n" + text
    assert block("results") == text.split("\n", 1)[1].lstrip("\n")  # the title line is the README's heading
    for variant, row in summary["rows"].items():
        metrics = json.loads((REPO / "metrics" / "evaluation" / f"{variant}.json").read_text())
        assert row == _slim(metrics), variant


def test_the_tables_of_seeds_and_ablations_are_the_written_files():
    for name in ("seeds", "ablations"):
        assert block(name, ABLATIONS) == (REPO / "reports" / f"{name}.md").read_text(), name


def test_the_readme_claims_about_motion_hold():
    """What "What this run shows" says, checked on the committed metrics: change the run, and this
    test says which sentence to rewrite."""
    summary = json.loads((REPO / "metrics" / "report.json").read_text())
    assert "The ego track helps on the question it exists for" in README
    for other in ("image", "video"):
        ego = summary["paired_differences"][f"tracks - {other}: ego behaviour"]
        assert ego["ci95"][0] > 0, f"tracks do not beat {other} on ego behaviour: rewrite the README's first claim"
    assert "Object tracks help on the questions they exist for" in README
    for other in ("image", "video"):
        moving = summary["paired_differences"][f"tracks - {other}: moving status"]
        assert moving["ci95"][0] > 0, f"tracks do not beat {other} on moving status: rewrite the README's second claim"
    rows = {variant: summary["rows"][variant]["by_kind"]["moving status"] for variant in ("image", "video", "tracks")}
    gap = rows["tracks"]["unfiltered"]["accuracy"] - rows["image"]["unfiltered"]["accuracy"]
    assert f"the image model by {gap:.3f} of accuracy" in " ".join(README.split())
    assert rows["tracks"]["unfiltered"]["accuracy_ci95"][0] > rows["tracks"]["prior_accuracy"]
    assert "the image and the video model do not beat the majority-answer prior" in " ".join(README.split())
    for variant in ("image", "video"):
        assert rows[variant]["unfiltered"]["accuracy"] <= rows[variant]["prior_accuracy"], variant
    for variant in rows:
        assert rows[variant]["dropped_by_graph"] == rows[variant]["in_file"], variant  # the graph filter drops them all
    most = max(summary["rows"][variant]["match"]["f1_mean"] for variant in rows)
    assert most < 5.0 and f"Match F1 is at most {most:.1f} %" in " ".join(README.split())


def _seeds_table() -> list[list[str]]:
    rows = []
    for line in (REPO / "reports" / "seeds.md").read_text().splitlines():
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        if cells and cells[0] != "seed" and not set(cells[0]) <= {"-"}:
            rows.append(cells)
    return rows


def test_the_claims_about_seeds_hold():
    """The seeds sentences under the seeds table (docs/ablations.md), read from that table."""
    text = " ".join(ABLATIONS.split())
    assert "the tracks model's moving-status range lies above the ranges of both baselines" in text
    assert "the image and video ranges overlap" in text
    assert "On ego behaviour the tracks model is above both baselines in every seed" in text
    table = _seeds_table()
    ranges = {}
    for cells in table:
        if len(cells) == 4 and cells[1].isdigit():
            low, high = (float(x) for x in cells[3].split(" - "))
            ranges[cells[0]] = (low, high, int(cells[1]))
    assert set(ranges) == {"image", "video", "tracks"} and all(n >= 3 for *_, n in ranges.values()), ranges
    for baseline in ("image", "video"):
        assert ranges["tracks"][0] > ranges[baseline][1], (baseline, ranges)
    assert ranges["image"][0] <= ranges["video"][1] and ranges["video"][0] <= ranges["image"][1], ranges
    ego: dict[str, dict[str, float]] = {}
    for cells in table:
        if len(cells) == 9:
            ego.setdefault(cells[0], {})[cells[1]] = float(cells[3])
    assert len(ego) >= 3 and all(set(row) == {"image", "video", "tracks"} for row in ego.values()), ego
    for seed, row in ego.items():
        assert row["tracks"] > max(row["image"], row["video"]), (seed, row)
