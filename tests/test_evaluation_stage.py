"""The evaluation stage on the micro world: predictions, metrics, MLflow, champion alias."""

from __future__ import annotations

import json

import mlflow

from tracklmm.evaluation.run import question_kind, run_evaluation


def test_evaluation_stage(micro_trained, micro_params, tmp_path):
    params = micro_params.model_copy(update={"evaluation": micro_params.evaluation.model_copy(update={
        "questions_dir": micro_params.drivelm.out_dir, "models_dir": micro_params.training.finetuning.out_dir,
        "out_dir": str(tmp_path / "eval"), "metrics_dir": str(tmp_path / "metrics"), "judge": "embedding",
        "max_new_tokens": 12, "judge_cache": str(tmp_path / "judge.sqlite")})})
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
    assert "motion" in on_disk["accuracy_by_kind"] and on_disk["runtime"]["prompts"] == len(predictions)
    client = mlflow.tracking.MlflowClient()
    champion = client.get_model_version_by_alias("tracklmm-tracks", "champion")
    assert float(champion.tags["final_score"]) == result["final"]["score"]


def test_question_kinds():
    assert question_kind("What is the moving status of object <c1,CAM_FRONT,1.0,2.0>? Please select ...") == "motion"
    assert question_kind("Predict the behavior of the ego vehicle.") == "motion"
    assert question_kind("Is <c1,CAM_FRONT,1.0,2.0> a traffic sign or a road barrier?") == "other"
