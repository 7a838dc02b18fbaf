"""Training on Ray Train (tiny preset, CPU, 2 workers: the models the whole pipeline's `dvc repro`
trained, conftest's ``trained_params``): checkpoints, phases, MLflow, registry. (A worker crash:
test_faults.py; a stage stopped and resumed: test_cluster.py; a stage with MLflow off:
test_rehearsal.py.)"""

from __future__ import annotations

import dataclasses
import json
import random

import mlflow
import pytest
import torch
from safetensors.torch import load_file

from tracklmm.inputs.collate import uses_tracker
from tracklmm.model.checkpoint import lineage, load_model, read_checkpoint


def test_base_trains_with_ddp_and_reports(trained_params):
    training = trained_params.training
    out = training.base.out_dir
    metrics = json.loads(open(f"{training.metrics_dir}/base.json").read())
    per_step = training.base.batch_size * training.ray.num_workers
    assert training.ray.num_workers == 2 and metrics["steps"] == training.max_examples // per_step > 2
    assert metrics["synthetic_world"] is True
    meta, tensors = read_checkpoint(f"{out}/checkpoint")
    assert meta["phase"] == "all" and not any(n.startswith("visual.") for n in tensors)
    # trained reading tracks (inputs: tracks), kept as an image model: its trajectory encoder is left out
    assert training.base.inputs == "tracks" and meta["model"]["variant"] == "image"
    assert not any(n.startswith(("object_encoder.", "ego_encoder.", "query_former.traj_proj")) for n in tensors)
    rows = open(f"{training.metrics_dir}/base_loss.csv").read().splitlines()
    assert rows[0] == "step,loss,lr" and [int(r.split(",")[0]) for r in rows[1:]] == list(
        range(1, metrics["steps"] + 1)
    )


def test_pretraining_trains_only_its_set(trained_params):
    training = trained_params.training
    pretrained = f"{training.pretraining.out_dir}/checkpoint"
    meta, tensors = read_checkpoint(pretrained)
    assert meta["phase"] == "pretraining"
    assert tensors and all(
        n.startswith(("object_encoder.", "ego_encoder.", "query_former.traj_proj", "query_former.ego_proj"))
        for n in tensors
    )
    assert [p.name for p in lineage(pretrained)] == ["checkpoint", "checkpoint"]
    base = load_file(f"{training.base.out_dir}/checkpoint/model.safetensors")
    model = load_model(pretrained)
    params = dict(model.named_parameters())
    for name, value in base.items():  # everything the base trained is there, bit for bit
        if name in params:
            assert torch.equal(params[name], value), name


def test_finetuning_and_registry(trained_params):
    from tracklmm.runs.registry import load_registered

    checkpoint = f"{trained_params.training.finetuning.out_dir}/tracks/checkpoint"
    client = mlflow.tracking.MlflowClient()
    run_id = json.loads(open(f"{checkpoint}/config.json").read())["mlflow_run_id"]
    candidate = client.get_model_version_by_alias("tracklmm-tracks", "candidate")
    assert candidate.run_id == run_id  # the fine-tuning registered what it wrote
    registered, tokenizer = load_registered("models:/tracklmm-tracks@candidate")
    local = load_model(checkpoint)
    g = torch.Generator().manual_seed(0)
    batch = {
        "clip_tokens": torch.randn(1, 6, 17, 64, generator=g),
        "objects": torch.randn(1, 6, 5, 5, generator=g),
        "object_mask": torch.ones(1, 6, 5, dtype=torch.bool),
        "ego": torch.randn(1, 5, 5, generator=g),
        "ego_mask": torch.ones(1, 5, dtype=torch.bool),
        "input_ids": torch.tensor([tokenizer.encode("What is the moving status?")]),
        "attention_mask": torch.ones(1, len(tokenizer.encode("What is the moving status?")), dtype=torch.long),
    }
    with torch.no_grad():
        assert torch.equal(registered(batch)["logits"], local(batch)["logits"])

    runs = mlflow.search_runs(
        experiment_names=[trained_params.mlflow.experiment],
        filter_string="tags.stage = 'finetuning' and tags.variant = 'tracks'",
    )
    run = runs.iloc[0]
    assert run["tags.variant"] == "tracks" and run["tags.data_source"] == "synthetic"
    assert run["params.finetuning.mix_p"] == "0.25" and "metrics.final_loss" in run
    inputs = client.get_run(run["run_id"]).inputs.dataset_inputs  # the UI's Dataset column
    assert [(i.dataset.name, i.dataset.digest) for i in inputs] == [("prepared", run["tags.data_digest"])]
    assert inputs[0].tags[0].value == "training"
    history = client.get_metric_history(run["run_id"], "loss")
    assert len(history) >= 2
    artifacts = {a.path for a in client.list_artifacts(run["run_id"], "model/artifacts/bundle")}
    assert {"model/artifacts/bundle/checkpoint", "model/artifacts/bundle/tokenizer"} <= artifacts  # the pyfunc's bundle


def test_mixing_rate_matches_p():
    ids = [f"qa{i}" for i in range(20000)]
    for p in (0.0, 0.25, 0.5):
        rate = sum(uses_tracker(0, 1, qa, p) for qa in ids) / len(ids)
        assert abs(rate - p) < 0.015
    assert [uses_tracker(3, 2, "x", 0.5) for _ in range(3)] == [uses_tracker(3, 2, "x", 0.5)] * 3
    state = random.getstate()
    uses_tracker(0, 0, "y", 0.5)
    assert random.getstate() == state  # the draw leaves the global stream alone


def test_bare_loop_without_ray(trained_params):
    """The same loop runs outside Ray (benchmarks compare the two)."""

    from tracklmm.data.index import load_index
    from tracklmm.inputs import examples as ex
    from tracklmm.training.loop import PlainSession, train_worker
    from tracklmm.training.stages import Inputs, _base_checkpoint, model_config, train_config

    params = trained_params
    inputs = Inputs.of(params)
    base, tokenizer, base_cfg = _base_checkpoint(inputs.upstream)
    cfg = model_config(params.training, "image", base_cfg)
    examples = ex.drivelm_examples(inputs.upstream.drivelm_dir / "train_llama.json")[:32]
    index = load_index(inputs.upstream.index)
    config = train_config(inputs, params.training.finetuning, cfg, examples, [base], tokenizer, index.dataroot, new=())
    session = PlainSession()
    train_worker(config, session)
    assert session.reports and session.reports[-1]["step"] == 32 // 8
    assert all(0 < r["loss"] < 20 for r in session.reports)
    again = PlainSession()  # same machine, same seed: the very same numbers
    train_worker(config, again)
    assert [r["loss"] for r in again.reports] == [r["loss"] for r in session.reports]
    other = PlainSession()
    train_worker(dataclasses.replace(config, seed=config.seed + 1), other)
    assert [r["loss"] for r in other.reports] != [r["loss"] for r in session.reports]


def test_a_fixed_track_source_overrides_mixing():
    from tracklmm.inputs.collate import Collator
    from tracklmm.inputs.examples import Example

    examples = [Example(f"qa{i}", "s", "q", "a", ()) for i in range(200)]
    mixed = Collator(None, {}, None, max_length=8, with_tracks=True, mix_p=0.5)
    assert {mixed.source(e) for e in examples} == {"gt", "tracker"}
    for source in ("gt", "tracker"):
        fixed = Collator(None, {}, None, max_length=8, with_tracks=True, mix_p=0.5, track_source=source)
        assert {fixed.source(e) for e in examples} == {source}
    with pytest.raises(ValueError, match="track_source"):
        Collator(None, {}, None, max_length=8, with_tracks=True, track_source="both")


def test_rehearsal_draws_the_train_scenes_pretraining_qas(micro_params, micro_pipeline, micro_index):
    from tracklmm.data.index import load_index
    from tracklmm.inputs.examples import annotation_examples
    from tracklmm.training.stages import Inputs, rehearsal_examples

    inputs = Inputs.of(micro_params)
    index = load_index(inputs.upstream.index)
    assert rehearsal_examples(inputs, index) == []  # the default share is 0

    def with_share(share, seed=None):
        finetuning = micro_params.training.finetuning.model_copy(update={"annotation_share": share, "seed": seed})
        training = micro_params.training.model_copy(update={"finetuning": finetuning})
        return dataclasses.replace(inputs, training=training)

    train_scenes = set(micro_index["splits"]["train"]["scene_tokens"])
    pool = annotation_examples(inputs.upstream.annotation, scenes=train_scenes)
    everything = annotation_examples(inputs.upstream.annotation)
    assert len(everything) > len(pool) > 0  # the annotation file also holds other splits' QAs here
    half = rehearsal_examples(with_share(0.5), index)
    assert len(half) == round(len(pool) / 2) and set(half) <= set(pool)
    assert rehearsal_examples(with_share(0.5), index) == half  # every variant draws the same QAs
    assert rehearsal_examples(with_share(0.5, seed=7), index) != half  # a fine-tuning seed draws its own
    assert sorted(rehearsal_examples(with_share(1.0), index), key=lambda e: e.qa_id) == sorted(
        pool, key=lambda e: e.qa_id
    )


@pytest.mark.parametrize(
    "variant, phase",
    [
        ("image", "base"),
        ("image", "finetuning"),
        ("video", "finetuning"),
        ("tracks", "base"),
        ("tracks", "pretraining"),
        ("tracks", "pretraining_objects"),
        ("tracks", "finetuning"),
        ("tracks", "all"),
    ],
)
def test_every_trainable_parameter_of_a_phase_reaches_the_loss(variant, phase):
    """Why DDP runs with find_unused_parameters=False (the released code searches every step):
    every phase's trainable tensors get a gradient, at the tiny preset and with params.yaml's
    model overrides."""
    import yaml
    from conftest import REPO
    from test_model import batch_for, make

    from tracklmm.model.config import flatten_overrides

    overrides = flatten_overrides(yaml.safe_load((REPO / "params.yaml").read_text())["training"]["model_overrides"])
    for changes in ({}, overrides):
        model = make(variant, **changes)
        model.set_phase(phase)
        model.train()
        model(batch_for(model))["loss"].backward()
        unused = [name for name, p in model.named_parameters() if p.requires_grad and p.grad is None]
        assert not unused, unused


def test_progress_lines_at_most_every_ten_seconds_and_at_the_last_step():
    from tracklmm.training.loop import Progress

    clock = iter([0.0, 1.0, 5.0, 12.0, 13.0])
    progress = Progress(total=4, epochs=2, clock=lambda: next(clock))
    lines = [progress.step({"step": n, "epoch": n // 3, "loss": 1.0 / n, "samples_per_s": 8.0}) for n in (1, 2, 3, 4)]
    assert lines[0] is None and lines[1] is None  # within 10 s of the start
    assert lines[2] == "epoch 2/2 step 3/4 loss 0.3333 8.0 samples/s ETA 0:04"  # 12 s for 3 steps: 4 s left
    assert lines[3].startswith("epoch 2/2 step 4/4")  # the last step always says so
