"""DVC stage `tracking`: detections -> 3-D tracks -> AMOTA -> per-question key-object windows."""

from tracklmm.cli import stage_main

if __name__ == "__main__":
    raise SystemExit(stage_main("tracking"))
