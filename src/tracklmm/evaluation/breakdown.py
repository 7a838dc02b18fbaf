"""What a score counts, per question kind, and how sure it is (ours, beside the challenge metric).

For the accuracy (tag 0) questions of each kind (moving status, ego behaviour, yes / no, other):
how many the file holds, how many the challenge scores and how many its graph filter drops,
how many are answered right; the majority-answer prior (always the kind's most frequent correct
answer among the options offered); and, in ``fixed`` mode, the accuracy over every question of
the kind, the graph filter aside (labelled as ours: the challenge never reports it), with a 95 %
bootstrap interval over questions. ``bootstrap_final`` gives the final score's interval.
"""

from __future__ import annotations

import re
from collections import Counter

import numpy as np

from tracklmm.data.drivelm_format import frame_questions

KINDS = (
    ("moving status", re.compile(r"moving status of object", re.I)),
    ("ego behaviour", re.compile(r"behavior of the ego", re.I)),
)
OPTION = re.compile(r"\b([A-D])\. (.+?)(?= [A-D]\. |$)")
RESAMPLES = 2000


def kind_of(question: str, answer: str) -> str:
    for name, pattern in KINDS:
        if pattern.search(question):
            return name
    if answer.strip().rstrip(".").lower() in ("yes", "no"):
        return "yes/no"
    return "other"


def options(question: str) -> dict[str, str]:
    """Letter -> option text of a multiple-choice question (empty for any other)."""
    tail = question.split("Please select the correct answer from the following options:", 1)
    return {m.group(1): m.group(2).strip() for m in OPTION.finditer(tail[1])} if len(tail) == 2 else {}


def interval(values: list[float], *, seed: int = 0) -> list[float] | None:
    """95 % percentile bootstrap interval of a mean over questions."""
    if not values:
        return None
    data = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    means = data[rng.integers(0, len(data), size=(RESAMPLES, len(data)))].mean(axis=1)
    return [round(float(np.percentile(means, 2.5)), 4), round(float(np.percentile(means, 97.5)), 4)]


def accuracy_items(questions: dict, predictions: dict[str, str], dropped: set[str]) -> list[dict]:
    """One row per accuracy question: id, kind, whether the challenge scored it, right or not."""
    rows = []
    for scene, entry in questions.items():
        for frame, content in entry["key_frames"].items():
            for i, qa in enumerate(frame_questions(content)):
                if 0 not in qa["tag"]:
                    continue
                qa_id = f"{scene}_{frame}_{i}"
                rows.append(
                    {
                        "id": qa_id,
                        "kind": kind_of(qa["Q"], qa["A"]),
                        "question": qa["Q"],
                        "gt": qa["A"],
                        "scored": qa_id not in dropped,
                        "correct": predictions[qa_id] == qa["A"],
                    }
                )
    return rows


def majority_guesses(answers: list[str], offered: list[list[str]]) -> list[str]:
    """The majority-answer prior's guess per question: of the answer texts it offers, the one most
    frequent among ``answers`` (ties: the first offered); without options, the most frequent answer."""
    counts = Counter(answers)
    top = counts.most_common(1)[0][0] if counts else None
    return [max(texts, key=lambda text: counts[text]) if texts else top for texts in offered]


def _prior_correct(rows: list[dict]) -> list[bool]:
    """Always the kind's most frequent correct answer text among the options offered."""
    offered = [options(r["question"]) for r in rows]
    answers = [choices.get(r["gt"], r["gt"]) for choices, r in zip(offered, rows)]
    guesses = majority_guesses(answers, [list(choices.values()) for choices in offered])
    return [guess == answer for guess, answer in zip(guesses, answers)]


def per_kind(rows: list[dict], *, unfiltered: bool) -> dict:
    out = {}
    for kind in sorted({r["kind"] for r in rows}):
        mine = [r for r in rows if r["kind"] == kind]
        scored = [r for r in mine if r["scored"]]
        entry = {
            "in_file": len(mine),
            "scored": len(scored),
            "dropped_by_graph": len(mine) - len(scored),
            "correct": sum(r["correct"] for r in scored),
            "accuracy": round(sum(r["correct"] for r in scored) / len(scored), 4) if scored else None,
            "accuracy_ci95": interval([r["correct"] for r in scored]),
        }
        prior = _prior_correct(mine)
        entry["prior_accuracy"] = round(sum(prior) / len(prior), 4)
        if unfiltered:  # ours: every question of the kind, whatever QA 0's answer matched
            entry["unfiltered"] = {
                "n": len(mine),
                "correct": sum(r["correct"] for r in mine),
                "accuracy": round(sum(r["correct"] for r in mine) / len(mine), 4),
                "accuracy_ci95": interval([r["correct"] for r in mine]),
                "prior_accuracy": entry["prior_accuracy"],
            }
        out[kind] = entry
    return out


def bootstrap_final(
    components: dict[str, list[float]], weights: dict[str, float], point: float, *, seed: int = 0
) -> list[float] | None:
    """The final score's 95 % interval: each component's items resampled on their own (the
    language term through its per-item scores, as a shift of the corpus figure)."""
    used = {k: np.asarray(v, dtype=float) for k, v in components.items() if k in weights and len(v)}
    if not used:
        return None
    rng = np.random.default_rng(seed)
    shifts = np.zeros(RESAMPLES)
    for name, values in used.items():
        means = values[rng.integers(0, len(values), size=(RESAMPLES, len(values)))].mean(axis=1)
        shifts += weights[name] * (means - values.mean())
    return [round(float(point + np.percentile(shifts, 2.5)), 4), round(float(point + np.percentile(shifts, 97.5)), 4)]
