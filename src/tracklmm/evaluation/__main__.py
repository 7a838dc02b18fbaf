"""python -m tracklmm.evaluation --predictions P.json --questions Q.json --out M.json [...]"""

from __future__ import annotations

import argparse
from pathlib import Path

from tracklmm import env
from tracklmm.cli import guarded
from tracklmm.config import judge_key_missing
from tracklmm.errors import InputError
from tracklmm.evaluation.files import has_answers, load_predictions, load_questions
from tracklmm.evaluation.judges import EmbeddingJudge, NoJudge, OpenAIJudge
from tracklmm.evaluation.metric import evaluate
from tracklmm.io import write_json
from tracklmm.outputs import Output, StageOutputs


def main(argv=None) -> int:
    env.configure()
    parser = argparse.ArgumentParser(prog="python -m tracklmm.evaluation", description="DriveLM challenge metric")
    parser.add_argument("--predictions", required=True)
    parser.add_argument("--questions", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--judge", choices=["none", "embedding", "openai"], default="none")
    parser.add_argument("--preset", choices=["nuscenes", "carla"], default="nuscenes")
    parser.add_argument("--mode", choices=["reference", "fixed"], default="reference")
    parser.add_argument("--judge-url", default="https://api.openai.com/v1")
    parser.add_argument("--judge-model", default="gpt-3.5-turbo")
    parser.add_argument("--judge-key-env", default="OPENAI_API_KEY", help="'' for an endpoint that takes no key")
    parser.add_argument("--judge-cache", default=".cache/judge.sqlite")
    parser.add_argument(
        "--judge-failures",
        choices=["fail", "missing"],
        default="fail",
        help="judge calls failing after their retries: fail (default), or mark the judge term missing",
    )
    parser.add_argument("--debug", action="store_true")
    args = parser.parse_args(argv)
    result: dict = {}

    def body():
        questions = load_questions(args.questions)
        if not has_answers(questions, file=args.questions):
            raise InputError(
                "a questions-only file (no ground-truth answers) cannot be scored: the challenge server holds them",
                file=args.questions,
                field="A",
            )
        if args.judge == "openai" and (missing := judge_key_missing(args.judge_key_env)):
            raise InputError(missing.replace("judge_key_env: null", "--judge-key-env ''"), field="--judge-key-env")
        counts: dict = {}
        predictions = load_predictions(args.predictions, questions, counts=counts)
        judge = {"none": NoJudge, "embedding": EmbeddingJudge}.get(args.judge)
        judge = (
            judge()
            if judge
            else OpenAIJudge(
                base_url=args.judge_url, model=args.judge_model, api_key_env=args.judge_key_env, cache=args.judge_cache
            )
        )
        with StageOutputs("evaluation command", {"out": Output("--out", Path(args.out))}) as outs:
            try:
                result.update(
                    evaluate(
                        questions,
                        predictions,
                        judge=judge,
                        mode=args.mode,
                        preset=args.preset,
                        judge_failures=args.judge_failures,
                    ),
                    **counts,
                )
            except InputError as err:  # a ground-truth problem found while scoring: the questions file's
                raise InputError(err.message, file=err.file or args.questions, field=err.field) from None
            write_json(outs["out"], result, indent=1)

    code = guarded("evaluation", body, debug=args.debug)
    if code == 0:
        final = result["final"]
        score = "not computed" if final["score"] is None else f"{final['score']:.4f}"
        print(
            f"final {score} ({final['preset']}, judge {result['judge']['backend']}"
            f"{', partial' if final['partial'] else ''}{', ' + final['reason'] if final.get('reason') else ''})"
        )
    return code


if __name__ == "__main__":
    raise SystemExit(main())
