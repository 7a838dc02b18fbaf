"""The moving-status probe (tracklmm.report.probe): its classifier reads what features carry and
no more, and its command runs on a trained tracks model and refuses a model without tracks."""

from __future__ import annotations

import json

import numpy as np
import yaml

from tracklmm.report.probe import main, option_accuracy, prior_accuracy

ANSWERS = ("Stopped.", "Going ahead.", "Turn left.", "Turn right.")


def _items(labels):
    return [{"id": str(k), "answer": ANSWERS[label], "options": list(ANSWERS)} for k, label in enumerate(labels)]


def test_the_probe_tells_informative_features_from_noise():
    rng = np.random.default_rng(0)
    train, test = rng.integers(0, 4, 400), rng.integers(0, 4, 200)

    def informative(labels):
        return np.eye(4)[labels] + rng.normal(0, 0.1, (len(labels), 4))

    answers = [ANSWERS[k] for k in train]
    assert option_accuracy(informative(train), answers, informative(test), _items(test)) == 1.0
    noise = option_accuracy(rng.normal(size=(400, 4)), answers, rng.normal(size=(200, 4)), _items(test))
    assert noise < 0.5  # four balanced answers: chance is 0.25


def test_the_prior_is_the_most_frequent_offered_answer():
    items = _items([0, 0, 1]) + [{"id": "x", "answer": "Turn left.", "options": ["Turn left.", "Turn right."]}]
    # "Stopped." is the most frequent answer: right for the first two; the last item does not offer it
    assert prior_accuracy(items) == 0.75


def test_the_probe_command_on_the_trained_tracks_model(trained_params, tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(trained_params.model_dump()))
    tracks = f"{trained_params.training.finetuning.out_dir}/tracks/checkpoint"
    assert main(["--params", str(params), "--checkpoint", tracks]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["test_questions"] > 0 and report["train_questions"] > report["test_questions"]
    assert all(0.0 <= report[name] <= 1.0 for name in ("prior", "window", "encoder", "first_token"))

    base = f"{trained_params.training.base.out_dir}/checkpoint"
    assert main(["--params", str(params), "--checkpoint", base]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "has no object encoder" in err
