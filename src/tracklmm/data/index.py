"""The prepare stage's index.json, read back with its paths resolved."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tracklmm.data.drivelm import drop_items, load_drivelm
from tracklmm.data.nuscenes_db import open_nuscenes
from tracklmm.errors import InputError
from tracklmm.io import read_json


@dataclass(frozen=True)
class DataIndex:
    path: Path
    source: str
    synthetic: bool
    version: str
    dataroot: Path
    drivelm_train: Path
    drivelm_test: Path | None
    image_base: Path | None  # None: DriveLM image paths are relative to each DriveLM file's directory
    splits: dict
    truth: Path | None
    dropped: dict  # QAs / key-object entries a c-tag outside its image keeps out of training, per file role
    answers: dict  # per DriveLM file role: whether it has answers (the challenge test file has none)
    tables_checked: list | None  # the tables' fingerprint when prepare checked them

    def scene_tokens(self, split: str) -> list[str]:
        if split not in self.splits:
            raise InputError(f"unknown split {split!r}; the index has {sorted(self.splits)}", file=self.path)
        return list(self.splits[split]["scene_tokens"])

    def drivelm_file(self, role: str, *, for_training: bool = False) -> dict:
        """The DriveLM file of ``role`` (train / test) as given: question files are numbered as the
        challenge numbers them, every QA kept. ``for_training``: without the QAs and key-object
        entries prepare left out of training (``ctags_outside_image: drop_qa``)."""

        path = self.drivelm_train if role == "train" else self.drivelm_test
        data = load_drivelm(path, questions_only=role == "test")
        return drop_items(data, self.dropped.get(role, [])) if for_training else data

    def image_base_for(self, drivelm_file: Path) -> Path:
        return self.image_base or drivelm_file.parent

    def open_nuscenes(self):
        return open_nuscenes(self.dataroot, self.version, checked=self.tables_checked)

    def find_sample(self, nusc, scene: str, frame: str) -> str:
        """A key frame's sample token from its scene (name or token) and its frame (0-based
        key-frame number or sample token), as ``ask`` takes them."""
        match = [s for s in nusc.scene if scene in (s["name"], s["token"])]
        if not match:
            scenes = self.dataroot / self.version / "scene.json"
            raise InputError(f"no scene named {scene!r}", file=scenes, field="name")
        tokens, token = [], match[0]["first_sample_token"]
        while token:
            tokens.append(token)
            token = nusc.get("sample", token)["next"]
        if frame in tokens:
            return frame
        if frame.isdigit() and int(frame) < len(tokens):
            return tokens[int(frame)]
        raise InputError(
            f"frame {frame!r} is neither a sample token of the scene nor a key-frame number 0..{len(tokens) - 1}",
            field="--frame",
        )


def load_index(path: str | Path) -> DataIndex:
    path = Path(path)
    raw = read_json(path, what="prepared-data index (run the prepare stage first)")
    base = path.parent

    def resolve(value):
        return None if value is None else (base / value if not Path(value).is_absolute() else Path(value))

    splits = raw.get("splits") if isinstance(raw, dict) else None
    if not isinstance(splits, dict) or not all(
        isinstance(s, dict) and isinstance(s.get("scene_tokens"), list) for s in splits.values()
    ):
        raise InputError(
            "not a prepared-data index (splits with scene_tokens): rerun the prepare stage", file=path, field="splits"
        )
    try:
        return DataIndex(
            path=path,
            source=raw["source"],
            synthetic=raw["synthetic"],
            version=raw["version"],
            dataroot=resolve(raw["dataroot"]),
            drivelm_train=resolve(raw["drivelm"]["train"]),
            drivelm_test=resolve(raw["drivelm"]["test"]),
            image_base=resolve(raw["image_base"]),
            splits=raw["splits"],
            truth=resolve(raw.get("truth")),
            dropped=raw.get("dropped", {}).get("items", {}),
            answers=raw.get("answers", {}),
            tables_checked=raw.get("tables_checked"),
        )
    except (KeyError, TypeError) as err:
        raise InputError(f"index is missing {err}", file=path) from None
