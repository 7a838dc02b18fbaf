"""Camera images opened by one rule: a file that is no readable image, or one so large that
decoding it would exhaust memory, is one InputError naming it.

Pillow guards against decompression bombs with ``Image.MAX_IMAGE_PIXELS``, but the nuScenes
devkit lifts that limit for the whole process when its map code is imported (map masks are huge
PNGs). Every image a stage decodes goes through ``open_image``, which applies Pillow's own limit
whatever the process-wide setting is.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from PIL import Image

from tracklmm.errors import InputError

PIXEL_LIMIT = 89_478_485  # Pillow's default MAX_IMAGE_PIXELS (1024**3 // 4 // 3: ~0.25 GB of RGB)


@contextlib.contextmanager
def open_image(
    path: str | Path | BinaryIO, *, file: str | Path | None = None, field: str | None = None
) -> Iterator[Image.Image]:
    """The image at ``path`` (or in an open binary file), its size checked before any pixel is
    decoded; ``file`` / ``field`` name where it came from (a data file's record, a request's
    field), else the image itself is named."""
    name = str(path) if isinstance(path, (str, Path)) else "the image"
    where = {"file": file if file is not None else name, "field": field}
    try:
        image = Image.open(path)
    except (OSError, ValueError, Image.DecompressionBombError) as err:
        raise InputError(f"{name} is not a readable image ({type(err).__name__})", **where) from None
    with image:
        width, height = image.size
        if width * height > PIXEL_LIMIT:
            raise InputError(
                f"{name} is {width}x{height} pixels, more than {PIXEL_LIMIT:,} (Pillow's decompression-bomb "
                "limit): not a camera image",
                **where,
            )
        try:
            yield image
        except (OSError, ValueError, Image.DecompressionBombError) as err:  # a decode that fails part way
            raise InputError(f"{name} is not a readable image ({type(err).__name__}: {err})", **where) from None
