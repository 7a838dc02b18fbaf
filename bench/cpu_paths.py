"""Which results differ when the CPU takes other code paths: the whole pipeline (small world,
short training, the tracks variant) twice, once as this machine dispatches and once with every
library held to its baseline kernels (torch's ATen without AVX2 / AVX-512, MKL's compatible path,
oneDNN to SSE4.1, OpenBLAS's Prescott kernels, numpy without AVX-512, glibc's libm without FMA):
what another CPU type would run. Writes bench/cpu_paths.json and bench/cpu_paths.md.

    python bench/cpu_paths.py [--examples 96]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

from tracklmm.outputs import Output, StageOutputs, sha256

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import data_manifest  # noqa: E402  (tools/ is no package)

BASELINE_KERNELS = {
    "ATEN_CPU_CAPABILITY": "default",
    "MKL_CBWR": "COMPATIBLE",
    "DNNL_MAX_CPU_ISA": "SSE41",
    "OPENBLAS_CORETYPE": "Prescott",
    "NPY_DISABLE_CPU_FEATURES": "AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL",
    "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX512F,-AVX512VL,-AVX512BW,-AVX512DQ",
    "JSIMD_FORCESSE2": "1",
}
STAGES = [
    ["prepare"],
    ["annotation"],
    ["drivelm"],
    ["tracking"],
    ["base"],
    ["pretraining"],
    ["finetuning", "--variant", "tracks"],
    ["evaluation", "--variant", "tracks"],
]
TRAINING = {"epochs": 1, "batch_size": 8, "checkpoint_every": 100, "max_length": 160}


def bench_params(root: Path, examples: int) -> dict:
    """The embedded default on the whole-pipeline test's world, trained briefly, MLflow off."""
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["prepare"]["synthetic"].update(json.loads(data_manifest.MANIFEST.read_text())["world"])
    params["mlflow"]["enabled"] = False
    training = params["training"]
    training.update(
        max_examples=examples,
        runs_dir=str(root / "runs"),
        feature_cache=str(root / ".cache" / "clip_features"),  # CLIP runs on each run's own kernels
        variants=["tracks"],
    )
    training["ray"].update(num_workers=1, cpus_per_worker=2)
    for stage in ("base", "pretraining", "finetuning"):
        training[stage].update(TRAINING)
    training["base"]["vocab_size"] = 500
    params["evaluation"].update(max_new_tokens=8, judge_cache=str(root / ".cache" / "judge.sqlite"))
    return params


def run_pipeline(env_changes: dict[str, str], examples: int, root: Path) -> float:
    """Every stage in ``root``; returns the wall seconds."""
    started = time.perf_counter()
    data_manifest.run_stages(root, bench_params(root, examples), STAGES, {**os.environ, **env_changes})
    return time.perf_counter() - started


def losses(path: Path) -> list[float]:
    return [float(line.split(",")[1]) for line in path.read_text().splitlines()[1:]]


def compare(a: Path, b: Path, params: dict) -> dict:
    data_a = data_manifest.file_digests(a, data_manifest.data_outs(params))
    data_b = data_manifest.file_digests(b, data_manifest.data_outs(params))
    result = {
        "data_files": len(data_a),
        "data_files_differing": len(data_manifest.differences(data_a, data_b)),
        "training": {},
    }
    metrics_dir = params["training"]["metrics_dir"]
    for stage, run, out_dir in (
        ("base", "base", params["training"]["base"]["out_dir"]),
        ("pretraining", "pretraining", params["training"]["pretraining"]["out_dir"]),
        ("finetuning", "finetuning-tracks", params["training"]["finetuning"]["out_dir"] + "/tracks"),
    ):
        la, lb = losses(a / metrics_dir / f"{run}_loss.csv"), losses(b / metrics_dir / f"{run}_loss.csv")
        weights = f"{out_dir}/checkpoint/model.safetensors"
        result["training"][stage] = {
            "steps": len(la),
            "final_loss": [la[-1], lb[-1]],
            "max_abs_loss_difference": max(abs(x - y) for x, y in zip(la, lb, strict=True)),
            "first_step_differing": next((i + 1 for i, (x, y) in enumerate(zip(la, lb)) if x != y), None),
            "weights_identical": sha256(a / weights) == sha256(b / weights),
        }
    scores = params["evaluation"]["metrics_dir"] + "/tracks.json"
    sa, sb = (json.loads((root / scores).read_text()) for root in (a, b))
    predictions = params["evaluation"]["out_dir"] + "/tracks/predictions.json"
    pa, pb = (json.loads((root / predictions).read_text()) for root in (a, b))
    answers_a, answers_b = (
        [p["answer"] for p in preds] if isinstance(preds, list) else list(preds.values()) for preds in (pa, pb)
    )
    result["evaluation"] = {
        "answers": len(answers_a),
        "answers_differing": sum(x != y for x, y in zip(answers_a, answers_b, strict=True)),
        "final_score": [sa["final"]["score"], sb["final"]["score"]],
        "final_ci95": [sa["final"]["ci95"], sb["final"]["ci95"]],
        "accuracy": [sa["accuracy"], sb["accuracy"]],
    }
    return result


def markdown(result: dict) -> str:
    ev = result["evaluation"]
    lines = [
        f"# Results across CPU code paths ({result['machine']}, {result['date']})",
        "",
        f"The whole pipeline twice on the small world ({result['examples']} examples per training stage, "
        "one epoch, the tracks variant): as this machine dispatches, and with every library held to its "
        "baseline kernels (bench/cpu_paths.py).",
        "",
        f"- Data stages: {result['data_files_differing']} of {result['data_files']} files differ.",
        "",
        "| training stage | steps | first step whose loss differs | largest loss difference "
        "| final loss (this CPU / baseline) | weights identical |",
        "|---|---|---|---|---|---|",
    ]
    for stage, t in result["training"].items():
        lines.append(
            f"| {stage} | {t['steps']} | {t['first_step_differing'] or 'none'} | {t['max_abs_loss_difference']:.2g} | "
            f"{t['final_loss'][0]:.6f} / {t['final_loss'][1]:.6f} | {'yes' if t['weights_identical'] else 'no'} |"
        )
    delta = abs(ev["final_score"][0] - ev["final_score"][1])
    width = min(hi - lo for lo, hi in ev["final_ci95"])
    lines += [
        "",
        f"- Evaluation: {ev['answers_differing']} of {ev['answers']} answers differ; final score "
        f"{ev['final_score'][0]:.4f} / {ev['final_score'][1]:.4f} (difference {delta:.2g}, against a 95 % "
        f"interval {width:.2g} wide); accuracy {ev['accuracy'][0]:.4f} / {ev['accuracy'][1]:.4f}.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=96)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="tracklmm-cpu-paths-") as tmp:
        this, baseline = Path(tmp) / "this_cpu", Path(tmp) / "baseline"
        this.mkdir(), baseline.mkdir()
        walls = [run_pipeline({}, args.examples, this), run_pipeline(BASELINE_KERNELS, args.examples, baseline)]
        result = compare(this, baseline, bench_params(this, args.examples))
    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if "model name" in line
        ),
        "unknown CPU",
    )
    result |= {
        "machine": cpu,
        "date": time.strftime("%Y-%m-%d"),
        "examples": args.examples,
        "baseline_kernels": BASELINE_KERNELS,
        "wall_s": [round(w, 1) for w in walls],
    }
    outputs = {
        "json": Output("bench cpu paths", ROOT / "bench" / "cpu_paths.json"),
        "markdown": Output("bench cpu paths", ROOT / "bench" / "cpu_paths.md"),
    }
    with StageOutputs("bench cpu paths", outputs) as outs:
        outs["json"].write_text(json.dumps(result, indent=1) + "\n")
        outs["markdown"].write_text(markdown(result))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
