"""DVC stage `prepare`: the synthetic world (embedded default) or a check of the user's real data."""

from tracklmm.cli import stage_main


def _arguments(parser):
    parser.add_argument("--no-images", action="store_true", help="synthetic: skip camera images (scale tests)")


if __name__ == "__main__":
    raise SystemExit(
        stage_main("prepare", add_arguments=_arguments, options=lambda args: {"no_images": args.no_images})
    )
