"""DVC stage `report`: the comparison table across variants, as Markdown and a plot."""

from tracklmm.cli import stage_main
from tracklmm.report.table import render

if __name__ == "__main__":
    raise SystemExit(stage_main("report", show=lambda summary: print(render(summary))))
