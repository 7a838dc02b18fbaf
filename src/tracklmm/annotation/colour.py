"""Dominant colour of an object from the pixels of its projected box, and its name.

The object's pixels are its box silhouette in the chosen camera minus the silhouettes of nearer
boxes (occlusion by annotated objects), shrunk towards the centre to keep road and sky at the
box's edges out. Each pixel is named (HSV rules below) and the most frequent name wins. On real
images a box silhouette still holds some background: a gray road under a small object is the
known failure.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

COLOUR_NAMES = ("red", "orange", "yellow", "green", "blue", "purple", "white", "gray", "black")
# Hue bands in degrees for saturated pixels; unsaturated ones go by brightness.
HUES = (
    (15.0, "red"),
    (40.0, "orange"),
    (70.0, "yellow"),
    (170.0, "green"),
    (260.0, "blue"),
    (320.0, "purple"),
    (360.0, "red"),
)
BLACK_VALUE = 0.2
GRAY_SATURATION = 0.18
WHITE_VALUE = 0.8


def name_pixels(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 -> (N,) indices into COLOUR_NAMES."""
    values = rgb.astype(float) / 255.0
    high, low = values.max(1), values.min(1)
    saturation = np.where(high > 0, (high - low) / np.maximum(high, 1e-9), 0.0)
    r, g, b = values.T
    delta = np.maximum(high - low, 1e-9)
    hue = np.where(high == r, (g - b) / delta % 6, np.where(high == g, (b - r) / delta + 2, (r - g) / delta + 4)) * 60.0
    names = np.full(len(rgb), COLOUR_NAMES.index("gray"))
    saturated = saturation >= GRAY_SATURATION
    bands = np.searchsorted([edge for edge, _ in HUES], hue % 360.0, side="right")
    names[saturated] = [COLOUR_NAMES.index(HUES[min(i, len(HUES) - 1)][1]) for i in bands[saturated]]
    names[~saturated & (high >= WHITE_VALUE)] = COLOUR_NAMES.index("white")
    names[high < BLACK_VALUE] = COLOUR_NAMES.index("black")
    return names


def polygon_mask(polygon: np.ndarray, size: tuple[int, int], shrink: float = 1.0) -> np.ndarray:
    """Boolean (H, W) mask of a polygon, optionally shrunk about its centroid."""
    if shrink != 1.0:
        centre = polygon.mean(0)
        polygon = centre + (polygon - centre) * shrink
    canvas = Image.new("1", size, 0)
    ImageDraw.Draw(canvas).polygon([tuple(p) for p in polygon], fill=1)
    return np.array(canvas, dtype=bool)


def dominant_colour(
    image: np.ndarray, target: np.ndarray, occluders: list[np.ndarray], shrink: float, min_pixels: int
) -> tuple[str | None, float]:
    """Name of the most frequent colour in the target polygon's visible pixels, and its share.

    image (H, W, 3) uint8; polygons in that image's pixel coordinates, nearer occluders listed.
    Returns (None, 0.0) when fewer than min_pixels remain visible.
    """
    size = (image.shape[1], image.shape[0])
    mask = polygon_mask(target, size, shrink)
    for polygon in occluders:
        mask &= ~polygon_mask(polygon, size)
    pixels = image[mask]
    if len(pixels) < min_pixels:
        return None, 0.0
    counts = np.bincount(name_pixels(pixels), minlength=len(COLOUR_NAMES))
    best = int(counts.argmax())
    return COLOUR_NAMES[best], float(counts[best] / counts.sum())
