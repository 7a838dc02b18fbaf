"""The prepare stage: make (synthetic) or check (real) the data, then write one index.

Both paths end in the same ``index.json``, so later stages never ask where the data came from:
dataroot and version for the devkit, the DriveLM files, and the train / val / test scenes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from tracklmm.config import Prepare
from tracklmm.data.ctag import parse_ctags
from tracklmm.data.drivelm import QA_CATEGORIES, has_answers, load_drivelm, resolve_image_path
from tracklmm.data.drivelm_format import check_test_format
from tracklmm.data.geometry import CAMERAS
from tracklmm.data.nuscenes_db import open_nuscenes, tables_fingerprint
from tracklmm.errors import InputError
from tracklmm.images import open_image
from tracklmm.io import write_json
from tracklmm.layout import INDEX_NAME, open_outputs
from tracklmm.synthetic.world import SPLIT_NAMES, generate_world


def _relative_to(path: Path, base: Path) -> str:
    """Paths inside the output directory are stored relative to it, so the output can move."""
    path, base = Path(os.path.abspath(path)), Path(os.path.abspath(base))
    return str(path.relative_to(base)) if path.is_relative_to(base) else str(path)


def build_index(
    *,
    source: str,
    out_dir: Path,
    dataroot: Path,
    version: str,
    drivelm_train: Path,
    drivelm_test: Path | None,
    image_base: Path | None,
    split_scenes: dict[str, list[str]] | None,
    devkit_splits: dict[str, str] | None,
    val_scenes: list[str],
    check_images: bool,
    ctags_outside_image: str = "error",
) -> dict:
    """Validate the dataroot and DriveLM files together and describe them for later stages.

    Synthetic worlds give their splits by scene name (``split_scenes``); real data derives them
    from the DriveLM files: train = DriveLM train scenes minus ``val_scenes``, test = the test file.
    """
    nusc = open_nuscenes(dataroot, version)
    by_name = {scene["name"]: scene for scene in nusc.scene}
    by_token = {scene["token"]: scene for scene in nusc.scene}
    files = {"train": drivelm_train, "test": drivelm_test}
    # The challenge's test file has questions only (answers empty or absent).
    drivelm = {
        role: load_drivelm(path, questions_only=role == "test") for role, path in files.items() if path is not None
    }
    dropped: dict[str, list[str]] = {}
    for role, data in drivelm.items():
        dropped[role] = _check_drivelm_against_nuscenes(
            nusc, data, files[role], image_base or files[role].parent, dataroot, check_images, ctags_outside_image
        )
    if "test" in drivelm:
        shared = sorted(set(drivelm["train"]) & set(drivelm["test"]))
        if shared:
            raise InputError(
                f"{len(shared)} scene(s) are in both the train and the test file (e.g. {shared[0]}): "
                "prepare.nuscenes.drivelm_train and drivelm_test must not share scenes",
                file=drivelm_test,
                field=shared[0],
            )
        # the challenge's own file: refused now, not when evaluation starts after all the training
        check_test_format(drivelm["test"], file=drivelm_test)

    if split_scenes is None:
        held_out = set()
        for name_or_token in val_scenes:
            scene = by_name.get(name_or_token) or by_token.get(name_or_token)
            if scene is None:
                raise InputError(
                    f"held-out scene {name_or_token!r} is not in the nuScenes dataroot",
                    field="prepare.nuscenes.val_scenes",
                )
            if scene["token"] not in drivelm["train"]:
                raise InputError(
                    f"held-out scene {name_or_token!r} is not a scene of the DriveLM train file {drivelm_train}",
                    field="prepare.nuscenes.val_scenes",
                )
            held_out.add(scene["name"])
        train_names = [by_token[token]["name"] for token in drivelm["train"]]
        split_scenes = {
            "train": [n for n in train_names if n not in held_out],
            "val": [n for n in train_names if n in held_out],
            "test": [by_token[token]["name"] for token in drivelm.get("test", {})],
        }
    splits = {}
    for split, names in split_scenes.items():
        missing = [n for n in names if n not in by_name]
        if missing:
            raise InputError(
                f"split {split!r} names scenes not in the dataroot: {missing[:3]}", file=dataroot / version
            )
        tokens = [by_name[n]["token"] for n in names]
        splits[split] = {
            "scenes": names,
            "scene_tokens": tokens,
            "samples": sum(by_name[n]["nbr_samples"] for n in names),
            "devkit_split": (devkit_splits or {}).get(split),
        }
    if not splits.get("train", {}).get("scenes"):
        raise InputError("the train split is empty", field="splits.train")

    if check_images:
        _check_camera_files(nusc, dataroot, [t for s in splits.values() for t in s["scene_tokens"]])
    return {
        "source": source,
        "synthetic": source == "synthetic",
        "version": version,
        "dataroot": _relative_to(dataroot, out_dir),
        "drivelm": {role: _relative_to(path, out_dir) if path else None for role, path in files.items()},
        "image_base": _relative_to(image_base, out_dir) if image_base else None,
        "splits": splits,
        "counts": {
            "scenes": len(nusc.scene),
            "samples": len(nusc.sample),
            "sample_annotations": len(nusc.sample_annotation),
            "drivelm_frames": {role: sum(len(s["key_frames"]) for s in d.values()) for role, d in drivelm.items()},
        },
        "answers": {role: has_answers(data) for role, data in drivelm.items()},
        "tables_checked": tables_fingerprint(dataroot, version),
        # QAs (and key-object entries) a c-tag outside its image put out, under ctags_outside_image: drop_qa
        "dropped": {
            "ctags_outside_image": ctags_outside_image,
            "items": {role: items for role, items in dropped.items() if items},
            "count": sum(len(items) for items in dropped.values()),
        },
    }


def _check_drivelm_against_nuscenes(
    nusc, data: dict, file: Path, base: Path, root: Path, check_images: bool, ctags_outside_image: str
) -> list[str]:
    """Every scene / key frame known to nuScenes, every image resolvable, every c-tag inside its
    image; a c-tag outside is an error, or (``drop_qa``) its QA or key-object entry is dropped
    downstream: returns their locations (``<scene>/<frame>/<category>/<n>`` or ``.../key_object_infos/<tag>``)."""
    sample_ids = {s["token"]: s for s in nusc.sample}
    scene_ids = {s["token"] for s in nusc.scene}
    dropped = []
    for scene, entry in data.items():
        if scene not in scene_ids:
            raise InputError("scene token not in the nuScenes dataroot", file=file, field=scene)
        for frame, content in entry["key_frames"].items():
            where = f"{scene}.key_frames.{frame}"
            sample = sample_ids.get(frame)
            if sample is None or sample["scene_token"] != scene:
                raise InputError("key-frame token is not a sample of this scene", file=file, field=where)
            sizes = {}
            for camera in CAMERAS:
                sd = nusc.get("sample_data", sample["data"][camera])
                sizes[camera] = (sd["width"], sd["height"])
                path = resolve_image_path(
                    content["image_paths"][camera], base, root, file=str(file), field=f"{where}.image_paths.{camera}"
                )
                if check_images:
                    _check_image(path, sizes[camera], file=file, field=f"{where}.image_paths.{camera}")
            texts = [
                (tag, f"{where}.key_object_infos", f"{scene}/{frame}/key_object_infos/{tag}")
                for tag in content.get("key_object_infos", {})
            ]
            for category in QA_CATEGORIES:
                for n, item in enumerate(content["QA"].get(category, [])):
                    texts += [
                        (item["Q"] + " " + item["A"], f"{where}.QA.{category}[{n}]", f"{scene}/{frame}/{category}/{n}")
                    ]
            for text, field, location in texts:
                for tag in parse_ctags(text, file=str(file), field=field):
                    try:
                        parse_ctags(str(tag), file=str(file), field=field, image_size=sizes[tag.camera])
                    except InputError:
                        if ctags_outside_image != "drop_qa":
                            raise
                        dropped.append(location)
                        break
    return dropped


def _check_image(path: Path, size: tuple[int, int], *, file: Path, field: str) -> None:
    """The file exists, decodes as an image (header only) and has the size its sample_data states."""

    if not path.is_file():
        raise InputError(f"image {path} does not exist", file=file, field=field)
    with open_image(path, file=file, field=field) as image:
        found = image.size
    if found != tuple(size):
        raise InputError(
            f"{path} has image size {found[0]}x{found[1]}, its sample_data says {size[0]}x{size[1]}",
            file=file,
            field=field,
        )


def _check_camera_files(nusc, dataroot: Path, scene_tokens: list[str]) -> None:
    wanted = set(scene_tokens)
    for sd in nusc.sample_data:
        if sd["sensor_modality"] != "camera" or not sd["is_key_frame"]:
            continue
        if (
            nusc.get("sample", sd["sample_token"])["scene_token"] in wanted
            and not (dataroot / sd["filename"]).is_file()
        ):
            raise InputError(
                f"camera image {sd['filename']} does not exist",
                file=dataroot,
                field=f"sample_data {sd['token']}.filename",
            )


def run_prepare(prepare: Prepare, seed: int, *, no_images: bool = False, progress: bool = True) -> dict:
    """Write ``<out_dir>/index.json`` (and, for the synthetic source, the world itself) as the
    stage's owned output: the previous one is replaced only if this stage wrote it."""
    cfg = prepare
    if cfg.source == "synthetic":
        world = cfg.synthetic.model_copy(update={"write_images": False}) if no_images else cfg.synthetic
        with open_outputs("prepare", prepare) as outs:
            staged = outs["out_dir"]
            generate_world(world, seed, staged, progress=progress)
            names = _synthetic_split_names(staged / "nuscenes" / world.version / "splits.json", SPLIT_NAMES)
            index = build_index(
                source="synthetic",
                out_dir=staged,
                dataroot=staged / "nuscenes",
                version=world.version,
                drivelm_train=staged / "drivelm" / "drivelm_nus.json",
                drivelm_test=None,
                image_base=None,
                split_scenes=names,
                devkit_splits=SPLIT_NAMES,
                val_scenes=[],
                check_images=world.write_images,
            )
            index["truth"] = "truth.json"
            write_json(staged / INDEX_NAME, index, indent=1)
        return index

    real = cfg.nuscenes
    root = Path(real.dataroot)
    if not root.is_dir():
        raise InputError(f"dataroot {root} does not exist", file="params", field="prepare.nuscenes.dataroot")
    index = build_index(
        source="nuscenes",
        out_dir=Path(cfg.out_dir),
        dataroot=root,
        version=real.version,
        drivelm_train=Path(real.drivelm_train),
        drivelm_test=Path(real.drivelm_test) if real.drivelm_test else None,
        image_base=Path(real.image_base) if real.image_base else None,
        split_scenes=None,
        devkit_splits=None,
        val_scenes=real.val_scenes,
        check_images=real.check_images,
        ctags_outside_image=real.ctags_outside_image,
    )
    index["truth"] = None
    with open_outputs("prepare", prepare) as outs:
        write_json(outs["out_dir"] / INDEX_NAME, index, indent=1)
    return index


def _synthetic_split_names(splits_file: Path, split_names: dict[str, str]) -> dict[str, list[str]]:
    on_disk = json.loads(splits_file.read_text(encoding="utf-8"))
    return {split: on_disk[name] for split, name in split_names.items() if on_disk.get(name)}
