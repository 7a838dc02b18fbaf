"""Opening a nuScenes dataroot through the devkit, with our own checks first.

The devkit answers a missing table with an assertion, a missing field or a dangling token with
a bare KeyError deep inside indexing, and NaNs or broken chains not at all. ``check_tables``
checks the 13 tables by one schema before the devkit sees them: every record's fields with their
types, tokens unique, references resolving, finite numbers, unit quaternions (a drift up to
``QUATERNION_TOLERANCE`` is what the devkit's own normalisation absorbs; zeros and larger
errors are refused), timestamps increasing along every prev / next chain, the sensors the stages
read at every key sample. Each problem is one InputError naming the table, the record and the field.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import math
import os
from pathlib import Path

from tracklmm.data.geometry import CAMERAS
from tracklmm.errors import InputError
from tracklmm.io import read_json

QUATERNION_TOLERANCE = 1e-3
MODALITIES = ("camera", "lidar", "radar")
# Plausibility of the ego's motion, far beyond what a road car does (nuScenes' ego stays below
# ~20 m/s and ~5 m/s^2): a pose that breaks these is a corrupt record, not a fast drive.
MAX_EGO_SPEED = 70.0  # m/s (252 km/h), between consecutive records of one sensor
MAX_EGO_ACCELERATION = 20.0  # m/s^2 (2 g), between consecutive key samples of a scene

# Field kinds: "token" (the record's own, unique), "ref:<table>" (a token of that table),
# "ref?:<table>" (or "" where a chain ends), "refs:<table>" (a list of them), "str", "count"
# (an integer >= 0), "time" (integer microseconds > 0), "bool", "vec3", "size3" (> 0),
# "quat", "intrinsic" (3 x 3, or [] for a sensor that is no camera: a camera's is a pinhole matrix,
# focal lengths and principal point > 0, last row 0 0 1), "path" (inside the dataroot).
SCHEMA: dict[str, dict[str, str]] = {
    "category": {"token": "token", "name": "str", "description": "str"},
    "attribute": {"token": "token", "name": "str"},
    "visibility": {"token": "token", "level": "str"},
    "instance": {
        "token": "token",
        "category_token": "ref:category",
        "nbr_annotations": "count",
        "first_annotation_token": "ref:sample_annotation",
        "last_annotation_token": "ref:sample_annotation",
    },
    "sensor": {"token": "token", "channel": "str", "modality": "str"},
    "calibrated_sensor": {
        "token": "token",
        "sensor_token": "ref:sensor",
        "translation": "vec3",
        "rotation": "quat",
        "camera_intrinsic": "intrinsic",
    },
    "ego_pose": {"token": "token", "timestamp": "time", "translation": "vec3", "rotation": "quat"},
    "log": {"token": "token", "logfile": "str", "vehicle": "str", "date_captured": "str", "location": "str"},
    "scene": {
        "token": "token",
        "name": "str",
        "log_token": "ref:log",
        "nbr_samples": "count",
        "first_sample_token": "ref:sample",
        "last_sample_token": "ref:sample",
        "description": "str",
    },
    "sample": {
        "token": "token",
        "timestamp": "time",
        "scene_token": "ref:scene",
        "prev": "ref?:sample",
        "next": "ref?:sample",
    },
    "sample_data": {
        "token": "token",
        "sample_token": "ref:sample",
        "ego_pose_token": "ref:ego_pose",
        "calibrated_sensor_token": "ref:calibrated_sensor",
        "timestamp": "time",
        "is_key_frame": "bool",
        "filename": "path",
        "fileformat": "str",
        "width": "count",
        "height": "count",
        "prev": "ref?:sample_data",
        "next": "ref?:sample_data",
    },
    "sample_annotation": {
        "token": "token",
        "sample_token": "ref:sample",
        "instance_token": "ref:instance",
        "visibility_token": "ref:visibility",
        "attribute_tokens": "refs:attribute",
        "translation": "vec3",
        "size": "size3",
        "rotation": "quat",
        "prev": "ref?:sample_annotation",
        "next": "ref?:sample_annotation",
        "num_lidar_pts": "count",
        "num_radar_pts": "count",
    },
    "map": {"token": "token", "log_tokens": "refs:log", "category": "str", "filename": "path"},
}
TABLE_FIELDS = {table: tuple(fields) for table, fields in SCHEMA.items()}


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _value_problem(kind: str, value) -> str | None:
    """What is wrong with ``value`` as a field of ``kind`` (references are checked later)."""
    base, _, _ = kind.partition(":")
    if base in ("token", "str", "ref", "ref?", "path"):
        if not isinstance(value, str):
            return f"must be a string (got {type(value).__name__})"
        if base in ("token", "ref") and not value:
            return "must not be empty"
        if "\x00" in value:
            return "contains a NUL byte"
        if base == "path" and (not value or os.path.isabs(value) or ".." in Path(value).parts):
            return f"{value!r} must be a path inside the dataroot"
        return None
    if base == "refs":
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            return "must be a list of tokens"
        return None
    if base in ("count", "time"):
        if isinstance(value, bool) or not isinstance(value, int):
            return f"must be a whole number (got {value!r})"
        if value < 0 or (base == "time" and value == 0):
            return f"{value} must be {'> 0 (microseconds)' if base == 'time' else '>= 0'}"
        return None
    if base == "bool":
        return None if isinstance(value, bool) else f"must be true or false (got {value!r})"
    if base in ("vec3", "size3", "quat"):
        length = 4 if base == "quat" else 3
        if not isinstance(value, list) or len(value) != length:
            return f"must be a list of {length} numbers"
        if not all(_number(v) for v in value):
            return f"not all finite numbers: {value}"
        if base == "size3" and min(value) <= 0:
            return f"sizes must be > 0: {value}"
        if base == "quat":
            norm = math.sqrt(sum(v * v for v in value))
            if abs(norm - 1) > QUATERNION_TOLERANCE:
                return f"not a unit quaternion (norm {norm:.6g}; tolerance {QUATERNION_TOLERANCE})"
        return None
    if base == "intrinsic":
        if value == []:
            return None
        if not (
            isinstance(value, list)
            and len(value) == 3
            and all(isinstance(r, list) and len(r) == 3 for r in value)
            and all(_number(v) for r in value for v in r)
        ):
            return "must be a 3 x 3 matrix of finite numbers (or [] for a sensor that is no camera)"
        return None
    raise ValueError(kind)


def _where(record: dict, n: int, field: str) -> str:
    token = record.get("token")
    return f"{token if isinstance(token, str) and token else f'[{n}]'}.{field}"


def check_tables(dataroot: Path, version: str) -> dict[str, list[dict]]:
    """The 13 tables, checked by SCHEMA; returns them as loaded."""
    table_dir = Path(dataroot) / version
    if not table_dir.is_dir():
        raise InputError(f"no table directory for version {version!r}", file=table_dir)
    tables: dict[str, list[dict]] = {}
    tokens: dict[str, dict[str, dict]] = {}
    for table, fields in SCHEMA.items():
        path = table_dir / f"{table}.json"
        if not path.is_file():
            raise InputError("nuScenes table missing", file=path)
        records = read_json(path, what="nuScenes table")
        if not isinstance(records, list):
            raise InputError("a nuScenes table must be a JSON list of records", file=path)
        by_token: dict[str, dict] = {}
        for n, record in enumerate(records):
            if not isinstance(record, dict):
                raise InputError("record is not an object", file=path, field=f"[{n}]")
            for name, kind in fields.items():
                if name not in record:
                    raise InputError(
                        f"record {record.get('token', n)} has no field {name!r}",
                        file=path,
                        field=_where(record, n, name),
                    )
                problem = _value_problem(kind, record[name])
                if problem:
                    raise InputError(problem, file=path, field=_where(record, n, name))
            if record["token"] in by_token:
                raise InputError("token used by two records of the table", file=path, field=_where(record, n, "token"))
            by_token[record["token"]] = record
        tables[table], tokens[table] = records, by_token
    for table, fields in SCHEMA.items():
        path = table_dir / f"{table}.json"
        for n, record in enumerate(tables[table]):
            for name, kind in fields.items():
                base, _, target = kind.partition(":")
                if base not in ("ref", "ref?", "refs"):
                    continue
                values = record[name] if base == "refs" else [record[name]]
                for value in values:
                    if value and value not in tokens[target]:
                        raise InputError(
                            f"refers to {value!r}, which is no record of {target}.json",
                            file=path,
                            field=_where(record, n, name),
                        )
    _check_semantics(tables, tokens, table_dir)
    return tables


def _check_semantics(tables: dict[str, list[dict]], tokens: dict[str, dict[str, dict]], table_dir: Path) -> None:
    path = {table: table_dir / f"{table}.json" for table in tables}
    for n, sensor in enumerate(tables["sensor"]):
        if sensor["modality"] not in MODALITIES:
            raise InputError(
                f"modality {sensor['modality']!r} is none of {MODALITIES}",
                file=path["sensor"],
                field=_where(sensor, n, "modality"),
            )
    modality = {s["token"]: s["modality"] for s in tables["sensor"]}
    for n, calibration in enumerate(tables["calibrated_sensor"]):
        camera = modality[calibration["sensor_token"]] == "camera"
        intrinsic = calibration["camera_intrinsic"]
        if camera == (intrinsic == []):
            raise InputError(
                "a camera needs its 3 x 3 intrinsic, any other sensor []",
                file=path["calibrated_sensor"],
                field=_where(calibration, n, "camera_intrinsic"),
            )
        if camera and not (
            intrinsic[0][0] > 0
            and intrinsic[1][1] > 0
            and intrinsic[0][2] > 0
            and intrinsic[1][2] > 0
            and intrinsic[1][0] == 0
            and intrinsic[2] == [0, 0, 1]
        ):
            raise InputError(
                f"not a camera matrix {intrinsic}: focal lengths fx, fy and principal point cx, cy must be "
                "> 0 and the last row 0 0 1 (a negated or degenerate matrix mirrors or breaks every projection)",
                file=path["calibrated_sensor"],
                field=_where(calibration, n, "camera_intrinsic"),
            )
    sample_time = {s["token"]: s["timestamp"] for s in tables["sample"]}
    channel_of = {c["token"]: c["sensor_token"] for c in tables["calibrated_sensor"]}
    _check_chain(tables["sample"], tokens["sample"], path["sample"], group="scene_token", time=lambda r: r["timestamp"])
    _check_chain(
        tables["sample_data"],
        tokens["sample_data"],
        path["sample_data"],
        group=lambda r: channel_of[r["calibrated_sensor_token"]],
        time=lambda r: r["timestamp"],
    )
    _check_chain(
        tables["sample_annotation"],
        tokens["sample_annotation"],
        path["sample_annotation"],
        group="instance_token",
        time=lambda r: sample_time[r["sample_token"]],
    )
    for n, scene in enumerate(tables["scene"]):
        for key in ("first_sample_token", "last_sample_token"):
            if tokens["sample"][scene[key]]["scene_token"] != scene["token"]:
                raise InputError("names a sample of another scene", file=path["scene"], field=_where(scene, n, key))
    for n, instance in enumerate(tables["instance"]):
        for key in ("first_annotation_token", "last_annotation_token"):
            if tokens["sample_annotation"][instance[key]]["instance_token"] != instance["token"]:
                raise InputError(
                    "names an annotation of another instance", file=path["instance"], field=_where(instance, n, key)
                )
    if not tables["map"]:
        raise InputError("map.json is empty; the devkit needs every log listed in some map", file=path["map"])
    for n, record in enumerate(tables["map"]):
        if not (table_dir.parent / record["filename"]).is_file():
            raise InputError(
                f"map file {record['filename']} does not exist", file=path["map"], field=_where(record, n, "filename")
            )
    mapped = {log for record in tables["map"] for log in record["log_tokens"]}
    for n, log in enumerate(tables["log"]):
        if log["token"] not in mapped:
            raise InputError(
                "this log is in no map's log_tokens (the devkit needs it there)",
                file=path["log"],
                field=_where(log, n, "token"),
            )
    _check_key_frame_sensors(tables, path["sample_data"])
    _check_ego_motion(tables, tokens, path["ego_pose"])


def _check_ego_motion(tables: dict[str, list[dict]], tokens: dict[str, dict[str, dict]], path: Path) -> None:
    """The ego moves like a car: speed between consecutive records of every sensor within
    MAX_EGO_SPEED, acceleration between consecutive key samples of every scene within
    MAX_EGO_ACCELERATION (a pose moved by a corrupt record would otherwise turn into absurd speeds
    in every question about the ego)."""
    poses = tokens["ego_pose"]
    data = tokens["sample_data"]

    def refuse(token: str, message: str) -> None:
        raise InputError(message, file=path, field=f"{token}.translation")

    def velocity(earlier: dict, later: dict) -> tuple[float, float, float]:
        dt = (later["timestamp"] - earlier["timestamp"]) / 1e6
        if dt <= 0:
            refuse(later["token"], f"timestamp {later['timestamp']} is not after the previous pose's")
        a, b = earlier["translation"], later["translation"]
        return (b[0] - a[0]) / dt, (b[1] - a[1]) / dt, dt

    for record in tables["sample_data"]:
        if record["prev"]:
            earlier, later = poses[data[record["prev"]]["ego_pose_token"]], poses[record["ego_pose_token"]]
            vx, vy, dt = velocity(earlier, later) if earlier is not later else (0.0, 0.0, 1.0)
            speed = math.hypot(vx, vy)
            if speed > MAX_EGO_SPEED:
                refuse(
                    later["token"],
                    f"the ego moves {speed * dt:.1f} m in {dt:.3f} s from the previous pose of its sensor "
                    f"({speed:.1f} m/s, beyond {MAX_EGO_SPEED:g} m/s)",
                )
    key_pose: dict[str, dict] = {}
    for record in tables["sample_data"]:
        if record["is_key_frame"] and record["sample_token"] not in key_pose:
            key_pose[record["sample_token"]] = poses[record["ego_pose_token"]]
    samples = tokens["sample"]
    for sample in tables["sample"]:
        middle = samples.get(sample["prev"])
        first = samples.get(middle["prev"]) if middle else None
        if first is None or not all(s["token"] in key_pose for s in (first, middle, sample)):
            continue
        before, after = (
            velocity(key_pose[first["token"]], key_pose[middle["token"]]),
            velocity(key_pose[middle["token"]], key_pose[sample["token"]]),
        )
        dt = (before[2] + after[2]) / 2
        acceleration = math.hypot(after[0] - before[0], after[1] - before[1]) / dt
        if acceleration > MAX_EGO_ACCELERATION:
            refuse(
                key_pose[sample["token"]]["token"],
                f"the ego's speed changes by {acceleration * dt:.1f} m/s in {dt:.2f} s between key samples "
                f"({acceleration:.1f} m/s^2, beyond {MAX_EGO_ACCELERATION:g} m/s^2)",
            )


def _check_chain(records: list[dict], by_token: dict[str, dict], path: Path, *, group, time) -> None:
    """prev / next agree with each other, stay within one scene / channel / instance, and time
    strictly increases along them (every history walk of the stages trusts this)."""
    key_of = (lambda r: r[group]) if isinstance(group, str) else group
    for n, record in enumerate(records):
        for key, back in (("prev", "next"), ("next", "prev")):
            other = record[key]
            if not other:
                continue
            target = by_token[other]
            if target[back] != record["token"] or key_of(target) != key_of(record):
                raise InputError(
                    f"broken chain: {key} {other} does not point back (or leaves its sequence)",
                    file=path,
                    field=_where(record, n, key),
                )
            earlier, later = (target, record) if key == "prev" else (record, target)
            if time(earlier) >= time(later):
                raise InputError(
                    f"timestamps must increase along the chain ({time(earlier)} then {time(later)})",
                    file=path,
                    field=_where(record, n, key),
                )


def _check_key_frame_sensors(tables: dict[str, list[dict]], path: Path) -> None:
    """Every key sample has a key-frame record for each camera and LIDAR_TOP the dataset has."""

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
            raise InputError(
                f"key sample {token} has no key-frame data for {', '.join(missing)}", file=path, field=missing[0]
            )


def tables_fingerprint(dataroot: Path, version: str) -> list:
    """Each table's content hash (seconds for trainval, where checking it takes a minute): a
    later stage re-checks the tables only if they changed since prepare checked them."""

    out = []
    for table in SCHEMA:
        path = Path(dataroot) / version / f"{table}.json"
        out.append([table, hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None])
    return out


def open_nuscenes(dataroot: str | Path, version: str, *, checked: list | None = None):
    """Checked devkit handle; its chatter goes nowhere, its failures become one InputError.
    ``checked``: the fingerprint prepare recorded after checking these tables (skips the check
    while the tables are unchanged)."""
    # the devkit (matplotlib, cv2: ~1.5 s) only where its tables or evaluations are used
    from nuscenes.nuscenes import NuScenes

    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        raise InputError("nuScenes dataroot does not exist", file=dataroot)
    if checked is None or checked != tables_fingerprint(dataroot, version):
        check_tables(dataroot, version)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (AssertionError, KeyError, FileNotFoundError, ValueError, TypeError) as err:
        raise InputError(
            f"the nuScenes devkit cannot index this dataroot ({type(err).__name__}: {err})", file=dataroot / version
        ) from None
