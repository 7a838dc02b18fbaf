"""DVC stage `pretraining`: trajectory (and ego) encoders on the annotation QAs, base frozen."""

from tracklmm.cli import stage_main
from tracklmm.training.stages import run_pretraining

if __name__ == "__main__":
    raise SystemExit(stage_main("pretraining", lambda params, args: run_pretraining(params)))
