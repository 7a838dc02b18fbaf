"""DVC stage `base`: the base LMM (embedded: tokenizer + tiny image-only LMM trained on Ray Train)."""

from tracklmm.cli import stage_main
from tracklmm.training.stages import run_base

if __name__ == "__main__":
    raise SystemExit(stage_main("base", lambda params, args: run_base(params)))
