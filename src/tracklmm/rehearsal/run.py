"""``make rehearsal``: the paper route end to end on stand-ins, as a user would run it.

A fresh copy of this checkout (its tracked and untracked-but-not-ignored files, a git
repository of its own) gets the rehearsal params (params.yaml with params/real-nuscenes.yaml
applied, and the stand-ins' paths and sizes) as its params.yaml, and ``dvc repro`` runs every
stage there: prepare (real mode) -> annotation -> drivelm -> tracking (AMOTA on the devkit's official val) -> base by
conversion -> pretraining -> fine-tuning of every variant -> evaluation on the questions-only
test file -> the report. Then the results are checked (``check``): the converted base equals the
stand-ins tensor by tensor, every variant wrote a submission with one answer per question and
no scores, AMOTA ran on ``val``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch

from tracklmm import env
from tracklmm.env import PACKAGE_CHECKOUT
from tracklmm.model.checkpoint import load_model
from tracklmm.model.sources import clip_state, read_adapter
from tracklmm.outputs import MARKER, Output, check_owned, directory_record
from tracklmm.presets import applied
from tracklmm.rehearsal.standins import allowed_change, changed_keys, write_standins
from tracklmm.rehearsal.weights import expected_base_tensors


def clone_checkout(source: Path, target: Path) -> Path:
    """A copy of a checkout's files as a fresh clone sees them (plus what is not committed yet),
    in a git repository of its own."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=source, capture_output=True, text=True, check=True
    ).stdout.split()
    for name in files:
        if (source / name).is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source / name, target / name)
    return target


def clean_env(root: Path, home: Path) -> dict[str, str]:
    """What a stage sees in a fresh shell: the venv on PATH, its own MLflow store and home."""
    return {
        "PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin",
        "HOME": str(home),
        "DVC_NO_ANALYTICS": "1",
        "MLFLOW_TRACKING_URI": f"sqlite:///{root}/mlruns/mlflow.db",
        "GIT_AUTHOR_NAME": "rehearsal",
        "GIT_AUTHOR_EMAIL": "r@localhost",
        "GIT_COMMITTER_NAME": "rehearsal",
        "GIT_COMMITTER_EMAIL": "r@localhost",
    }


def check(repo: Path, standins: Path, params: dict) -> dict:
    """What the rehearsal must show; returns the figures, raises AssertionError on a miss."""

    base = load_model(repo / params["training"]["base"]["out_dir"] / "checkpoint", with_clip=True)
    files = params["training"]["base"]
    _, adapter = read_adapter(files["adapter_checkpoint"])
    expected = expected_base_tensors(
        Path(files["llm_path"]), adapter, clip_state(files["clip_checkpoint"]), base.cfg.llm
    )
    actual = dict(base.named_parameters())
    different = sorted(
        n
        for n in set(actual) | set(expected)
        if n not in actual or n not in expected or not torch.equal(actual[n], expected[n].to(actual[n].dtype))
    )
    assert not different, f"converted tensors differ from the stand-ins: {different[:5]}"
    questions = json.loads((repo / "data" / "drivelm" / "test_llama.json").read_text())
    variants = params["training"]["variants"]
    for variant in variants:
        submission = json.loads((repo / "data" / "evaluation" / variant / "submission.json").read_text())
        assert sorted(r["id"] for r in submission["results"]) == sorted(q["id"] for q in questions), variant
        metrics = json.loads((repo / "metrics" / "evaluation" / f"{variant}.json").read_text())
        assert metrics["scored"] is False and "accuracy" not in metrics, variant
    tracking = json.loads((repo / "metrics" / "tracking.json").read_text())
    assert tracking["eval_split"] == "val" and tracking["amota"] is not None and tracking["gt_only_samples"] > 0
    unmatched = tracking["key_objects"]["ctags_unmatched_by_kind"]["tracker"]
    assert unmatched.get("Traffic element", 0) > 0, unmatched  # traffic lights and signs name no track
    answer = ask(repo, params, variants[-1], questions[0])
    return {
        "converted_tensors_equal": len(expected),
        "submissions": variants,
        "test_questions": len(questions),
        "amota_official_val": round(tracking["amota"], 3),
        "gt_only_samples": tracking["gt_only_samples"],
        "ctags_unmatched_by_kind": unmatched,
        "ask": answer,
    }


def ask(repo: Path, params: dict, variant: str, record: dict) -> str:
    """``python -m tracklmm.ask`` in the rehearsal's checkout, about the first test question."""
    checkpoint = repo / params["training"]["finetuning"]["out_dir"] / variant / "checkpoint"
    question = record["conversations"][0]["value"].removeprefix("<image>\n")
    done = subprocess.run(
        [sys.executable, "-m", "tracklmm.ask", "--checkpoint", str(checkpoint), "--scene", record["scene_token"]]
        + ["--frame", record["sample_token"], "--question", question, "--params", "params.yaml"],
        cwd=repo,
        env=clean_env(repo, repo.parent),
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout.splitlines()[0] if done.stdout.strip() else ""


def rehearse(work: Path, *, log=print) -> dict:
    """Stand-ins, a fresh copy of the checkout, ``dvc repro`` there, the checks; returns the figures."""

    started = time.perf_counter()
    work = Path(work).resolve()
    # The scratch folder is replaced only if a rehearsal wrote every file in it (its record), else refused.
    check_owned(Output("--work", work, directory=True), "rehearsal")
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    try:
        return _rehearse(work, started, log)
    finally:  # what this run wrote, so that the next run may replace it
        (work / MARKER).write_text(json.dumps(directory_record("rehearsal", work), indent=1) + "\n")


def _rehearse(work: Path, started: float, log) -> dict:
    real = applied(PACKAGE_CHECKOUT / "params" / "real-nuscenes.yaml", PACKAGE_CHECKOUT / "params.yaml")
    made = write_standins(work / "standins", real)
    extra = [k for k in changed_keys(real, made["params"]) if not allowed_change(k)]
    assert not extra, f"the rehearsal params differ from the real preset's beyond paths and sizes: {extra}"
    log(f"rehearsal: stand-ins in {work / 'standins'} ({time.perf_counter() - started:.0f} s)")
    repo = clone_checkout(PACKAGE_CHECKOUT, work / "repo")
    shutil.copy2(made["params_path"], repo / "params.yaml")
    env = clean_env(repo, work)
    for command in (["git", "init", "-q"], ["git", "add", "-A"], ["git", "commit", "-qm", "rehearsal"]):
        subprocess.run(command, cwd=repo, env=env, check=True, capture_output=True)
    log("rehearsal: dvc repro (every stage of the real preset) ...")
    done = subprocess.run(["dvc", "repro"], cwd=repo, env=env, capture_output=True, text=True)
    (work / "dvc_repro.log").write_text(done.stdout + done.stderr)
    if done.returncode:
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-15:])
        raise RuntimeError(f"dvc repro failed (log: {work / 'dvc_repro.log'}):\n{tail}")
    figures = check(repo, work / "standins", made["params"])
    figures["wall_s"] = round(time.perf_counter() - started, 1)
    (work / "rehearsal.json").write_text(json.dumps(figures, indent=1))
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m tracklmm.rehearsal", description=__doc__.splitlines()[0])
    parser.add_argument("--work", default=".cache/rehearsal", help="scratch folder (replaced on every run)")
    args = parser.parse_args()
    os.environ.pop("TRACKLMM_ROOT", None)
    env.configure()
    figures = rehearse(Path(args.work))
    print(json.dumps(figures, indent=1))
    return 0
