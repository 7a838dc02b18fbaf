"""DVC stage `annotation`: pretraining QAs generated from nuScenes (paper Algorithm 1)."""

from tracklmm.cli import stage_main

if __name__ == "__main__":
    raise SystemExit(stage_main("annotation"))
