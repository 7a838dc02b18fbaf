"""Batches: tokens with answer-only labels, cached CLIP tokens, and GT or tracker tracks.

GT / tracker mixing (training): each example uses the tracker's tracks with probability ``mix_p``
(the paper's best: 0.25), drawn from a stream seeded by (seed, epoch, QA id), so a resumed run
draws exactly what an uninterrupted one would. ``track_source`` ("gt" or "tracker", evaluation
and probes) takes every example's tracks from that one source instead.
"""

from __future__ import annotations

import random

import numpy as np
import torch

from tracklmm.inputs.examples import Example
from tracklmm.model.prompt import IGNORE, encode_for_training, encode_prompts, pad_batch


def uses_tracker(seed: int, epoch: int, qa_id: str, mix_p: float) -> bool:
    return mix_p > 0 and random.Random(f"{seed}:{epoch}:{qa_id}").random() < mix_p


class Collator:
    def __init__(
        self,
        tokenizer,
        features: dict[str, torch.Tensor],
        windows,
        *,
        max_length: int,
        with_tracks: bool,
        mix_p: float = 0.0,
        seed: int = 0,
        track_source: str | None = None,
    ):
        if track_source not in (None, "gt", "tracker"):
            raise ValueError(f"track_source must be 'gt' or 'tracker', not {track_source!r}")
        self.tokenizer, self.features, self.windows = tokenizer, features, windows
        self.max_length, self.mix_p, self.seed, self.with_tracks = max_length, mix_p, seed, with_tracks
        self.track_source = track_source
        self.epoch = 0

    def source(self, example: Example) -> str:
        """Whose tracks this example gets in this epoch: the fixed source, else the mixing draw."""
        if self.track_source is not None:
            return self.track_source
        return "tracker" if uses_tracker(self.seed, self.epoch, example.qa_id, self.mix_p) else "gt"

    def _tracks(self, examples: list[Example]) -> dict[str, torch.Tensor]:
        parts = {"ego": [], "ego_mask": [], "objects": [], "object_mask": []}
        for example in examples:
            arrays = self.windows.example(example.qa_id, self.source(example))
            for key in parts:
                parts[key].append(arrays[key])
        return {key: torch.from_numpy(np.stack(values)) for key, values in parts.items()}

    def clip_tokens(self, examples: list[Example]) -> torch.Tensor:
        """(B, images, tokens, width), filled image by image: with a lazy cache (a worker's), RAM
        holds the batch and one image more, never the data set."""
        first = self.features[examples[0].images[0]]
        out = torch.empty(len(examples), len(examples[0].images), *first.shape, dtype=first.dtype)
        for row, example in enumerate(examples):
            for column, path in enumerate(example.images):
                out[row, column] = first if row == column == 0 else self.features[path]
        return out

    def __call__(self, examples: list[Example]) -> dict:
        ids, labels = zip(
            *(encode_for_training(self.tokenizer, e.question, e.answer, self.max_length) for e in examples)
        )
        input_ids, attention_mask = pad_batch(list(ids), self.tokenizer.pad_token_id, left=False)
        label_ids, _ = pad_batch(list(labels), IGNORE, left=False)
        batch = {
            "input_ids": input_ids,
            "attention_mask": attention_mask,
            "labels": label_ids,
            "clip_tokens": self.clip_tokens(examples),
            "qa_ids": [e.qa_id for e in examples],
        }
        if self.with_tracks:
            batch.update(self._tracks(examples))
        return batch

    def prompts(self, examples: list[Example]) -> dict:
        """For generation: left-padded prompts, no answers."""
        input_ids, attention_mask = encode_prompts(self.tokenizer, [e.question for e in examples], self.max_length)
        batch = {
            "input_ids": input_ids,
            "attention_mask": attention_mask,
            "clip_tokens": self.clip_tokens(examples),
            "qa_ids": [e.qa_id for e in examples],
        }
        if self.with_tracks:
            batch.update(self._tracks(examples))
        return batch
