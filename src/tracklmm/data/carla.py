"""DriveLM-CARLA QA files behind the DriveLM-nuScenes interface.

Its generator writes one JSON per key frame at ``<root>/<Town>/<Scenario>/<route>/<frame>.json``
(e.g. Town12/Accident/1044_0/0042.json) with the front camera only. We read them into the
nuScenes-DriveLM shape, one "scene" per route (``Town12/Accident/1044_0``) and its frames as key
frames, so extraction, LLaMA conversion and evaluation run unchanged. The paper trains on Town12
and tests on Town13 (``split_by_town``).
"""

from __future__ import annotations

from pathlib import Path

from tracklmm.data.drivelm import check_key_frame
from tracklmm.errors import InputError
from tracklmm.io import read_json


def load_carla(root: str | Path) -> dict:
    root = Path(root)
    if not root.is_dir():
        raise InputError("DriveLM-CARLA root does not exist", file=root)
    data: dict = {}
    for path in sorted(root.glob("*/*/*/*.json")):
        town, scenario, route = path.relative_to(root).parts[:3]
        content = read_json(path, what="DriveLM-CARLA key frame")
        check_key_frame(content, file=str(path), where="(key frame)", front_camera_only=True)
        scene = f"{town}/{scenario}/{route}"
        data.setdefault(scene, {"scene_description": "", "key_frames": {}})["key_frames"][path.stem] = content
    if not data:
        raise InputError("no key-frame files <Town>/<Scenario>/<route>/<frame>.json found", file=root)
    return data


def split_by_town(data: dict, towns: list[str]) -> dict:
    return {scene: entry for scene, entry in data.items() if scene.split("/")[0] in towns}
