"""DVC stage `evaluation@<variant>`: answers for the test-format questions and the DriveLM metric."""

from tracklmm.cli import stage_main
from tracklmm.evaluation.run import run_evaluation


def _arguments(parser):
    parser.add_argument("--variant", required=True, help="image | video | tracks | tracks_nopretrain")


if __name__ == "__main__":
    raise SystemExit(
        stage_main("evaluation", lambda params, args: run_evaluation(params, args.variant), add_arguments=_arguments)
    )
