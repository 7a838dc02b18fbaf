"""Opening a nuScenes dataroot through the devkit, with our own up-front checks.

The devkit answers a missing table with an assertion and a missing field with a bare KeyError
deep inside indexing; we check the 13 tables first so the user gets the file and the field.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

from tracklmm.errors import InputError

TABLE_FIELDS: dict[str, tuple[str, ...]] = {
    "category": ("token", "name", "description"),
    "attribute": ("token", "name"),
    "visibility": ("token", "level"),
    "instance": ("token", "category_token", "nbr_annotations", "first_annotation_token", "last_annotation_token"),
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "ego_pose": ("token", "timestamp", "translation", "rotation"),
    "log": ("token", "logfile", "vehicle", "date_captured", "location"),
    "scene": ("token", "name", "log_token", "nbr_samples", "first_sample_token", "last_sample_token", "description"),
    "sample": ("token", "timestamp", "scene_token", "prev", "next"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "is_key_frame",
                    "filename", "fileformat", "width", "height", "prev", "next"),
    "sample_annotation": ("token", "sample_token", "instance_token", "visibility_token", "attribute_tokens",
                          "translation", "size", "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts"),
    "map": ("token", "log_tokens", "category", "filename"),
}


def check_tables(dataroot: Path, version: str) -> None:
    """Every table present, a JSON list of objects, each record carrying the devkit's fields."""
    table_dir = Path(dataroot) / version
    if not table_dir.is_dir():
        raise InputError(f"no table directory for version {version!r}", file=table_dir)
    loaded: dict[str, list[dict]] = {}
    for table, fields in TABLE_FIELDS.items():
        path = table_dir / f"{table}.json"
        if not path.is_file():
            raise InputError("nuScenes table missing", file=path)
        try:
            records = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InputError(f"not valid JSON ({err})", file=path) from None
        if not isinstance(records, list):
            raise InputError("a nuScenes table must be a JSON list of records", file=path)
        for n, record in enumerate(records):
            if not isinstance(record, dict):
                raise InputError("record is not an object", file=path, field=f"[{n}]")
            for name in fields:
                if name not in record:
                    raise InputError(f"record {record.get('token', n)} has no field {name!r}", file=path, field=name)
        loaded[table] = records
    _check_sample_chains(loaded["sample"], table_dir / "sample.json")
    _check_key_frame_sensors(loaded, table_dir / "sample_data.json")
    maps = json.loads((table_dir / "map.json").read_text(encoding="utf-8"))
    if not maps:
        raise InputError("map.json is empty; the devkit needs every log listed in some map", file=table_dir / "map.json")


def _check_sample_chains(samples: list[dict], path: Path) -> None:
    """prev / next name existing samples of the same scene and agree with each other (the devkit
    and every history walk trust them)."""
    by_token = {s["token"]: s for s in samples}
    for sample in samples:
        for key in ("prev", "next"):
            if sample[key] and sample[key] not in by_token:
                raise InputError(f"sample {sample['token']} points to an unknown {key} sample {sample[key]}", file=path, field=key)
    for sample in samples:
        for key, back in (("prev", "next"), ("next", "prev")):
            other = sample[key]
            if other and (by_token[other][back] != sample["token"] or by_token[other]["scene_token"] != sample["scene_token"]):
                raise InputError(f"broken chain: sample {sample['token']}'s {key} ({other}) does not point back", file=path,
                                 field=key)


def _check_key_frame_sensors(tables: dict[str, list[dict]], path: Path) -> None:
    """Every key sample has a key-frame record for each camera and LIDAR_TOP the dataset has."""
    from tracklmm.data.geometry import CAMERAS

    channel_of = {s["token"]: s["channel"] for s in tables["sensor"]}
    sensor_of = {c["token"]: channel_of.get(c["sensor_token"]) for c in tables["calibrated_sensor"]}
    required = {*CAMERAS, "LIDAR_TOP"} & set(channel_of.values())
    have: dict[str, set[str]] = {s["token"]: set() for s in tables["sample"]}
    for record in tables["sample_data"]:
        if record["is_key_frame"] and record["sample_token"] in have:
            have[record["sample_token"]].add(sensor_of.get(record["calibrated_sensor_token"]))
    for token, channels in have.items():
        missing = sorted(required - channels)
        if missing:
            raise InputError(f"key sample {token} has no key-frame data for {', '.join(missing)}", file=path, field=missing[0])


def open_nuscenes(dataroot: str | Path, version: str):
    """Checked devkit handle; its chatter goes nowhere, its failures become one InputError."""
    from nuscenes.nuscenes import NuScenes

    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        raise InputError("nuScenes dataroot does not exist", file=dataroot)
    check_tables(dataroot, version)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (AssertionError, KeyError, FileNotFoundError, ValueError, TypeError) as err:
        raise InputError(f"the nuScenes devkit cannot index this dataroot ({type(err).__name__}: {err})",
                         file=dataroot / version) from None
