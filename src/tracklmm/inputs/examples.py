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
from tracklmm.errors import InputError
from tracklmm.io import read_json


@dataclass(frozen=True)
class Example:
    qa_id: str
    sample_token: str
    question: str
    answer: str
    images: tuple[str, ...]  # dataroot-relative, CAMERAS order: the key frame, or 5 frames x 6 views (video)


def _records(path: str | Path, what: str) -> list:
    records = read_json(path, what=what)
    if not isinstance(records, list) or not records:
        raise InputError(
            "expected a non-empty list of records (run the stage that writes it)", file=path, field="(top level)"
        )
    return records


def _strings(record, *keys, file, where) -> None:
    for key in keys:
        if not isinstance(record.get(key), str):
            raise InputError("missing or not a string", file=file, field=f"{where}.{key}")


def drivelm_examples(path: str | Path) -> list[Example]:
    out = []
    for n, r in enumerate(_records(path, "DriveLM LLaMA-format set")):
        if not isinstance(r, dict):
            raise InputError("a record must be an object", file=path, field=f"[{n}]")
        _strings(r, "id", "sample_token", file=path, where=f"[{n}]")
        turns, images = r.get("conversations"), r.get("image")
        if not (
            isinstance(turns, list)
            and len(turns) >= 2
            and all(isinstance(t, dict) and isinstance(t.get("value"), str) for t in turns[:2])
        ):
            raise InputError(
                "needs two conversation turns with string values", file=path, field=f"{r['id']}.conversations"
            )
        if not (isinstance(images, list) and images and all(isinstance(i, str) for i in images)):
            raise InputError("needs a list of image paths", file=path, field=f"{r['id']}.image")
        out.append(Example(r["id"], r["sample_token"], turns[0]["value"], turns[1]["value"], tuple(images)))
    return out


def annotation_examples(path: str | Path, scenes: set[str] | None = None) -> list[Example]:
    """One example per QA turn; ``scenes``: only those scene tokens' samples."""
    out = []
    for n, record in enumerate(_records(path, "annotation QAs")):
        try:
            if scenes is not None and record["scene_token"] not in scenes:
                continue
            turns = record["conversations"]
            for k, qa in enumerate(record["qa"]):
                out.append(
                    Example(
                        qa["id"],
                        record["sample_token"],
                        turns[2 * k]["value"],
                        turns[2 * k + 1]["value"],
                        tuple(record["image"]),
                    )
                )
        except (KeyError, IndexError, TypeError) as err:
            raise InputError(
                f"not an annotation record ({type(err).__name__}: {err}); rerun the annotation stage",
                file=path,
                field=f"[{n}]",
            ) from None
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
                nusc.get("sample_data", nusc.get("sample", t)["data"][camera])["filename"]
                for t in tokens
                for camera in CAMERAS
            )
        out.append(
            Example(example.qa_id, example.sample_token, example.question, example.answer, cache[example.sample_token])
        )
    return out
