"""The comparison table: rows per variant, labels carried through, stand-in judge said."""

from __future__ import annotations

import json

import pytest
from conftest import deep_update, default_params_dict

from tracklmm import pipeline
from tracklmm.config import parse_params
from tracklmm.errors import InputError
from tracklmm.report.table import REPORT_HEADER


def _params(tmp_path, variants, name):
    return parse_params(
        deep_update(
            default_params_dict(),
            {
                "training": {"variants": variants},
                "evaluation": {"metrics_dir": str(tmp_path / "m")},
                "report": {
                    "markdown": str(tmp_path / f"{name}.md"),
                    "plot": str(tmp_path / f"{name}.png"),
                    "summary": str(tmp_path / f"{name}.json"),
                },
            },
        )
    )


def _metrics(final, motion, stand_in=True):
    language = {"Bleu_1": 0.5, "Bleu_2": 0.4, "Bleu_3": 0.3, "Bleu_4": 0.2, "ROUGE_L": 0.5, "CIDEr": 0.1}
    kind = {
        "in_file": 40,
        "scored": 10,
        "dropped_by_graph": 30,
        "correct": 5,
        "accuracy": 0.5,
        "prior_accuracy": 0.4,
        "unfiltered": {
            "n": 40,
            "correct": round(40 * motion),
            "accuracy": motion,
            "accuracy_ci95": [motion - 0.1, motion + 0.1],
        },
    }
    return {
        "accuracy": 0.5,
        "accuracy_ci95": [0.4, 0.6],
        "by_kind": {"moving status": kind},
        "judge": {"score": 60.0, "stand_in": stand_in},
        "language": language,
        "match": {"score": 30.0, "f1_mean": 0.0},
        "final": {"score": final, "partial": False, "ci95": [final - 0.05, final + 0.05]},
        "counts": {"tag_0": 10, "dropped_by_graph": 30},
        "label": "synthetic world, embedding judge (stand-in)",
        "split": "test",
        "synthetic_world": True,
    }


def test_report_table_and_plot(tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "image.json").write_text(json.dumps(_metrics(0.41, 0.30)))
    (tmp_path / "m" / "tracks.json").write_text(json.dumps(_metrics(0.52, 0.70)))
    summary = pipeline.call("report", _params(tmp_path, ["image", "tracks"], "r"))
    header, text = (tmp_path / "r.md").read_text().split("\n", 1)
    assert header == REPORT_HEADER  # the mark that lets the next run replace it
    assert text.startswith("# Results (synthetic world, embedding judge (stand-in); test split)")
    assert "| DriveLM (image) |" in text and "| Ours (tracks) |" in text and "not ChatGPT" in text
    assert (
        summary["variants"]["tracks"]["Moving status, all*"] == 0.70
        and (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG"
    )
    assert json.loads((tmp_path / "r.json").read_text())["synthetic_world"] is True
    with pytest.raises(InputError, match="no evaluation metrics"):
        pipeline.call("report", _params(tmp_path, ["video"], "x"))
    assert not list(tmp_path.glob("x.*"))


@pytest.mark.parametrize("drop", ["match.f1_mean", "counts.dropped_by_graph", "final.score"])
def test_report_refuses_a_metrics_file_that_lacks_a_field(tmp_path, drop):
    (tmp_path / "m").mkdir()
    metrics = _metrics(0.41, 0.30)
    parent, _, key = drop.rpartition(".")
    del (metrics[parent] if parent else metrics)[key]
    (tmp_path / "m" / "image.json").write_text(json.dumps(metrics))
    with pytest.raises(InputError) as err:
        pipeline.call("report", _params(tmp_path, ["image"], "r"))
    assert err.value.field == drop and err.value.file.endswith("image.json")
    assert not (tmp_path / "r.md").exists()


def test_ablation_and_seed_tables_hold_only_runs_on_the_current_data(tmp_path, monkeypatch):
    """python -m tracklmm.report.ablations reads the params' MLflow experiment and keeps the newest
    evaluated run of each (ablation, variant) on the data the params point at."""
    import time

    from mlflow.tracking import MlflowClient

    from tracklmm.report.ablations import main
    from tracklmm.runs.mlflow_runs import data_digest

    uri = f"sqlite:///{tmp_path / 'm.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    index = tmp_path / "prepared" / "index.json"
    index.parent.mkdir()
    index.write_text('{"world": 1}')
    params = tmp_path / "params.yaml"
    raw = deep_update(
        default_params_dict(), {"mlflow": {"experiment": "abl"}, "prepare": {"out_dir": str(index.parent)}}
    )
    params.write_text(__import__("yaml").safe_dump(raw))
    client = MlflowClient(tracking_uri=uri)
    experiment = client.create_experiment("abl")
    here, elsewhere = data_digest(index), "0123456789abcdef"

    def run(ablation, variant, moving, digest=here, evaluated=True):
        made = client.create_run(
            experiment,
            tags={
                "stage": "finetuning",
                "ablation": ablation,
                "variant": variant,
                "data_digest": digest,
                "data_source": "synthetic",
                "eval_judge": "embedding (stand-in)",
            },
        )
        if evaluated:
            for name, value in {"eval_final": 0.5, "eval_accuracy": 0.5, "eval_accuracy_moving_status": moving}.items():
                client.log_metric(made.info.run_id, name, value)
        time.sleep(0.01)  # start times order the runs

    run("default", "tracks", 0.40)
    run("default", "tracks", 0.45)  # the rerun: the newer one counts
    run("seed-1", "tracks", 0.55)
    run("seed-2", "tracks", 0.65)
    run("pre-none", "tracks_nopretrain", 0.30)
    run("pre-none", "tracks_nopretrain", 0.99, digest=elsewhere)  # another world
    run("mix-0", "tracks_nopretrain", 0.99, evaluated=False)  # never evaluated
    out = tmp_path / "r"
    out.mkdir()
    args = ["--params", str(params), "--ablations", str(out / "a.md"), "--seeds", str(out / "s.md")]
    assert main(args) == 0
    ablations, seeds = (out / "a.md").read_text(), (out / "s.md").read_text()
    assert "| pre-none | tracks_nopretrain | 0.300 |" in ablations and "0.990" not in ablations
    assert "| default | tracks | 0.450 |" in ablations and "seed-1" not in ablations and "mix-0" not in ablations
    assert "synthetic" in ablations and "stand-in" in ablations
    assert "| tracks | 3 | 0.550 | 0.450 - 0.650 |" in seeds  # mean and range over the default and two seeds
