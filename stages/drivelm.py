"""DVC stage `drivelm`: DriveLM fine-tuning set and test-format question sets."""

from tracklmm.cli import stage_main
from tracklmm.data.qa_sets import run_drivelm

if __name__ == "__main__":
    raise SystemExit(stage_main("drivelm", lambda params, args: run_drivelm(params)))
