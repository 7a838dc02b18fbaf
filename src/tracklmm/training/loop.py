"""The shared train loop, run by every Ray Train worker (or alone, without Ray, for benchmarks).

AdamW (betas 0.9 / 0.95, no weight decay on 1-D parameters), linear warm-up then half-cycle
cosine per optimiser step (transformers' scheduler), effective lr = base_lr x global batch / 256
as the reference does, gradient accumulation, bf16 autocast on GPU and fp32 on CPU, fixed seeds.
Every ``checkpoint_every`` optimiser steps the trainable tensors, the optimiser and the scheduler
are reported as a Ray Train checkpoint (dropout is seeded per step, so no RNG state is needed); a
restarted worker resumes from the latest one and skips the batches already done, so a resumed run
ends where an uninterrupted run ends.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import random
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch.utils.data import DataLoader, DistributedSampler

from tracklmm import env
from tracklmm.config import TrainPhase
from tracklmm.inputs.collate import Collator
from tracklmm.inputs.examples import Example
from tracklmm.model.checkpoint import assemble, lineage
from tracklmm.model.clip_encoder import FeatureCache
from tracklmm.model.config import ModelConfig
from tracklmm.model.tensorfiles import load_safetensors
from tracklmm.model.tokenizer import load_tokenizer
from tracklmm.tracking.keyobjects import TrackWindows

HISTORY = "history.json"
# At most one progress line per this many seconds from rank 0 (a person watching a long stage).
PROGRESS_EVERY_S = 10.0


@dataclass(frozen=True)
class WorkerConfig:
    """Everything a Train worker needs, typed and frozen: Ray pickles it to each worker, and its
    digest names the run (a rerun with the same config resumes from its checkpoints). ``tag``
    sets runs apart that would otherwise share a name (benchmarks' repeats)."""

    seed: int
    model: ModelConfig
    parents: tuple[str, ...]
    new: tuple[str, ...]  # the tensors this stage starts afresh (everything else from the parents)
    examples: tuple[Example, ...]
    tokenizer: str
    feature_cache: str
    dataroot: str
    windows: str
    settings: TrainPhase  # the phase's knobs: epochs, lr, batch, mixing, clipping, checkpoints
    cpus_per_worker: float
    log_every: int = 20
    mlflow_run_id: str | None = None
    mlflow_uri: str | None = None
    tag: str = ""

    def digest(self) -> str:
        stable = {
            **{f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "mlflow_run_id"},
            "model": self.model.to_dict(),
            "settings": self.settings.model_dump(),
            "examples": [list(e.__dict__.values()) for e in self.examples],
        }
        return hashlib.sha256(json.dumps(stable, sort_keys=True, default=str).encode()).hexdigest()[:12]


class LengthGroupedBatches:
    """Batches of similar length (less padding), in a seeded order: within windows of
    ``batch_size * group`` shard indices, sort by text length, cut into batches, shuffle them."""

    def __init__(self, sampler: DistributedSampler, lengths: list[int], batch_size: int, seed: int, group: int = 50):
        self.sampler, self.lengths, self.batch_size, self.seed, self.group = sampler, lengths, batch_size, seed, group
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.sampler.set_epoch(epoch)

    def __iter__(self):
        indices = list(self.sampler)
        window = self.batch_size * self.group
        batches = []
        for start in range(0, len(indices), window):
            chunk = sorted(indices[start : start + window], key=lambda i: self.lengths[i])
            batches.extend(chunk[i : i + self.batch_size] for i in range(0, len(chunk), self.batch_size))
        random.Random(f"{self.seed}:{self.epoch}").shuffle(batches)
        return iter(batches)

    def __len__(self) -> int:
        return math.ceil(len(self.sampler) / self.batch_size)


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    decay, no_decay = [], []
    for param in model.parameters():
        if param.requires_grad:
            (decay if param.ndim >= 2 else no_decay).append(param)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def keep_trainable_fp32(model: torch.nn.Module) -> None:
    """Trainable parameters in fp32 (AdamW's updates are lost in bf16), frozen ones as loaded."""
    for param in model.parameters():
        if param.requires_grad and param.dtype != torch.float32:
            param.data = param.data.float()


def effective_lr(base_lr: float, global_batch: int) -> float:
    return base_lr * global_batch / 256


def worker_features(run: WorkerConfig, examples: tuple[Example, ...], device, rank: int, world: int):
    """The CLIP tokens of every image the examples use: this worker computes its share of those
    the cache lacks (where the GPUs are), waits for the others, then reads them lazily."""

    paths = sorted({p for e in examples for p in e.images})
    cache = FeatureCache(run.feature_cache, run.model.clip, device=device)
    cache.fill([Path(run.dataroot) / p for p in paths], rank=rank, world=world)
    if world > 1:
        torch.distributed.barrier()
    return cache.features({p: Path(run.dataroot) / p for p in paths})


def _save_state(
    directory: Path,
    model,
    optimizer,
    scheduler,
    step: int,
    epoch: int,
    batch_in_epoch: int,
    history: list,
    initialised: set[str],
) -> None:
    """The trainable tensors and those this run initialised (a part its phase keeps frozen at
    init, e.g. the ego encoder under ``pretraining_objects``: the model ran with it, so its
    checkpoint holds it), optimiser, scheduler, position, and every step's (step, loss, lr) so far:
    the final checkpoint carries the whole loss curve, whether or not MLflow logged it."""
    kept = {
        n: p.detach().cpu().contiguous() for n, p in model.named_parameters() if p.requires_grad or n in initialised
    }
    save_file(kept, str(directory / "trainable.safetensors"))
    torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}, directory / "optimizer.pt")
    (directory / "state.json").write_text(json.dumps({"step": step, "epoch": epoch, "batch_in_epoch": batch_in_epoch}))
    (directory / HISTORY).write_text(json.dumps(history))


def _load_state(directory: Path, model, optimizer, scheduler) -> dict:
    params = dict(model.named_parameters())
    with torch.no_grad():
        for name, value in load_safetensors(directory / "trainable.safetensors").items():
            params[name].copy_(value)
    state = torch.load(directory / "optimizer.pt", map_location="cpu", weights_only=True)
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    return json.loads((directory / "state.json").read_text()) | {"history": read_history(directory)}


def read_history(directory: Path) -> list[list[float]]:
    """A checkpoint's loss curve: [step, loss, lr] per optimiser step up to its own."""
    return json.loads((Path(directory) / HISTORY).read_text())


class PlainSession:
    """Stands in for ray.train outside Ray (benchmarks of the bare loop): one worker, no checkpoints."""

    class _Context:
        @staticmethod
        def get_world_rank() -> int:
            return 0

        @staticmethod
        def get_world_size() -> int:
            return 1

    class torch:
        @staticmethod
        def get_device():
            return __import__("torch").device("cpu")

    class Checkpoint:
        @staticmethod
        def from_directory(directory):
            return None

    def __init__(self):
        self.reports: list[dict] = []

    def get_context(self):
        return self._Context()

    def get_checkpoint(self):
        return None

    def report(self, metrics, checkpoint=None):
        self.reports.append(dict(metrics))


def train_worker(run: WorkerConfig, session=None) -> None:
    """One worker's training. ``session`` replaces ray.train (PlainSession for the bare loop)."""
    # transformers only where a tokenizer, model or scheduler is built
    from transformers import get_cosine_schedule_with_warmup

    env.configure()
    if session is None:
        # Ray only where training launches
        import ray.train as session
    ray_train = session
    settings = run.settings
    # Ray gives each worker OMP_NUM_THREADS=1 whatever its CPU share: use the CPUs it was granted.
    torch.set_num_threads(max(1, int(run.cpus_per_worker)))
    context = ray_train.get_context()
    rank, world = context.get_world_rank(), context.get_world_size()
    torch.manual_seed(run.seed)
    cfg = run.model
    device = ray_train.torch.get_device()
    # On a GPU the frozen weights live in bf16 (half the memory of a 7B model), the trained ones
    # in fp32 for AdamW; on the CPU everything is fp32.
    frozen_dtype = torch.bfloat16 if device.type == "cuda" else None
    model, provided = assemble(cfg, lineage(*run.parents), device=device, dtype=frozen_dtype, new=run.new)
    initialised = {name for name, _ in model.named_parameters() if name not in provided}
    model.set_phase(settings.phase)
    keep_trainable_fp32(model)
    torch.manual_seed(run.seed + rank)

    examples = run.examples
    tokenizer = load_tokenizer(run.tokenizer)
    features = worker_features(run, examples, device, rank, world)
    windows = TrackWindows.load(run.windows) if cfg.variant == "tracks" else None
    collate = Collator(
        tokenizer,
        features,
        windows,
        max_length=settings.max_length,
        mix_p=settings.mix_p,
        seed=run.seed,
        with_tracks=cfg.variant == "tracks",
    )
    sampler = DistributedSampler(examples, num_replicas=world, rank=rank, shuffle=True, seed=run.seed)
    batches = LengthGroupedBatches(
        sampler, [len(e.question) + len(e.answer) for e in examples], settings.batch_size, run.seed
    )
    loader = DataLoader(examples, batch_sampler=batches, collate_fn=collate)

    model.to(device)
    wrapped = model
    if world > 1:
        # Every phase's trainable parameters all reach the loss (tests/test_training.py checks each
        # phase and variant), so DDP need not search the graph for unused ones every step.
        wrapped = ray_train.torch.prepare_model(
            model, move_to_device=False, parallel_strategy_kwargs={"find_unused_parameters": False}
        )
    accumulation = settings.grad_accum
    global_batch = settings.batch_size * world * accumulation
    optimizer = torch.optim.AdamW(
        param_groups(model, settings.weight_decay), lr=effective_lr(settings.base_lr, global_batch), betas=(0.9, 0.95)
    )
    steps_per_epoch = max(1, math.ceil(len(loader) / accumulation))
    total = steps_per_epoch * settings.epochs
    scheduler = get_cosine_schedule_with_warmup(optimizer, round(steps_per_epoch * settings.warmup_epochs), total)
    trainable = [p for p in model.parameters() if p.requires_grad]

    step, start_epoch, skip, history = 0, 0, 0, []
    checkpoint = ray_train.get_checkpoint()
    if checkpoint:
        with checkpoint.as_directory() as directory:
            state = _load_state(Path(directory), model, optimizer, scheduler)
        step, start_epoch, skip, history = state["step"], state["epoch"], state["batch_in_epoch"], state["history"]
        if rank == 0:
            print(
                f"resuming from the checkpoint at optimiser step {step} (epoch {start_epoch}, batch {skip})", flush=True
            )

    autocast = (
        torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else torch.autocast("cpu", enabled=False)
    )
    metric_log = _MetricLog(run) if rank == 0 and run.mlflow_run_id else None
    progress = Progress(total, settings.epochs, first_step=step) if rank == 0 else None
    seen, started = 0, time.perf_counter()
    for epoch in range(start_epoch, settings.epochs):
        batches.set_epoch(epoch)
        collate.epoch = epoch
        wrapped.train()
        for batch_index, batch in enumerate(loader):
            if epoch == start_epoch and batch_index < skip:
                continue
            # Dropout draws from a stream fixed by (seed, rank, step): nothing to restore on resume.
            torch.manual_seed(run.seed * 1_000_003 + rank * 10_007 + step)
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            with autocast:
                loss = wrapped(batch)["loss"] / accumulation
            loss.backward()
            seen += len(batch["qa_ids"])
            if (batch_index + 1) % accumulation and batch_index + 1 != len(loader):
                continue
            if settings.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(trainable, settings.grad_clip)
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            step += 1
            metrics = {
                "loss": float(loss.detach()) * accumulation,
                "lr": scheduler.get_last_lr()[0],
                "epoch": epoch,
                "step": step,
                "samples_per_s": seen * world / max(time.perf_counter() - started, 1e-9),
            }
            history.append([step, metrics["loss"], metrics["lr"]])
            if progress:
                progress.step(metrics)
            final = epoch == settings.epochs - 1 and batch_index + 1 == len(loader)
            checkpointing = step % settings.checkpoint_every == 0 or final
            if metric_log:
                metric_log.add(metrics, step, flush=checkpointing)
            if checkpointing:
                with tempfile.TemporaryDirectory() as directory:
                    saved = None
                    if rank == 0:
                        next_epoch, next_batch = (
                            (epoch, batch_index + 1) if batch_index + 1 < len(loader) else (epoch + 1, 0)
                        )
                        _save_state(
                            Path(directory),
                            model,
                            optimizer,
                            scheduler,
                            step,
                            next_epoch,
                            next_batch,
                            history,
                            initialised=initialised,
                        )
                        saved = ray_train.Checkpoint.from_directory(directory)
                    ray_train.report(metrics, checkpoint=saved)


class Progress:
    """Rank 0's progress lines for a person watching: epoch, step of all, loss, rate and the time
    left, at most every PROGRESS_EVERY_S seconds and once at the last step."""

    def __init__(
        self, total: int, epochs: int, *, first_step: int = 0, every_s: float = PROGRESS_EVERY_S, clock=time.monotonic
    ):
        self.total, self.epochs, self.first_step, self.every_s, self.clock = total, epochs, first_step, every_s, clock
        self.started = self.last = clock()

    def step(self, metrics: dict) -> str | None:
        now, step = self.clock(), metrics["step"]
        if now - self.last < self.every_s and step < self.total:
            return None
        self.last = now
        done = max(step - self.first_step, 1)
        left = (now - self.started) / done * (self.total - step)
        line = (
            f"epoch {metrics['epoch'] + 1}/{self.epochs} step {step}/{self.total} loss {metrics['loss']:.4f} "
            f"{metrics['samples_per_s']:.1f} samples/s ETA {int(left // 60)}:{int(left % 60):02d}"
        )
        print(line, flush=True)
        return line


class _MetricLog:
    """Every step's loss, lr and rate, written to MLflow in batches: one store write per
    ``log_every`` steps and at each checkpoint (a resumed run then has no gap in its history)."""

    def __init__(self, run: WorkerConfig):
        # mlflow (~1.3 s to import) only where a run is logged or read
        from mlflow.tracking import MlflowClient

        self.client, self.run_id = MlflowClient(tracking_uri=run.mlflow_uri), run.mlflow_run_id
        self.every, self.pending = run.log_every, []

    def add(self, metrics: dict, step: int, *, flush: bool) -> None:
        # mlflow (~1.3 s to import) only where a run is logged or read
        from mlflow.entities import Metric

        timestamp = int(time.time() * 1000)
        self.pending += [Metric(k, float(metrics[k]), timestamp, step) for k in ("loss", "lr", "samples_per_s")]
        if flush or step % self.every == 0:
            self.client.log_batch(self.run_id, metrics=self.pending)
            self.pending = []
