"""Move each fine-tuned variant's ``champion`` alias to its best-scoring registered version.

An explicit step after ``dvc repro`` (the evaluation stage only tags each version with its final
score: a stage DVC may skip as cached must not have effects beyond its outputs). Reads the params'
variants, evaluation split and MLflow settings; a variant with no scored version is left alone.
"""

from __future__ import annotations

import argparse
import sys

from tracklmm import env
from tracklmm.cli import guarded
from tracklmm.config import load_params
from tracklmm.errors import InputError
from tracklmm.runs.mlflow_runs import use_experiment
from tracklmm.runs.registry import promote, registered_name


def main(argv: list[str] | None = None) -> int:
    env.configure()
    parser = argparse.ArgumentParser(prog="python -m tracklmm.promote", description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--alias", default="champion")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    args = parser.parse_args(argv)

    def body():
        params = load_params(args.params)
        if not params.mlflow.enabled:
            raise InputError(
                "MLflow is off: there is no registry to promote in", file=args.params, field="mlflow.enabled"
            )
        use_experiment(params.mlflow.experiment)  # an unreachable store: one line, before anything moves
        split = params.evaluation.split
        for variant in params.training.variants:
            name = registered_name("finetuning", variant)
            chosen = promote(name, split, args.alias)
            if chosen is None:
                print(f"{name}: no version scored on {split}; {args.alias} unchanged")
            else:
                print(
                    f"{name}@{args.alias} -> version {chosen['version']} (final {chosen['final_score']:.4f} on {split})"
                )

    return guarded("promote", body, debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
