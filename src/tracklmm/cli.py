"""The shared shape of every stage entry point: parse ``--params``, run, one-line errors."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from tracklmm import env
from tracklmm.config import Params, load_params
from tracklmm.errors import InputError


def stage_main(
    name: str,
    run: Callable[[Params, argparse.Namespace], None],
    *,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    argv: Sequence[str] | None = None,
) -> int:
    """Run one stage; bad input exits 2 with ``<stage>: error: <file>: <field>: <message>``."""
    env.configure()
    parser = argparse.ArgumentParser(prog=f"stages/{name}.py", description=f"tracklmm {name} stage")
    parser.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        params = load_params(args.params)
        run(params, args)
    except InputError as err:
        if args.debug:
            raise
        print(f"{name}: error: {err.render()}", file=sys.stderr)
        return 2
    return 0
