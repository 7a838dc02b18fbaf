"""Benchmark (not a test): training samples / s, bare loop vs Ray Train with 1 and 2 CPU workers,
and what the CLIP feature cache saves.

    python bench/training_rate.py --examples 640    (after `dvc repro tracking`: the data stages)

Fine-tunes a from-scratch `tracks` model (random weights, a tokenizer fitted on the examples:
the rate does not depend on either) for one epoch on the first N DriveLM train examples of the
embedded world. Plain and Ray runs alternate ``--repeats`` times; medians. The cache figure
compares the measured step with what a sample costs without the cache: decoding and resizing its
6 camera JPEGs (the world's real files) and the frozen CLIP's forward over them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env

env.configure()

import torch  # noqa: E402

from tracklmm.config import load_params  # noqa: E402
from tracklmm.data.index import load_index  # noqa: E402
from tracklmm.inputs import examples as ex  # noqa: E402
from tracklmm.model.checkpoint import EVERYTHING  # noqa: E402
from tracklmm.model.tokenizer import train_bpe  # noqa: E402
from tracklmm.training.launcher import fit  # noqa: E402
from tracklmm.training.loop import PlainSession, train_worker  # noqa: E402
from tracklmm.training.stages import Inputs, model_config, train_config  # noqa: E402


def bench_run(n_examples: int):
    """The benchmarked fine-tuning: a from-scratch `tracks` model, one epoch, no checkpoints, on
    the first N train examples; returns (worker config, examples, model config, settings, index)."""
    params = load_params("params.yaml")
    inputs = Inputs.of(params)
    index = load_index(inputs.upstream.index)
    examples = ex.drivelm_examples(inputs.upstream.drivelm_dir / "train_llama.json")[:n_examples]
    tokenizer = Path(tempfile.mkdtemp(prefix="bench_tokenizer_"))
    vocab = len(train_bpe([e.question + " " + e.answer for e in examples], params.training.base.vocab_size, tokenizer))
    cfg = model_config(params.training, "tracks").with_changes(**{"llm.vocab_size": vocab})
    settings = params.training.finetuning.model_copy(update={"epochs": 1, "checkpoint_every": 10**6})
    config = train_config(inputs, settings, cfg, examples, [], tokenizer, index.dataroot, new=EVERYTHING)
    return config, examples, cfg, settings, index


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--examples", type=int, default=640)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    config, examples, cfg, settings, index = bench_run(args.examples)
    result = {"examples": len(examples), "batch_size": settings.batch_size}

    def plain() -> tuple[float, float]:
        session = PlainSession()
        start = time.perf_counter()
        train_worker(config, session)
        return session.reports[-1]["samples_per_s"], time.perf_counter() - start

    def ray_fit(workers: int, repeat: int) -> tuple[float, float]:
        cpus = 2 // workers  # the two cores split between the workers: 1 x 2 threads, 2 x 1 thread (DDP)
        start = time.perf_counter()
        _, metrics, _ = fit(
            f"bench-{workers}-{repeat}",
            dataclasses.replace(config, tag=f"bench-{workers}-{repeat}", cpus_per_worker=cpus),
            num_workers=workers,
            use_gpu=False,
            cpus_per_worker=cpus,
            max_failures=0,
            runs_dir="runs/bench",
        )
        return metrics["samples_per_s"], time.perf_counter() - start

    # Interleaved repeats: a noisy neighbour slows every kind of run alike; the overhead is a
    # ratio of medians. In-loop rates (the same counter in both) exclude start-up, reported apart.
    runs = {"plain": [], "ray_1": [], "ray_2": []}
    for repeat in range(args.repeats):
        runs["plain"].append(plain())
        runs["ray_1"].append(ray_fit(1, repeat))
        runs["ray_2"].append(ray_fit(2, repeat))
    for kind, measured in runs.items():
        rates, walls = [r for r, _ in measured], [w for _, w in measured]
        result[f"{kind}_samples_per_s_in_loop"] = round(statistics.median(rates), 1)
        result[f"{kind}_wall_s"] = round(statistics.median(walls), 1)
        # wall minus the loop: process-free fixed cost of a fit (Ray start, worker imports, teardown)
        result[f"{kind}_fixed_s"] = round(statistics.median(w - len(examples) / r for r, w in measured), 1)
    result["ray_1_overhead_in_loop"] = round(
        1 - result["ray_1_samples_per_s_in_loop"] / result["plain_samples_per_s_in_loop"], 3
    )
    result["repeats"] = args.repeats

    # Without the cache every sample pays, per epoch: decode + resize of its 6 camera JPEGs and a
    # frozen-CLIP forward. Measured on the world's real files, against the measured step.
    from tracklmm.model.clip_encoder import build_visual, encode_tokens, image_transform, load_image

    visual = build_visual(cfg.clip)
    sample_images = [[index.dataroot / p for p in e.images] for e in examples[: settings.batch_size]]
    start = time.perf_counter()
    transform = image_transform(cfg.clip)
    batch = torch.stack([load_image(path, transform) for paths in sample_images for path in paths])
    decode_per_sample = (time.perf_counter() - start) / len(sample_images)
    start = time.perf_counter()
    with torch.no_grad():
        encode_tokens(visual, batch)
    clip_per_sample = (time.perf_counter() - start) / len(sample_images)
    step_per_sample = 1 / result["plain_samples_per_s_in_loop"]
    result.update(
        decode_s_per_sample_uncached=round(decode_per_sample, 5),
        clip_s_per_sample_uncached=round(clip_per_sample, 5),
        step_s_per_sample=round(step_per_sample, 5),
        cache_speedup=round((step_per_sample + decode_per_sample + clip_per_sample) / step_per_sample, 2),
        cache_speedup_clip_only=round((step_per_sample + clip_per_sample) / step_per_sample, 2),
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
