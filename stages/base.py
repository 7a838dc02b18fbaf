"""DVC stage `base`: the base LMM (embedded: tokenizer + tiny image-only LMM trained on Ray Train)."""

from tracklmm.cli import stage_main

if __name__ == "__main__":
    raise SystemExit(stage_main("base"))
