"""The evaluation stage on the micro world: predictions, metrics, MLflow, champion alias."""

from __future__ import annotations

import json

import mlflow

from tracklmm.evaluation.breakdown import kind_of, options
from tracklmm.evaluation.run import run_evaluation


def test_evaluation_stage(micro_trained, micro_params, tmp_path):
    params = micro_params.model_copy(
        update={
            "evaluation": micro_params.evaluation.model_copy(
                update={
                    "questions_dir": micro_params.drivelm.out_dir,
                    "models_dir": micro_params.training.finetuning.out_dir,
                    "out_dir": str(tmp_path / "eval"),
                    "metrics_dir": str(tmp_path / "metrics"),
                    "judge": "embedding",
                    "max_new_tokens": 12,
                    "judge_cache": str(tmp_path / "judge.sqlite"),
                }
            )
        }
    )
    result = run_evaluation(params, "tracks")
    predictions = json.loads((tmp_path / "eval" / "tracks" / "predictions.json").read_text())
    llama = json.loads(open(f"{micro_params.drivelm.out_dir}/test_llama.json").read())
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
    champion = client.get_model_version_by_alias("tracklmm-tracks", "champion")
    assert float(champion.tags["final_score"]) == result["final"]["score"]
    again = params.model_copy(
        update={
            "evaluation": params.evaluation.model_copy(
                update={"out_dir": str(tmp_path / "eval2"), "metrics_dir": str(tmp_path / "metrics2")}
            )
        }
    )
    repeat = run_evaluation(again, "tracks")  # same machine, same model: the same numbers, intervals included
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
