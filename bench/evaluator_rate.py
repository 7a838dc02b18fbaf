"""Benchmark (not a test): the DriveLM scorer on N QAs (judge none), time per part.

    python bench/evaluator_rate.py --qas 10000 --questions data/drivelm/test_questions.json

Replicates the test-format file's frames until N QAs, answers each with its ground truth
perturbed, and times routing + graph filter, Match and the language metrics (PTB tokenizer).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm.data.drivelm_format import frame_questions
from tracklmm.evaluation.judges import NoJudge
from tracklmm.evaluation.language import language_scores
from tracklmm.evaluation.metric import match_result, route


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--qas", type=int, default=10000)
    parser.add_argument("--questions", default="data/drivelm/test_questions.json")
    args = parser.parse_args()
    source = json.loads(Path(args.questions).read_text())
    frames = [(s, f, c) for s, e in source.items() for f, c in e["key_frames"].items()]
    questions, predictions, total, copy_no = {}, {}, 0, 0
    while total < args.qas:
        for scene, frame, content in frames:
            name = f"{scene}x{copy_no}"
            questions.setdefault(name, {"key_frames": {}})["key_frames"][frame] = copy.deepcopy(content)
            for i, qa in enumerate(frame_questions(content)):
                predictions[f"{name}_{frame}_{i}"] = qa["A"] if i % 3 else qa["A"] + " maybe"
                total += 1
        copy_no += 1
    start = time.perf_counter()
    routed = route(questions, predictions, mode="reference")
    t_route = time.perf_counter() - start
    start = time.perf_counter()
    for answer, gt in routed.match:
        match_result(answer, gt)
    t_match = time.perf_counter() - start
    start = time.perf_counter()
    language_scores([a for a, _ in routed.language], [g for _, g in routed.language])
    t_language = time.perf_counter() - start
    print(
        json.dumps(
            {
                "qas": total,
                "judge": NoJudge.backend,
                "route_and_graph_s": round(t_route, 3),
                "match_s": round(t_match, 3),
                "language_s": round(t_language, 3),
                "total_s": round(t_route + t_match + t_language, 3),
                "language_items": len(routed.language),
            }
        )
    )


if __name__ == "__main__":
    main()
