"""The evaluation stage on the whole pipeline's trained model: predictions, metrics, MLflow tags; the champion
alias moved by ``python -m tracklmm.promote`` alone."""

from __future__ import annotations

import json
from pathlib import Path

import mlflow

from tracklmm import pipeline
from tracklmm.evaluation.breakdown import kind_of, options


def test_evaluation_stage(trained_params, tmp_path):
    params = trained_params.model_copy(
        update={
            "evaluation": trained_params.evaluation.model_copy(
                update={
                    "out_dir": str(tmp_path / "eval"),
                    "metrics_dir": str(tmp_path / "metrics"),
                    "judge": "embedding",
                    "max_new_tokens": 12,
                    "judge_cache": str(tmp_path / "judge.sqlite"),
                }
            )
        }
    )
    result = pipeline.call("evaluation", params, variant="tracks")
    predictions = json.loads((tmp_path / "eval" / "tracks" / "predictions.json").read_text())
    llama = json.loads(open(f"{trained_params.drivelm.out_dir}/test_llama.json").read())
    assert [p["id"] for p in predictions] == [r["id"] for r in llama]
    assert all(isinstance(p["answer"], str) for p in predictions)
    submission = json.loads((tmp_path / "eval" / "tracks" / "submission.json").read_text())
    assert submission["results"] == predictions and submission["method"] == "tracklmm-tracks"
    assert set(submission) == {"method", "team", "authors", "email", "institution", "country", "results"}
    on_disk = json.loads((tmp_path / "metrics" / "tracks.json").read_text())
    assert on_disk["final"]["score"] == result["final"]["score"] and 0.0 <= result["final"]["score"] <= 1.0
    assert on_disk["label"] == "synthetic world, embedding judge (stand-in)" and on_disk["synthetic_world"] is True
    assert on_disk["judge"]["stand_in"] is True and on_disk["comparable_to_leaderboard"] is False
    assert on_disk["runtime"]["prompts"] == len(predictions)
    moving = on_disk["by_kind"]["moving status"]  # what the accuracy counts, per kind
    assert moving["in_file"] == moving["scored"] + moving["dropped_by_graph"] > 0
    assert moving["unfiltered"]["n"] == moving["in_file"] and 0 <= moving["prior_accuracy"] <= 1
    low, high = moving["unfiltered"]["accuracy_ci95"]
    assert low <= moving["unfiltered"]["accuracy"] <= high
    assert on_disk["final"]["ci95"][0] <= on_disk["final"]["score"] <= on_disk["final"]["ci95"][1]
    client = mlflow.tracking.MlflowClient()
    checkpoint = Path(trained_params.training.finetuning.out_dir) / "tracks" / "checkpoint"
    run_id = json.loads((checkpoint / "config.json").read_text())["mlflow_run_id"]
    (version,) = [v for v in client.search_model_versions("name='tracklmm-tracks'") if v.run_id == run_id]
    assert version.tags["eval_split"] == "test" and version.tags["final_partial"] == "false"
    assert float(version.tags["final_score"]) == result["final"]["score"]
    assert "champion" not in client.get_registered_model("tracklmm-tracks").aliases  # promote's to move, not ours
    again = params.model_copy(
        update={
            "evaluation": params.evaluation.model_copy(
                update={"out_dir": str(tmp_path / "eval2"), "metrics_dir": str(tmp_path / "metrics2")}
            )
        }
    )
    # same machine, same model: the same numbers, intervals included
    repeat = pipeline.call("evaluation", again, variant="tracks")
    assert {k: v for k, v in repeat.items() if k != "runtime"} == {k: v for k, v in result.items() if k != "runtime"}


def test_question_kinds_and_options():
    mcq = (
        "What is the moving status of object <c1,CAM_FRONT,1.0,2.0>? Please select the correct answer from the "
        "following options: A. Going ahead. B. Turn left. C. Stopped. D. Back up."
    )
    assert kind_of(mcq, "A") == "moving status"
    assert kind_of("Predict the behavior of the ego vehicle. Please select ...", "B") == "ego behaviour"
    assert kind_of("Would <c1,CAM_FRONT,1.0,2.0> be in the moving direction of the ego vehicle?", "No.") == "yes/no"
    assert kind_of("Is <c1,CAM_FRONT,1.0,2.0> a traffic sign or a road barrier?", "Maybe") == "other"
    assert options(mcq) == {"A": "Going ahead.", "B": "Turn left.", "C": "Stopped.", "D": "Back up."}


def test_prior_and_intervals():
    from tracklmm.evaluation.breakdown import interval, per_kind

    question = (
        "What is the moving status of object <c1,CAM_FRONT,1.0,2.0>? Please select the correct answer from the "
        "following options: A. {} B. {}"
    )
    rows = [
        {
            "kind": "moving status",
            "question": question.format("Stopped.", "Going ahead."),
            "gt": "A",
            "scored": True,
            "correct": True,
        }
        for _ in range(6)
    ]
    rows += [
        {
            "kind": "moving status",
            "question": question.format("Going ahead.", "Stopped."),
            "gt": "A",
            "scored": False,
            "correct": False,
        }
        for _ in range(4)
    ]
    entry = per_kind(rows, unfiltered=True)["moving status"]
    # "Stopped." is the most frequent right answer: answering it always gets the 6, misses the 4
    assert entry["prior_accuracy"] == 0.6 and entry["scored"] == 6 and entry["dropped_by_graph"] == 4
    assert entry["unfiltered"]["accuracy"] == 0.6 and entry["accuracy"] == 1.0
    low, high = interval([1.0] * 30 + [0.0] * 30)
    assert low < 0.5 < high and high - low < 0.3 and interval([1.0] * 5) == [1.0, 1.0]


def test_promote_points_champion_at_the_best_full_score_on_the_split(tmp_path, monkeypatch, capsys):
    """Only versions scored on the params' split with every term count; the best of them wins
    (equal scores: the newer); a variant with none keeps its alias as it was."""
    from conftest import write_params
    from mlflow.tracking import MlflowClient

    from tracklmm.promote import main

    uri = f"sqlite:///{tmp_path / 'registry.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)  # promote's store: this test's own
    client = MlflowClient(tracking_uri=uri)
    client.create_registered_model("tracklmm-tracks")
    tags = [
        {"final_score": "0.5", "eval_split": "test", "final_partial": "false"},
        {"final_score": "0.9", "eval_split": "test", "final_partial": "true"},  # a judge term missing
        {"final_score": "0.6", "eval_split": "test", "final_partial": "false"},
        {"final_score": "0.95", "eval_split": "val", "final_partial": "false"},  # another split
        {"final_score": "None", "eval_split": "test", "final_partial": "false"},  # never scored
        {"final_score": "0.6", "eval_split": "test", "final_partial": "false"},  # ties the third: newer
    ]
    for tag in tags:
        client.create_model_version("tracklmm-tracks", source=str(tmp_path), tags=tag)
    client.create_registered_model("tracklmm-image")
    client.create_model_version("tracklmm-image", source=str(tmp_path))
    client.set_registered_model_alias("tracklmm-image", "champion", "1")
    params = write_params(
        tmp_path / "params.yaml", {"training": {"variants": ["image", "tracks"]}, "evaluation": {"split": "test"}}
    )
    assert main(["--params", str(params)]) == 0
    assert client.get_model_version_by_alias("tracklmm-tracks", "champion").version == 6
    assert client.get_model_version_by_alias("tracklmm-image", "champion").version == 1  # unchanged
    out = capsys.readouterr().out
    assert "tracklmm-tracks@champion -> version 6 (final 0.6000 on test)" in out
    assert "tracklmm-image: no version scored on test; champion unchanged" in out
