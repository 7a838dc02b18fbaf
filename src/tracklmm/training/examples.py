"""Training examples: (question, answer) pairs with where their images and tracks come from.

DriveLM examples come from the drivelm stage's LLaMA-format files, pretraining examples from
the annotation stage (one per conversation turn). Each keeps its QA id (the key into the
tracking stage's windows) and the image paths of its key frame; the video variant also needs the
four previous key frames' images, read from the nuScenes sample chain.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tracklmm.data.geometry import CAMERAS
from tracklmm.io import read_json


@dataclass(frozen=True)
class Example:
    qa_id: str
    sample_token: str
    question: str
    answer: str
    images: tuple[str, ...]  # dataroot-relative, CAMERAS order: the key frame, or 5 frames x 6 views (video)


def drivelm_examples(path: str | Path) -> list[Example]:
    return [Example(r["id"], r["sample_token"], r["conversations"][0]["value"], r["conversations"][1]["value"],
                    tuple(r["image"])) for r in read_json(path, what="DriveLM LLaMA-format set")]


def annotation_examples(path: str | Path, scenes: set[str] | None = None) -> list[Example]:
    """One example per QA turn; ``scenes``: only those scene tokens' samples."""
    out = []
    for record in read_json(path, what="annotation QAs"):
        if scenes is not None and record["scene_token"] not in scenes:
            continue
        turns = record["conversations"]
        for n, qa in enumerate(record["qa"]):
            out.append(Example(qa["id"], record["sample_token"], turns[2 * n]["value"], turns[2 * n + 1]["value"],
                               tuple(record["image"])))
    return out


def with_video_frames(examples: list[Example], nusc, frames: int) -> list[Example]:
    """Replace each example's images by `frames` key frames x 6 views, oldest first (the first
    frame of a scene repeats where the history is shorter)."""
    cache: dict[str, tuple[str, ...]] = {}
    out = []
    for example in examples:
        if example.sample_token not in cache:
            tokens = [example.sample_token]
            while len(tokens) < frames:
                prev = nusc.get("sample", tokens[0])["prev"]
                tokens.insert(0, prev or tokens[0])
            cache[example.sample_token] = tuple(
                nusc.get("sample_data", nusc.get("sample", t)["data"][camera])["filename"] for t in tokens for camera in CAMERAS)
        out.append(Example(example.qa_id, example.sample_token, example.question, example.answer, cache[example.sample_token]))
    return out
