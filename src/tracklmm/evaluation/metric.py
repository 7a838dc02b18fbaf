"""The DriveLM challenge evaluation (reference challenge/evaluation.py), item for item.

Per key frame, QAs in perception + prediction + planning + behavior order, id
``<scene>_<frame>_<i>``. QA 0 is always scored and sets the "graph": the GT coordinate pairs its
prediction matched. A later QA is scored only if every coordinate pair in its question is in the
graph, otherwise it is dropped. Tags route the QA: 0 accuracy, 1 judge, 2 language, 3 match (and
judge). Final (nuScenes) = 0.4 judge/100 + 0.2 language + 0.2 match/100 + 0.2 accuracy; CARLA =
0.5 / 0.25 / 0.25 without Match.

``mode='reference'`` keeps the reference's defects (a GT answer with an odd number count is an
error there, it crashes); ``mode='fixed'`` trims it like the prediction and adds a tolerant
multiple-choice accuracy as an extra figure (the exact-match accuracy is unchanged).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from tracklmm.data.drivelm_format import frame_questions
from tracklmm.errors import InputError, StageFailure
from tracklmm.evaluation.breakdown import accuracy_items, bootstrap_final, interval, per_kind
from tracklmm.evaluation.language import NUMBER, PTB, language_scores, language_term

MATCH_PIXELS = 16.0
PRESETS = {
    "nuscenes": {"judge": 0.4, "language": 0.2, "match": 0.2, "accuracy": 0.2},
    "carla": {"judge": 0.5, "language": 0.25, "accuracy": 0.25},
}
LEADERBOARD_JUDGE = "gpt-3.5-turbo"


def _pairs(text: str, *, trim: bool, where: str, what: str = "ground truth") -> np.ndarray:
    numbers = [float(x) for x in NUMBER.findall(text)]
    if len(numbers) % 2:
        if not trim:
            raise InputError(
                f"odd count of coordinates in the {what} (the reference crashes here); use mode 'fixed'",
                field=where,
            )
        numbers = numbers[:-1]
    return np.array(numbers, dtype=float).reshape(-1, 2)


def match_result(answer: str, gt: str, *, trim_gt: bool = False, where: str = "") -> tuple[list[list[float]], float]:
    """Greedy nearest-GT matching by L1 distance; < 16 px is a true positive. Returns the matched
    GT pairs and F1 (with the reference's +1e-8 terms)."""
    predicted = _pairs(answer, trim=True, where=where)
    truth = _pairs(gt, trim=trim_gt, where=where)
    length = len(truth)
    matched, tp, fp = [], 0, 0
    for pred in predicted:
        if len(truth):
            distances = np.abs(truth - pred).sum(1)
            best = int(distances.argmin())
            if distances[best] < MATCH_PIXELS:
                tp += 1
                matched.append(truth[best].tolist())
                truth = np.delete(truth, best, axis=0)
                continue
        fp += 1
    fn = length - tp
    precision = tp / (tp + fp + 1e-8)
    recall = tp / (tp + fn + 1e-8)
    return matched, 2 * precision * recall / (precision + recall + 1e-8)


def question_in_graph(question: str, graph: list[list[float]], *, trim: bool, where: str) -> bool:
    return all(list(pair) in graph for pair in _pairs(question, trim=trim, where=where, what="question").tolist())


MCQ_LETTER = re.compile(r"^\s*\(?([A-D])[\).:]?(\s|$)")


def tolerant_letter(answer: str) -> str | None:
    match = MCQ_LETTER.match(answer)
    return match.group(1) if match else None


@dataclass
class Routed:
    accuracy: list[tuple[str, str]] = field(default_factory=list)
    judge: list[tuple[str, str]] = field(default_factory=list)
    language: list[tuple[str, str]] = field(default_factory=list)
    match: list[tuple[str, str]] = field(default_factory=list)
    dropped: int = 0
    scored: int = 0
    dropped_ids: set = field(default_factory=set)


def route(questions: dict, predictions: dict[str, str], *, mode: str) -> Routed:
    routed = Routed()
    fixed = mode == "fixed"
    for scene, entry in questions.items():
        for frame, content in entry["key_frames"].items():
            graph = None
            for i, qa in enumerate(frame_questions(content)):
                qa_id = where = f"{scene}_{frame}_{i}"
                if "tag" not in qa:
                    raise InputError(
                        "a test-format question needs its 'tag'", field=f"{scene}.key_frames.{frame}.QA[{i}]"
                    )
                answer, gt, tag = predictions[qa_id], qa["A"], qa["tag"]
                if graph is None:
                    graph, _ = match_result(answer, gt, trim_gt=fixed, where=where)
                elif not question_in_graph(qa["Q"], graph, trim=fixed, where=where):
                    routed.dropped += 1
                    routed.dropped_ids.add(qa_id)
                    continue
                routed.scored += 1
                if 0 in tag:
                    routed.accuracy.append((answer, gt))
                if 1 in tag:
                    routed.judge.append((answer, gt))
                if 2 in tag:
                    routed.language.append((answer, gt))
                if 3 in tag:
                    routed.match.append((answer, gt))
    return routed


def final_score(components: dict, preset: str) -> dict:
    """components: judge (0..100 or None), language term, match (0..100 or None), accuracy (0..1)."""
    weights = PRESETS[preset]
    scale = {"judge": 1 / 100, "match": 1 / 100, "language": 1.0, "accuracy": 1.0}
    missing = [k for k in weights if components.get(k) is None]
    used = {k: w for k, w in weights.items() if k not in missing}
    score = sum(components[k] * scale[k] * w for k, w in used.items())
    return {"score": score, "preset": preset, "weights": weights, "partial": bool(missing), "missing": missing}


def evaluate(
    questions: dict,
    predictions: dict[str, str],
    *,
    judge,
    mode: str = "reference",
    preset: str = "nuscenes",
    judge_failures: str = "fail",
) -> dict:
    """The metric. A judge call that still fails after its retries never counts as a 0:
    ``judge_failures: fail`` raises StageFailure naming the judge and the error; ``missing`` marks
    the judge term (and Match, which needs it) missing and computes no final score."""
    routed = route(questions, predictions, mode=mode)
    accuracy = float(np.mean([a == g for a, g in routed.accuracy])) if routed.accuracy else None
    judge_scores = judge.score_many(routed.judge) if routed.judge else []
    match_judge = judge.score_many(routed.match) if routed.match else []
    calls = len(judge_scores) + len(match_judge)
    failed = sum(s is None for s in judge_scores + match_judge) if judge.available else 0
    if failed and judge_failures == "fail":
        raise StageFailure(
            f"the {judge.backend} judge ({judge.model}) failed {failed} of {calls} calls after its retries "
            f"({judge.last_error}); fix the endpoint or key and rerun, or set evaluation.judge_failures: missing"
        )
    judged = judge.available and not failed
    judge_mean = _mean_valid(judge_scores)
    language = language_scores([a for a, _ in routed.language], [g for _, g in routed.language])
    language_items = language.pop("_per_item", [])
    f1 = [match_result(a, g, trim_gt=mode == "fixed")[1] * 100 for a, g in routed.match]
    match_judge_mean = _mean_valid(match_judge)
    f1_mean = float(np.mean(f1)) if f1 else None
    match_score = (f1_mean + match_judge_mean) / 2 if f1_mean is not None and judged and match_judge else None
    components = {
        "judge": judge_mean if judged else None,
        "language": language_term(language) if language["n"] else None,
        "match": match_score,
        "accuracy": accuracy,
    }
    final = final_score(components, preset)
    if failed:  # a judge that was asked and did not answer: the final is not a number
        final.update(score=None, reason=f"the judge failed {failed} of {calls} calls: {judge.last_error}")
    # Per-item values of each present component, scaled as the final scales them: its interval.
    items = {
        "accuracy": [float(a == g) for a, g in routed.accuracy],
        "judge": [s / 100 for s in judge_scores if s is not None] if components["judge"] is not None else [],
        "language": language_items if components["language"] is not None else [],
        "match": ([(f + (j or 0.0)) / 200 for f, j in zip(f1, match_judge)] if match_score is not None else []),
    }
    final["ci95"] = (
        bootstrap_final(items, {k: w for k, w in final["weights"].items() if k not in final["missing"]}, final["score"])
        if final["score"] is not None
        else None
    )
    rows = accuracy_items(questions, predictions, routed.dropped_ids)
    result = {
        "accuracy": accuracy,
        "accuracy_ci95": interval(items["accuracy"]),
        "judge": {
            "score": components["judge"],
            "backend": judge.backend,
            "model": judge.model,
            "n": len(routed.judge),
            "calls": calls if judge.available else 0,
            "failures": failed,
            "stand_in": judge.stand_in,
        },
        "language": language,
        "match": {"f1_mean": f1_mean, "judge": match_judge_mean, "score": match_score, "n": len(routed.match)},
        "final": final,
        "counts": {
            "scored": routed.scored,
            "dropped_by_graph": routed.dropped,
            "tag_0": len(routed.accuracy),
            "tag_1": len(routed.judge),
            "tag_2": len(routed.language),
            "tag_3": len(routed.match),
        },
        "by_kind": per_kind(rows, unfiltered=mode == "fixed"),
        "mode": mode,
        "comparable_to_leaderboard": judge.model == LEADERBOARD_JUDGE
        and not judge.stand_in
        and not failed
        and language["tokenizer"] in (PTB, None)
        and mode == "reference",
    }
    if mode == "fixed":
        tolerant = [tolerant_letter(a) == g for a, g in routed.accuracy if g in "ABCD" and len(g) == 1]
        result["accuracy_mcq_tolerant"] = float(np.mean(tolerant)) if tolerant else None
        result["unfiltered_note"] = (
            "by_kind.*.unfiltered: ours, every question of the kind scored whatever QA 0's "
            "answer matched (the challenge drops those its graph filter drops)"
        )
    return result


def _mean_valid(scores: list) -> float | None:
    valid = [s for s in scores if s is not None]
    return float(np.mean(valid)) if valid else None
