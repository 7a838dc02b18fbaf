"""DVC stage `drivelm`: DriveLM fine-tuning set and test-format question sets."""

from tracklmm.cli import stage_main

if __name__ == "__main__":
    raise SystemExit(stage_main("drivelm"))
