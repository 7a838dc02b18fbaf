"""DVC stage `evaluation@<variant>`: answers for the test-format questions and the DriveLM metric."""

from tracklmm.cli import stage_main


def _arguments(parser):
    parser.add_argument("--variant", required=True, help="image | video | tracks | tracks_nopretrain")


if __name__ == "__main__":
    raise SystemExit(stage_main("evaluation", add_arguments=_arguments, options=lambda args: {"variant": args.variant}))
