"""DVC stage `input@<name>`: the record of one of the user's files (params inputs.files)."""

from tracklmm.cli import stage_main


def _arguments(parser):
    parser.add_argument("--name", required=True, help="the entry of inputs.files")


if __name__ == "__main__":
    raise SystemExit(stage_main("input", add_arguments=_arguments, options=lambda args: {"name": args.name}))
