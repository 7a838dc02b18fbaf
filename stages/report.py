"""DVC stage `report`: the comparison table across variants, as Markdown and a plot."""

from tracklmm.cli import stage_main
from tracklmm.report.table import write_report


def _run(params, args):
    cfg = params.report
    write_report(cfg.metrics_dir, cfg.variants, cfg.markdown, cfg.plot, cfg.summary)
    print(open(cfg.markdown).read())


if __name__ == "__main__":
    raise SystemExit(stage_main("report", _run))
