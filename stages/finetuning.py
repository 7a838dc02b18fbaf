"""DVC stage `finetuning@<variant>`: DriveLM fine-tuning of one variant (image, video, tracks, ...)."""

from tracklmm.cli import stage_main


def _arguments(parser):
    parser.add_argument("--variant", required=True, help="image | video | tracks | tracks_nopretrain")


if __name__ == "__main__":
    raise SystemExit(stage_main("finetuning", add_arguments=_arguments, options=lambda args: {"variant": args.variant}))
