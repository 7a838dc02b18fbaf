"""DVC stage `prepare`: the synthetic world (embedded default) or a check of the user's real data."""

from tracklmm.cli import stage_main
from tracklmm.data.prepare import run_prepare


def _arguments(parser):
    parser.add_argument("--no-images", action="store_true", help="synthetic: skip camera images (scale tests)")


if __name__ == "__main__":
    raise SystemExit(
        stage_main(
            "prepare", lambda params, args: run_prepare(params, no_images=args.no_images), add_arguments=_arguments
        )
    )
