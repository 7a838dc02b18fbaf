"""Linear probes: what a tracks model's object input tells of the asked object's moving status.

A logistic regression is fitted on the train split's moving-status QAs and answers each test
moving-status MCQ with the likeliest offered option, from three readings of the same key-object
windows: the named object's own window (track slot 0, scaled as the model scales it), the object
encoder's output vector (what the query former receives) and the encoder's first-slot token. A
reading near the majority-answer prior carries nothing the LLM could use; issue 20 found the
class-token vector there while the window and the first-slot token were well above it, hence
``trajectory.readout: cls_first``. Ours, a diagnostic: it scores no model and trains nothing the
pipeline uses.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression

from tracklmm import env
from tracklmm.cli import guarded
from tracklmm.config import load_params
from tracklmm.errors import InputError
from tracklmm.evaluation.breakdown import kind_of, majority_guesses, options
from tracklmm.inputs.examples import drivelm_examples
from tracklmm.layout import upstream
from tracklmm.model.checkpoint import load_model
from tracklmm.tracking.keyobjects import TrackWindows

KIND = "moving status"


def moving_status_items(path: Path) -> list[dict]:
    """The file's moving-status QAs, once per id: id, answer text, offered options (text list)."""
    items, seen = [], set()
    for example in drivelm_examples(path):
        if example.qa_id in seen or kind_of(example.question, example.answer) != KIND:
            continue
        seen.add(example.qa_id)
        offered = options(example.question)
        answer = offered.get(example.answer.strip(), example.answer.strip())
        items.append({"id": example.qa_id, "answer": answer, "options": list(offered.values())})
    return items


def prior_accuracy(items: list[dict]) -> float:
    """Always the most frequent answer among those offered (the evaluation's prior)."""
    answers = [item["answer"] for item in items]
    guesses = majority_guesses(answers, [item["options"] for item in items])
    return float(np.mean([guess == answer for guess, answer in zip(guesses, answers)]))


def option_accuracy(train_x: np.ndarray, train_answers: list[str], test_x: np.ndarray, test_items: list[dict]) -> float:
    """Fit on train, answer each test item with its likeliest offered option (an option the
    classifier never saw has probability 0)."""
    classifier = LogisticRegression(max_iter=5000).fit(train_x, train_answers)
    known = {text: k for k, text in enumerate(classifier.classes_)}
    probabilities = classifier.predict_proba(test_x)
    right = []
    for item, p in zip(test_items, probabilities):
        offered = item["options"] or list(known)
        best = max(offered, key=lambda text: p[known[text]] if text in known else -1.0)
        right.append(best == item["answer"])
    return float(np.mean(right))


@torch.no_grad()
def readings(model, windows: TrackWindows, items: list[dict], source: str) -> dict[str, np.ndarray]:
    """Per item: the first slot's scaled window (window x 5, then its frame mask), the object
    encoder's output and its first-slot token."""
    arrays = [windows.example(item["id"], source) for item in items]
    objects = torch.from_numpy(np.stack([a["objects"] for a in arrays]))
    mask = torch.from_numpy(np.stack([a["object_mask"] for a in arrays]))
    scaled = model.scale_tracks(objects)
    first = torch.cat([(scaled[:, 0] * mask[:, 0, :, None]).flatten(1), mask[:, 0].float()], 1)
    tokens = model.object_encoder.tokens(scaled, mask)  # (B, N+1, dim)
    return {
        "window": first.numpy(),
        "encoder": model.object_encoder.read(tokens).numpy(),
        "first_token": tokens[:, 1].numpy(),
    }


def probe(model, windows: TrackWindows, train: list[dict], test: list[dict], source: str) -> dict:
    if not train or not test:
        raise InputError("no moving-status questions to probe", field="train" if not train else "test")
    fitted = readings(model, windows, train, source)
    scored = readings(model, windows, test, source)
    answers = [item["answer"] for item in train]
    return {
        "kind": KIND,
        "track_source": source,
        "train_questions": len(train),
        "test_questions": len(test),
        "prior": round(prior_accuracy(test), 4),
        **{name: round(option_accuracy(fitted[name], answers, scored[name], test), 4) for name in fitted},
    }


def main(argv=None) -> int:
    """python -m tracklmm.report.probe: linear probes of a tracks checkpoint's object input for
    moving status (JSON on stdout)."""

    env.configure()
    parser = argparse.ArgumentParser(prog="python -m tracklmm.report.probe", description=main.__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml", help="its DriveLM sets, track windows and test split")
    parser.add_argument("--checkpoint", default="models/finetuned/tracks/checkpoint")
    parser.add_argument("--source", default="tracker", choices=("tracker", "gt"), help="track windows read")
    args = parser.parse_args(argv)

    def body():
        params = load_params(args.params)
        model = load_model(args.checkpoint).eval()
        if model.object_encoder is None:
            raise InputError("has no object encoder (an image or video model?)", file=args.checkpoint)
        drivelm = upstream(params).drivelm_dir
        train = moving_status_items(drivelm / "train_llama.json")
        test = moving_status_items(drivelm / f"{params.evaluation.split}_llama.json")
        windows = TrackWindows.load(upstream(params).windows)
        torch.manual_seed(0)
        print(json.dumps(probe(model, windows, train, test, args.source), indent=1))

    return guarded("probe", body)


if __name__ == "__main__":
    raise SystemExit(main())
