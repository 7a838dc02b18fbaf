"""DVC stage `pretraining`: trajectory (and ego) encoders on the annotation QAs, base frozen."""

from tracklmm.cli import stage_main

if __name__ == "__main__":
    raise SystemExit(stage_main("pretraining"))
