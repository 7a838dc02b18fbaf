"""Benchmark (not a test): training samples / s, bare loop vs Ray Train with 1 and 2 CPU workers,
and what the CLIP feature cache saves.

    python bench/training_rate.py --examples 640    (after `dvc repro tracking`: the data stages)

Fine-tunes a from-scratch `tracks` model (random weights, a tokenizer fitted on the examples:
the rate does not depend on either) for one epoch on the first N DriveLM train examples of the
embedded world. The cache figure compares the measured step time with the measured cost of
running the frozen CLIP on a sample's 6 images (what every step would pay without the cache).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env  # noqa: E402

env.configure()

import torch  # noqa: E402

from tracklmm.config import load_params  # noqa: E402
from tracklmm.data.index import load_index  # noqa: E402
from tracklmm.training import examples as ex  # noqa: E402
from tracklmm.training.launcher import fit  # noqa: E402
from tracklmm.training.loop import PlainSession, train_worker  # noqa: E402
from tracklmm.model.tokenizer import train_bpe  # noqa: E402
from tracklmm.training.stages import fill_feature_cache, model_config, train_config  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--examples", type=int, default=640)
    args = parser.parse_args()
    params = load_params("params.yaml")
    index = load_index(params.training.index)
    examples = ex.drivelm_examples(Path(params.training.drivelm_dir) / "train_llama.json")[: args.examples]
    tokenizer = Path(tempfile.mkdtemp(prefix="bench_tokenizer_"))
    vocab = len(train_bpe([e.question + " " + e.answer for e in examples], params.training.base.vocab_size, tokenizer))
    cfg = model_config(params, "tracks").with_changes(**{"llm.vocab_size": vocab})
    fill_feature_cache(params, cfg, index.dataroot, examples)
    settings = params.training.finetuning.model_copy(update={"epochs": 1, "checkpoint_every": 10**6})
    config = train_config(params, settings, cfg, examples, [], tokenizer, index.dataroot)
    result = {"examples": len(examples), "batch_size": settings.batch_size}

    session = PlainSession()
    start = time.perf_counter()
    train_worker(config, session)
    result["plain_samples_per_s"] = round(len(examples) / (time.perf_counter() - start), 1)
    for workers in (1, 2):  # the two cores split between the workers: 1 x 2 threads, 2 x 1 thread (DDP)
        cpus = 2 // workers
        start = time.perf_counter()
        _, metrics, _ = fit(f"bench-{workers}", dict(config, bench=workers, cpus_per_worker=cpus), num_workers=workers,
                            use_gpu=False, cpus_per_worker=cpus, max_failures=0, runs_dir="runs/bench")
        result[f"ray_{workers}_workers_samples_per_s_in_loop"] = round(metrics["samples_per_s"], 1)
        result[f"ray_{workers}_workers_wall_s"] = round(time.perf_counter() - start, 1)

    from tracklmm.model.clip_encoder import build_visual, encode_tokens

    visual = build_visual(cfg.clip)
    images = torch.randn(6 * settings.batch_size, 3, cfg.clip.image_size, cfg.clip.image_size)
    start = time.perf_counter()
    with torch.no_grad():
        encode_tokens(visual, images)
    clip_per_sample = (time.perf_counter() - start) / settings.batch_size
    result["clip_s_per_sample_uncached"] = round(clip_per_sample, 5)
    step_per_sample = 1 / result["plain_samples_per_s"]
    result["cache_speedup_estimate"] = round((step_per_sample + clip_per_sample) / step_per_sample, 2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
