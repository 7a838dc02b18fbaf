"""Camera images and lidar sweeps rendered from the simulated 3-D world.

Images: a sky / ground background and every object painted as the flat-coloured silhouette of
its 3-D box, farthest first so nearer objects occlude (painter's algorithm). The same
silhouettes, drawn as object ids into a small buffer, give each object's visible fraction: the
nuScenes visibility level, and the ground truth for colour extraction.

Lidar: ground returns plus points inside each object's box, denser when near; the count inside
a box is that annotation's num_lidar_pts. Lidar occlusion is not modelled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from tracklmm.data.geometry import (
    RIG,
    Pose,
    box_corners,
    camera_rotation,
    image_polygon,
    intrinsic,
    matmul,
    polygon_area,
    project_box_silhouette,
)
from tracklmm.synthetic.scenarios import GROUND_RGB, SKY_RGB

VISIBILITY_BUFFER_WIDTH = 200  # id-buffer width for visibility; independent of the image size
LIDAR_RANGE = 70.0


@dataclass(frozen=True)
class Camera:
    channel: str
    pose: Pose  # camera -> ego
    K: np.ndarray
    width: int
    height: int


def camera_rig(width: int, height: int) -> list[Camera]:
    return [
        Camera(
            spec.channel,
            Pose.from_quaternion(camera_rotation(spec), spec.translation),
            intrinsic(spec, width, height),
            width,
            height,
        )
        for spec in RIG
    ]


@dataclass
class Projection:
    """One object seen by one camera (image pixel coordinates of the camera's own image size)."""

    polygon: np.ndarray  # silhouette clipped to the image, (M, 2)
    center_uv: np.ndarray | None  # projected 3-D centre, None if behind the camera
    depth: float
    visible_px: float  # visible area, full-image pixels (estimated from the id buffer)
    area_px: float  # unoccluded area inside the image

    @property
    def bbox(self) -> list[float]:
        lo, hi = self.polygon.min(0), self.polygon.max(0)
        return [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])]


def _background(width: int, height: int) -> np.ndarray:
    image = np.empty((height, width, 3), dtype=np.uint8)
    horizon = height // 2  # level cameras: the horizon passes through the principal point
    rows = np.linspace(0.0, 1.0, horizon)[:, None]
    image[:horizon] = (np.array(SKY_RGB) * (0.85 + 0.15 * rows)).astype(np.uint8)[:, None, :]
    image[horizon:] = GROUND_RGB
    return image


class FrameRenderer:
    """Projects and paints the boxes of one key frame into the six cameras."""

    def __init__(self, width: int, height: int):
        self.cameras = camera_rig(width, height)
        self.width, self.height = width, height
        self.background = Image.fromarray(_background(width, height))  # copied per image: a memcpy
        self.buffer_scale = VISIBILITY_BUFFER_WIDTH / width
        self.buffer_size = (VISIBILITY_BUFFER_WIDTH, max(1, round(height * self.buffer_scale)))

    def render(
        self,
        ego: Pose,
        centers: np.ndarray,
        sizes: np.ndarray,
        yaws: np.ndarray,
        colours: list[tuple[int, int, int]],
        draw_images: bool,
    ) -> tuple[list[dict[int, Projection]], list[Image.Image | None]]:
        """Returns, per camera, {object index: Projection} and the image (None if not drawn)."""
        corners_ego = ego.inverse_apply(box_corners(centers, sizes, yaws).reshape(-1, 3)).reshape(-1, 8, 3)
        centers_ego = ego.inverse_apply(centers)
        projections, images = [], []
        for cam in self.cameras:
            corners_cam = cam.pose.inverse_apply(corners_ego.reshape(-1, 3)).reshape(-1, 8, 3)
            centers_cam = cam.pose.inverse_apply(centers_ego)
            seen: dict[int, Projection] = {}
            for i in range(len(centers)):
                silhouette = project_box_silhouette(corners_cam[i], cam.K)
                if silhouette is None:
                    continue
                polygon = image_polygon(silhouette, cam.width, cam.height)
                area = polygon_area(polygon)
                if area <= 0.0:
                    continue
                center = None
                if centers_cam[i, 2] > 0.1:
                    uvw = matmul(centers_cam[i], cam.K.T)
                    center = uvw[:2] / uvw[2]
                seen[i] = Projection(polygon, center, float(np.linalg.norm(centers_cam[i])), 0.0, area)
            order = sorted(seen, key=lambda i: -seen[i].depth)
            self._count_visible(seen, order)
            images.append(self._paint(seen, order, colours) if draw_images else None)
            projections.append(seen)
        return projections, images

    def _count_visible(self, seen: dict[int, Projection], order: list[int]) -> None:
        ids = Image.new("I", self.buffer_size, 0)
        draw = ImageDraw.Draw(ids)
        for i in order:
            draw.polygon([tuple(p) for p in seen[i].polygon * self.buffer_scale], fill=i + 1)
        counts = np.bincount(np.asarray(ids).ravel(), minlength=max(order, default=0) + 2)
        for i in order:
            visible = counts[i + 1] / self.buffer_scale**2
            seen[i].visible_px = float(min(visible, seen[i].area_px))

    def _paint(self, seen: dict[int, Projection], order: list[int], colours) -> Image.Image:
        image = self.background.copy()
        draw = ImageDraw.Draw(image)
        for i in order:
            rgb = colours[i]
            edge = tuple(int(c * 0.6) for c in rgb)
            draw.polygon([tuple(p) for p in seen[i].polygon], fill=rgb, outline=edge)
        return image


def visibility_token(visible_px: float, area_px: float) -> str:
    """nuScenes visibility levels: "1" 0-40 %, "2" 40-60 %, "3" 60-80 %, "4" 80-100 % visible."""
    if area_px <= 0.0:
        return "1"
    fraction = visible_px / area_px
    return "4" if fraction >= 0.8 else "3" if fraction >= 0.6 else "2" if fraction >= 0.4 else "1"


def lidar_points(
    sensor_global: Pose,
    centers: np.ndarray,
    sizes: np.ndarray,
    yaws: np.ndarray,
    rng: np.random.Generator,
    n_ground: int = 600,
) -> tuple[np.ndarray, np.ndarray]:
    """Points in the sensor frame, (P, 5) float32 [x, y, z, intensity, ring], and points per box."""
    origin = sensor_global.translation
    dist = np.linalg.norm(centers[:, :2] - origin[:2], axis=1) if len(centers) else np.zeros(0)
    counts = np.zeros(len(centers), dtype=int)
    chunks = []
    face_area = sizes[:, 1] * sizes[:, 2] if len(centers) else np.zeros(0)
    for i in np.flatnonzero(dist < LIDAR_RANGE):
        expected = 2500.0 * face_area[i] / max(dist[i], 1.0) ** 2
        n = int(min(rng.poisson(expected), 500))
        if n == 0:
            continue
        local = rng.uniform(-0.48, 0.48, size=(n, 3)) * sizes[i][[1, 0, 2]]
        c, s = np.cos(yaws[i]), np.sin(yaws[i])
        xy = matmul(local[:, :2], np.array([[c, s], [-s, c]]))
        chunks.append(np.column_stack([xy + centers[i, :2], local[:, 2] + centers[i, 2]]))
        counts[i] = n
    radius = rng.uniform(3.0, 50.0, n_ground)
    angle = rng.uniform(-np.pi, np.pi, n_ground)
    ground = np.column_stack(
        [origin[0] + radius * np.cos(angle), origin[1] + radius * np.sin(angle), np.full(n_ground, 0.02)]
    )
    world = np.concatenate(chunks + [ground]) if chunks else ground
    sensor = sensor_global.inverse_apply(world)
    intensity = rng.uniform(0.0, 100.0, len(sensor))
    ring = rng.integers(0, 32, len(sensor))
    return np.column_stack([sensor, intensity, ring]).astype(np.float32), counts
