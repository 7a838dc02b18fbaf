"""DVC stage `report`: the comparison table across variants, as Markdown and a plot."""

from tracklmm.cli import stage_main
from tracklmm.report.table import write_report


def _run(params, args):
    write_report(params)
    print(open(params.report.markdown).read())


if __name__ == "__main__":
    raise SystemExit(stage_main("report", _run))
