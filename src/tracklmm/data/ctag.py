"""DriveLM c-tags: ``<cN,CAM_NAME,u,v>`` name an object by id, camera and pixel position."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass

from tracklmm.data.geometry import CAMERAS
from tracklmm.errors import InputError

TAG_PATTERN = re.compile(r"<c(\d+),([A-Za-z_]+),(-?\d+(?:\.\d+)?),(-?\d+(?:\.\d+)?)>")
# Anything that looks like a tag, "<c" ... "," ... ">": it must parse exactly, or it is an error
# (a typo in a tag never silently drops the object it names).
CANDIDATE = re.compile(r"<c[^<>]{0,120}?,[^<>]{0,120}?>")


@dataclass(frozen=True)
class CTag:
    object_id: int
    camera: str
    u: float
    v: float

    def __str__(self) -> str:
        return f"<c{self.object_id},{self.camera},{self.u:.1f},{self.v:.1f}>"


def format_ctag(object_id: int, camera: str, u: float, v: float) -> str:
    return str(CTag(object_id, camera, round(u, 1), round(v, 1)))


def parse_ctags(
    text: str,
    *,
    file: str | None = None,
    field: str | None = None,
    image_size: tuple[int, int] | Mapping[str, tuple[int, int]] | None = None,
) -> list[CTag]:
    """All c-tags in text, in order. Unknown cameras and (if image_size is given: one size, or one
    per camera) coordinates outside the image are errors naming the file and field."""
    tags = []
    for candidate in CANDIDATE.finditer(text):
        match = TAG_PATTERN.fullmatch(candidate.group(0))
        if match is None:
            raise InputError(
                f"{candidate.group(0)!r} looks like a c-tag but does not parse (expected <cN,CAM_NAME,u,v>)",
                file=file,
                field=field,
            )
        object_id, camera, u, v = int(match.group(1)), match.group(2), float(match.group(3)), float(match.group(4))
        if camera not in CAMERAS:
            raise InputError(f"c-tag {match.group(0)} names unknown camera {camera!r}", file=file, field=field)
        size = image_size.get(camera) if isinstance(image_size, Mapping) else image_size
        if size is not None and not (0 <= u <= size[0] and 0 <= v <= size[1]):
            raise InputError(
                f"c-tag {match.group(0)} lies outside the {size[0]}x{size[1]} image", file=file, field=field
            )
        tags.append(CTag(object_id, camera, u, v))
    return tags
