"""Reading and checking DriveLM-nuScenes QA files (official and synthetic, same format)."""

from __future__ import annotations

import math
from pathlib import Path

from tracklmm.data.ctag import parse_ctags
from tracklmm.data.geometry import CAMERAS
from tracklmm.errors import InputError
from tracklmm.io import read_json

QA_CATEGORIES = ("perception", "prediction", "planning", "behavior")


def resolve_image_path(
    relative: str, base: Path, root: Path, *, file: str | None = None, field: str | None = None
) -> Path:
    """DriveLM image paths are relative ("../nuscenes/samples/..."): resolve them against base and
    refuse any that lands outside root (absolute paths, '..' escapes, symlinks out)."""
    if not isinstance(relative, str) or not relative:
        raise InputError("image path must be a non-empty string", file=file, field=field)
    if "\x00" in relative:
        raise InputError("image path contains a NUL byte", file=file, field=field)
    if Path(relative).is_absolute():
        raise InputError(
            f"absolute image path {relative!r} refused: paths must be relative to the data root", file=file, field=field
        )
    resolved = (Path(base) / relative).resolve()
    if not resolved.is_relative_to(Path(root).resolve()):
        raise InputError(f"image path {relative!r} escapes the data root {root}", file=file, field=field)
    return resolved


def load_drivelm(path: str | Path, *, questions_only: bool = False) -> dict:
    """Load a DriveLM QA file and check its nesting: scenes -> key_frames -> QA / image_paths.
    ``questions_only``: the challenge's test file, whose answers are empty or absent (an absent
    answer reads as "")."""
    path = Path(path)
    data = read_json(path, what="DriveLM QA file")
    if not isinstance(data, dict) or not data:
        raise InputError("expected a non-empty object of scene tokens", file=path, field="(top level)")
    for scene, entry in data.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("key_frames"), dict):
            raise InputError("scene entry needs a 'key_frames' object", file=path, field=f"{scene}.key_frames")
        for frame, content in entry["key_frames"].items():
            check_key_frame(content, file=str(path), where=f"{scene}.key_frames.{frame}", questions_only=questions_only)
    if not any(
        items for entry in data.values() for frame in entry["key_frames"].values() for items in frame["QA"].values()
    ):
        raise InputError("the file holds no QA at all", file=path, field="(top level)")
    return data


def has_answers(data: dict) -> bool:
    """Whether a DriveLM file carries ground-truth answers (the challenge's test file does not)."""
    return any(
        qa.get("A")
        for entry in data.values()
        for frame in entry["key_frames"].values()
        for items in frame["QA"].values()
        for qa in items
    )


def drop_items(data: dict, locations: list[str]) -> dict:
    """Remove the QAs and key-object entries at ``<scene>/<frame>/<category>/<n>`` (numbered as in
    the file) or ``<scene>/<frame>/key_object_infos/<tag>``, in place; returns data."""
    by_frame: dict[tuple[str, str], list[tuple[str, str]]] = {}
    for location in locations:
        scene, frame, category, item = location.split("/", 3)
        by_frame.setdefault((scene, frame), []).append((category, item))
    for (scene, frame), items in by_frame.items():
        content = data[scene]["key_frames"][frame]
        for category, item in items:
            if category == "key_object_infos":
                content["key_object_infos"].pop(item, None)
        for category in QA_CATEGORIES:
            gone = {int(item) for c, item in items if c == category}
            if gone:
                content["QA"][category] = [qa for n, qa in enumerate(content["QA"][category]) if n not in gone]
    return data


def _check_object_info(info, *, file: str, where: str) -> None:
    """The fields the stages read (Visual_description: the test-format extraction's class words)
    and the types of the rest."""

    if not isinstance(info, dict):
        raise InputError("a key-object info must be an object", file=file, field=where)
    if not isinstance(info.get("Visual_description"), str):
        raise InputError(
            "needs a string 'Visual_description' (the test-format extraction reads it)",
            file=file,
            field=f"{where}.Visual_description",
        )
    for key, allowed in (("Category", (str,)), ("Status", (str, type(None)))):
        if key in info and not isinstance(info[key], allowed):
            raise InputError(
                f"must be {' or '.join('null' if t is type(None) else 'a string' for t in allowed)}",
                file=file,
                field=f"{where}.{key}",
            )
    box = info.get("2d_bbox")
    if box is not None and not (
        isinstance(box, list)
        and len(box) == 4
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in box)
    ):
        raise InputError("must be 4 finite numbers [x1, y1, x2, y2]", file=file, field=f"{where}.2d_bbox")


def check_key_frame(content, *, file: str, where: str, questions_only: bool = False) -> None:
    """One key frame's key_object_infos, QA lists and image_paths (all six cameras)."""
    if not isinstance(content, dict):
        raise InputError("key frame must be an object", file=file, field=where)
    infos = content.get("key_object_infos", {})
    if not isinstance(infos, dict):
        raise InputError("must be an object keyed by c-tag", file=file, field=f"{where}.key_object_infos")
    for tag, info in infos.items():
        if len(parse_ctags(tag, file=file, field=f"{where}.key_object_infos")) != 1 or not tag.startswith("<c"):
            raise InputError(f"key {tag!r} is not one c-tag", file=file, field=f"{where}.key_object_infos")
        _check_object_info(info, file=file, where=f"{where}.key_object_infos.{tag}")
    qa = content.get("QA")
    if not isinstance(qa, dict):
        raise InputError("missing 'QA' object", file=file, field=f"{where}.QA")
    for category, items in qa.items():
        if category not in QA_CATEGORIES:
            raise InputError(f"unknown QA category {category!r}", file=file, field=f"{where}.QA")
        if not isinstance(items, list):
            raise InputError("must be a list of QAs", file=file, field=f"{where}.QA.{category}")
        for n, item in enumerate(items):
            field = f"{where}.QA.{category}[{n}]"
            if questions_only and isinstance(item, dict) and item.get("A") is None:
                item["A"] = ""
            if not isinstance(item, dict) or not isinstance(item.get("Q"), str) or not isinstance(item.get("A"), str):
                wanted = "string 'Q' (and 'A' if any)" if questions_only else "string 'Q' and 'A'"
                raise InputError(f"a QA needs {wanted}", file=file, field=field)
            parse_ctags(item["Q"], file=file, field=f"{field}.Q")
            parse_ctags(item["A"], file=file, field=f"{field}.A")
    images = content.get("image_paths")
    if not isinstance(images, dict) or set(images) != set(CAMERAS):
        raise InputError(
            f"image_paths must name exactly the six cameras {list(CAMERAS)}", file=file, field=f"{where}.image_paths"
        )
    for camera, value in images.items():
        if not isinstance(value, str):
            raise InputError("image path must be a string", file=file, field=f"{where}.image_paths.{camera}")
