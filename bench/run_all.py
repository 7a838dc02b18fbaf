"""`make bench`: every figure of issue 9, one subprocess per measurement, into results.json + .md.

    python bench/run_all.py [--quick]

Needs the data stages' outputs (`make bench` runs `dvc repro tracking` first). Figure 6 reads
what the last `dvc repro` of this checkout recorded (.cache/stage_runtime/), rerunning a
13-minute pipeline inside a benchmark would leave no time for the rest, and times `make
test-fast` itself. Where a goal is missed, the profile that shows why is kept beside it.
Benchmarks never fail the build: a figure that cannot run records its error.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tracklmm.outputs import Output, StageOutputs
from tracklmm.report.paper import SECONDS_PER_PROMPT as PAPER_S_PER_PROMPT

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
CENTERPOINT_MS_PER_FRAME = 1.0  # CenterPoint's published tracker (reference/NUSCENES.md)


def run(script: str, *args, timeout: int = 900) -> dict:
    """One benchmark script's JSON line, or {"error": ...}; the wall time of the process beside it."""
    start = time.perf_counter()
    try:
        done = subprocess.run(
            [sys.executable, str(BENCH / script), *map(str, args)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode or not lines:
        return {"error": (done.stderr.strip().splitlines() or ["no output"])[-1]}
    return json.loads(lines[-1]) | {"process_wall_s": round(time.perf_counter() - start, 1)}


def profile(script: str, *args, top: int = 12) -> list[str]:
    """cProfile's top entries by cumulative time for one run of a script."""
    done = subprocess.run(
        [sys.executable, "-m", "cProfile", "-s", "cumulative", str(BENCH / script), *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    lines = done.stdout.splitlines()
    start = next((i for i, line in enumerate(lines) if line.strip().startswith("ncalls")), None)
    return [] if start is None else [line.rstrip() for line in lines[start : start + top + 1]]


def machine() -> dict:
    cpu = (
        next(
            (
                line.split(":", 1)[1].strip()
                for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")
            ),
            platform.processor(),
        )
        if Path("/proc/cpuinfo").exists()
        else platform.processor()
    )
    import torch

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gb": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }


def fast_tier() -> dict:
    """`make test-fast` (the suite less its `slow` tests, two xdist workers), timed here."""
    started = time.perf_counter()
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-n",
            "2",
            "--dist",
            "loadgroup",
            "-q",
            "-m",
            "not slow",
            "-p",
            "no:cacheprovider",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    summary = (done.stdout.strip().splitlines() or [""])[-1]
    return {"wall_s": round(time.perf_counter() - started, 1), "exit_status": done.returncode, "summary": summary}


def figures(quick: bool) -> dict:
    out: dict = {}
    # 1. tracker: raw rate at exact detection counts, and devkit AMOTA on worlds of that density
    out["tracker_rate"] = {
        str(n): run("tracker_rate.py", "--detections", n, "--frames", 60 if quick else 200) for n in (50, 200, 500)
    }
    # ~500 detections per frame is left out of the AMOTA figure: world + devkit evaluation take minutes there
    out["tracker_amota"] = {
        str(n): run("tracker_amota.py", "--objects", objects, "--scenes", 1) for n, objects in ((50, 100), (200, 500))
    }
    slowest = out["tracker_rate"]["500"].get("greedy_centerpoint_frames_per_s", 0)
    if slowest < 2 * 1000 / CENTERPOINT_MS_PER_FRAME:
        out["tracker_profile_500"] = profile("tracker_rate.py", "--detections", 500, "--frames", 40)
    # 2. model overhead: exact FLOPs at the paper preset, CPU wall at the tiny preset
    out["model_flops"] = run("model_flops.py", "--preset", "paper")
    out["model_wall"] = run("model_wall.py", "--repeats", 3 if quick else 7)
    # 3. evaluator
    out["evaluator"] = {
        str(n): run("evaluator_rate.py", "--qas", n) for n in ((1000, 10000) if quick else (1000, 10000, 50000))
    }
    # 4. annotation at trainval scale (metadata only), the colour step on the embedded world
    with tempfile.TemporaryDirectory(prefix="bench_world_") as world:
        scenes = 85 if quick else 850
        out["world_scale"] = run("world_scale.py", "--scenes", scenes, "--samples", 40, "--out", world, timeout=1200)
        out["annotation"] = run("annotation_rate.py", "--world", world, "--workers", 1, 2, timeout=1200)
    out["annotation_colour"] = run("annotation_rate.py", "--world", "data/prepared", "--colour", "--workers", 1, 2)
    # 5. training
    out["training"] = run("training_rate.py", "--examples", 320 if quick else 640, timeout=1200)
    out["ray_processes"] = run("ray_processes.py", "--examples", 640 if quick else 1280)
    # 6. the embedded pipeline and the suite, as recorded
    listed = subprocess.run(
        [str(Path(sys.executable).parent / "dvc"), "stage", "list", "--name-only"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    # the pipeline's stages now, in its order (not an ablation's leftovers); cli.stage_main's file names
    runtimes = [ROOT / ".cache" / "stage_runtime" / f"{name.replace('@', '-')}.json" for name in listed.stdout.split()]
    records = [json.loads(path.read_text()) for path in runtimes if path.is_file()]
    out["repro"] = (
        {
            "stages": records,
            "total_wall_s": round(sum(r["wall_s"] for r in records), 1),
            "peak_rss_gb": max((r["peak_rss_gb"] for r in records), default=None),
        }
        if records
        else {"error": "no stage has recorded a runtime yet: run `make repro`"}
    )
    out["test_fast"] = fast_tier()
    # 7. memory at the paper preset
    out["memory"] = run("model_memory.py", "--preset", "paper")
    # 8. what a process that imports the model stack spends before its work and after it
    out["process_start"] = run("process_start.py", "--repeats", 3 if quick else 5)
    return out


def _fmt(value, digits=1) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:,.{digits}f}"
    return f"{value:,}" if isinstance(value, int) else str(value)


def _goal(ok: bool | None) -> str:
    return "n/a" if ok is None else ("met" if ok else "**missed**")


def _paper_cache_speedup(flops: dict) -> float | None:
    """What the cache saves at the paper preset: a training step costs ~3 forwards (forward +
    backward) of everything but the frozen CLIP, plus one CLIP forward over the 6 views if uncached."""
    parts = flops.get("flops", {}).get("tracks")
    if not parts:
        return None
    rest = 3 * (parts["total"] - parts["clip"])
    return (rest + parts["clip"]) / rest


def markdown(result: dict) -> str:
    f, m = result["figures"], result["machine"]
    lines = [
        f"# Benchmarks ({m['date']}, {m['cpu']}, {m['cores']} cores, {m['memory_gb']} GB, torch {m['torch']})",
        "",
        "Medians of repeated runs; ratios come from the same run; absolute times are context only.",
        "",
    ]
    lines += [
        "## 1. Tracker (one process; AMOTA from the devkit on a synthetic world of that density)",
        "",
        "| detections / frame | greedy frames/s | Hungarian frames/s | greedy ms/frame | AMOTA greedy / Hungarian "
        "(measured det./frame) | goal: >= 2x CenterPoint (~1 ms/frame) |",
        "|---|---|---|---|---|---|",
    ]
    for n in (50, 200, 500):
        rate, amota = f["tracker_rate"].get(str(n), {}), f["tracker_amota"].get(str(n), {})
        greedy = rate.get("greedy_centerpoint_frames_per_s")
        lines.append(
            f"| {n} | {_fmt(greedy)} | {_fmt(rate.get('hungarian_centerpoint_frames_per_s'))} | "
            f"{_fmt(1000 / greedy if greedy else None, 3)} | {_fmt(amota.get('greedy_amota'), 3)} / "
            f"{_fmt(amota.get('hungarian_amota'), 3)} ({_fmt(amota.get('detections_per_frame'))}) | "
            f"{_goal(greedy >= 2000 if greedy else None)} |"
        )
    lines += [
        "",
        "AMOTA at ~500 detections per frame is not measured by `make bench` (the world and the devkit's "
        "evaluation take minutes there); the rate at 500 is.",
    ]
    if f.get("tracker_profile_500"):
        lines += [
            "",
            "Profile at 500 detections per frame (cProfile, cumulative):",
            "",
            "```",
            *f["tracker_profile_500"],
            "```",
        ]
    flops, wall = f["model_flops"], f["model_wall"]
    lines += [
        "",
        "## 2. Model overhead per prompt",
        "",
        "| measure | tracks / image | video / image | goal (tracks / image) |",
        "|---|---|---|---|",
        f"| FLOPs, `paper` preset, 128-token prompt (exact, meta device) | {_fmt(flops.get('tracks_over_image'), 4)} | "
        f"{_fmt(flops.get('video_over_image'), 3)} | {_goal(flops['tracks_over_image'] <= 1.01 if 'tracks_over_image' in flops else None)} (<= 1.01) |",
        f"| CPU wall, `tiny` preset, greedy generation incl. CLIP | {_fmt(wall.get('tracks_over_image'), 3)} | "
        f"{_fmt(wall.get('video_over_image'), 3)} | context: at `tiny` the encoders weigh as much as the 4-layer LLM |",
        f"| the paper: wall on an RTX A6000 | {PAPER_S_PER_PROMPT['tracks'] / PAPER_S_PER_PROMPT['image']:.3f} | "
        f"{PAPER_S_PER_PROMPT['video'] / PAPER_S_PER_PROMPT['image']:.2f} | anchor |",
        "",
        "GPU: `bench/gpu_check.sh` times the `paper` preset in bf16 on one GPU (not run by `make bench`: no GPU here).",
    ]
    lines += [
        "",
        "## 3. Evaluator (judge none)",
        "",
        "| QAs | routing + graph s | Match s | language s | total s | goal |",
        "|---|---|---|---|---|---|",
    ]
    for n, e in f["evaluator"].items():
        lines.append(
            f"| {_fmt(int(n))} | {_fmt(e.get('route_and_graph_s'), 2)} | {_fmt(e.get('match_s'), 2)} | "
            f"{_fmt(e.get('language_s'), 2)} | {_fmt(e.get('total_s'), 2)} | "
            f"{_goal(e['total_s'] < 30) if int(n) == 10000 and 'total_s' in e else ''} |"
        )
    ws, an, col = f["world_scale"], f["annotation"], f["annotation_colour"]
    lines += [
        "",
        "## 4. Annotation (Algorithm 1)",
        "",
        "| world | key samples | 1 worker samples/s | 2 workers samples/s | "
        "trainval estimate, 2 workers | goal: trainval <= 10 min |",
        "|---|---|---|---|---|---|",
        f"| metadata only (no colour), {_fmt(ws.get('scenes'))} scenes x 40 | {_fmt(an.get('key_samples'))} | "
        f"{_fmt(an.get('workers_1_key_samples_per_s'))} | {_fmt(an.get('workers_2_key_samples_per_s'))} | "
        f"{_fmt(an.get('workers_2_trainval_estimate_s'))} s | {_goal(an['workers_2_trainval_estimate_s'] <= 600 if 'workers_2_trainval_estimate_s' in an else None)} |",
        f"| embedded world with colour (images) | {_fmt(col.get('key_samples'))} | {_fmt(col.get('workers_1_key_samples_per_s'))} | "
        f"{_fmt(col.get('workers_2_key_samples_per_s'))} | {_fmt(col.get('workers_2_trainval_estimate_s'))} s | context |",
        "",
        f"Writing the trainval-scale metadata: {_fmt(ws.get('generate_s'))} s; devkit load {_fmt(ws.get('devkit_load_s'))} s; "
        f"peak RSS {_fmt(ws.get('peak_rss_gb'), 2)} GB.",
    ]
    tr, paper_cache = f["training"], _paper_cache_speedup(f["model_flops"])
    if "plain_samples_per_s_in_loop" in tr:
        overhead = tr["ray_1_overhead_in_loop"]
        lines += [
            "",
            f"## 5. Training (tiny preset, tracks, CPU; median of {tr['repeats']} interleaved runs)",
            "",
            "| loop | samples/s in the loop | fixed cost per fit s (wall - loop) | goal |",
            "|---|---|---|---|",
            f"| plain (no Ray) | {_fmt(tr['plain_samples_per_s_in_loop'])} | {_fmt(tr['plain_fixed_s'])} | |",
            f"| Ray Train, 1 worker x 2 threads | {_fmt(tr['ray_1_samples_per_s_in_loop'])} | {_fmt(tr['ray_1_fixed_s'])} | "
            f"overhead in the loop {overhead:.1%}: {_goal(overhead <= 0.10)} (<= 10 %) |",
            f"| Ray Train, 2 workers x 1 thread (DDP) | {_fmt(tr['ray_2_samples_per_s_in_loop'])} | {_fmt(tr['ray_2_fixed_s'])} | "
            "context (2 cores; global batch doubles) |",
            f"| CLIP feature cache, `tiny` (measured: JPEG decode + resize + CLIP per sample vs the step) | "
            f"{_fmt(tr['cache_speedup'], 2)}x | | {_goal(tr['cache_speedup'] >= 3)} (>= 3x) |",
            f"| the same, CLIP forward only (images already decoded) | {_fmt(tr['cache_speedup_clip_only'], 2)}x | | context |",
            f"| CLIP feature cache, `paper` (FLOPs: step = 3 x forward without CLIP; decode not counted) | "
            f"{_fmt(paper_cache, 2)}x | | {_goal(paper_cache >= 3) if paper_cache else 'n/a'} (>= 3x) |",
            "",
            f"Per sample without the cache: decode + resize {_fmt(tr['decode_s_per_sample_uncached'] * 1000, 1)} ms, "
            f"CLIP {_fmt(tr['clip_s_per_sample_uncached'] * 1000, 1)} ms; the cached step "
            f"{_fmt(tr['step_s_per_sample'] * 1000, 1)} ms. The fixed cost of a Ray fit is paid once per training stage.",
        ]
        procs = f.get("ray_processes", {})
        if procs.get("cpu_s_by_process"):
            lines += [
                "",
                f"Where a Ray fit's CPU goes (bench/ray_processes.py: {procs['examples']} examples, fit "
                f"{_fmt(procs['fit_wall_s'])} s wall, loop {_fmt(procs['loop_s'])} s; CPU seconds per process):",
                "",
                "```",
                *[f"{cpu:7.2f}  {name}" for cpu, name in procs["cpu_s_by_process"]],
                "```",
            ]
    else:
        lines += ["", "## 5. Training", "", f"not measured: {tr.get('error')}"]
    rp, ts = f["repro"], f.get("test_fast", {"error": "not measured"})
    lines += ["", "## 6. The embedded pipeline and the suite (as last recorded in this checkout)", ""]
    if "stages" in rp:
        lines += ["| stage | wall s | peak RSS GB |", "|---|---|---|"]
        lines += [f"| {r['stage']} | {_fmt(r['wall_s'])} | {_fmt(r['peak_rss_gb'], 2)} |" for r in rp["stages"]]
        lines += [
            f"| **sum of stages** (dvc's own time on top) | {_fmt(rp['total_wall_s'])} ({_goal(rp['total_wall_s'] <= 900)}: <= 15 min) | "
            f"{_fmt(rp['peak_rss_gb'], 2)} ({_goal(rp['peak_rss_gb'] <= 6)}: <= 6 GB) |"
        ]
    else:
        lines.append(rp["error"])
    lines += [
        "",
        f"`make test-fast` (every test but the `slow` ones): {_fmt(ts['wall_s'])} s ({ts['summary']})"
        if "wall_s" in ts
        else f"`make test-fast`: {ts.get('error')}",
    ]
    mem = f["memory"]
    if "phases" in mem:
        lines += [
            "",
            f"## 7. Training memory at the `paper` preset (estimate; bf16 autocast, batch {mem['batch_size_per_gpu']} per GPU, "
            f"{mem['seq']} tokens, {mem['gpus']} x {mem['gpu_gb']:.0f} GB data parallel)",
            "",
            "| phase | trainable params | weights GB | grads + AdamW GB | activations GB | per GPU GB | fits |",
            "|---|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {name} | {_fmt(p['trainable_params'])} | {p['weights_gb']} | {p['grads_and_adamw_gb']} | "
            f"{p['activations_gb']} | {p['per_gpu_gb']} | {'yes' if p['fits'] else 'no'} |"
            for name, p in mem["phases"].items()
        ]
        lines += [
            "",
            "Method: bench/model_memory.py (frozen weights bf16, trainable fp32 + grads + AdamW moments, "
            "LLM activations after Korthikanti et al. 2022 without recomputation).",
        ]
    lines += _process_start(f.get("process_start", {"error": "not measured"}))
    return "\n".join(lines) + "\n"


def _process_start(ps: dict) -> list[str]:
    lines = ["", "## 8. A process's start-up and exit with the model stack (CPU s, median of fresh interpreters)", ""]
    if "error" in ps:
        return lines + [ps["error"]]
    return lines + [
        "| imports | exit (atexit + teardown) | total |",
        "|---|---|---|",
        f"| {ps['imports_cpu_s']} | {ps['exit_cpu_s']} | {ps['total_cpu_s']} |",
        "",
        f"`{ps['stack']}` ({ps['modules']:,} modules), {ps['repeats']} runs (bench/process_start.py).",
    ]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run of the harness)")
    args = parser.parse_args()
    start = time.perf_counter()
    result = {"machine": machine(), "quick": args.quick, "figures": figures(args.quick)}
    result["bench_wall_s"] = round(time.perf_counter() - start, 1)
    name = "results_quick" if args.quick else "results"
    # Owned outputs like a stage's: replaced only if bench wrote them (their records are committed), both or neither.
    outputs = {
        "json": Output("bench results", BENCH / f"{name}.json"),
        "markdown": Output("bench results", BENCH / f"{name}.md"),
    }
    with StageOutputs("bench", outputs) as outs:
        outs["json"].write_text(json.dumps(result, indent=1, default=str) + "\n")
        outs["markdown"].write_text(markdown(result))
    print(markdown(result))
    print(f"bench: {result['bench_wall_s']:.0f} s; wrote bench/{name}.json and bench/{name}.md")


if __name__ == "__main__":
    main()
