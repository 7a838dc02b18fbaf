"""Rigid transforms, the six-camera rig and pinhole projection, vectorised with numpy.

Conventions are nuScenes': quaternions [w, x, y, z]; ego frame x forward, y left, z up; camera
frame x right, y down, z forward. The devkit's Box / view_points are the reference these
functions are tested against; they are re-done here only so the world generator can project
thousands of boxes per frame without a Python object per box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from pyquaternion import Quaternion
from shapely.geometry import MultiPoint, Polygon

CAMERAS = (
    "CAM_FRONT",
    "CAM_FRONT_LEFT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
LIDAR = "LIDAR_TOP"

# Camera axes expressed in the ego frame: camera z (forward) = ego x, camera x (right) = ego -y,
# camera y (down) = ego -z. Rotating this by a yaw about ego z points the camera elsewhere.
_CAMERA_AXES_IN_EGO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraSpec:
    """Mounting of one camera, after the nuScenes rig (yaw in degrees, focal length at 1600 px)."""

    channel: str
    yaw_deg: float
    translation: tuple[float, float, float]
    focal_1600: float


# Values close to the real nuScenes calibration: the back camera is wider (shorter focal length).
RIG = (
    CameraSpec("CAM_FRONT", 0.0, (1.70, 0.02, 1.51), 1266.4),
    CameraSpec("CAM_FRONT_LEFT", 55.0, (1.52, 0.49, 1.51), 1257.9),
    CameraSpec("CAM_FRONT_RIGHT", -55.0, (1.50, -0.48, 1.52), 1260.7),
    CameraSpec("CAM_BACK", 180.0, (0.03, 0.00, 1.57), 809.2),
    CameraSpec("CAM_BACK_LEFT", 110.0, (1.04, 0.48, 1.56), 1256.7),
    CameraSpec("CAM_BACK_RIGHT", -110.0, (1.04, -0.48, 1.56), 1259.5),
)
LIDAR_TRANSLATION = (0.94, 0.0, 1.84)
LIDAR_ROTATION = Quaternion(axis=[0, 0, 1], angle=-np.pi / 2)  # real LIDAR_TOP: -90 deg about z


def matmul(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``points @ matrix`` (points (..., k), matrix (k, m)) as elementwise products summed in index
    order, so the same bits on every machine. numpy's ``@`` hands this to BLAS, whose kernel is
    chosen per CPU (with FMA or without, another summation order): the last bit then differs, and
    where a coordinate lies on a tie of the rounding that writes it (a height of 0.7845 m written
    to 1e-3 m), that bit decides the file's bytes."""
    points = np.asarray(points, dtype=float)
    product = points[..., 0, None] * matrix[0]
    for k in range(1, matrix.shape[0]):
        product = product + points[..., k, None] * matrix[k]
    return product


def rotation_matrix(quaternion) -> np.ndarray:
    """The 3x3 rotation of a [w, x, y, z] quaternion (a Quaternion or its elements), from the
    elements by scalar arithmetic: pyquaternion's ``rotation_matrix`` multiplies two 4x4 matrices
    with ``np.dot``, which is BLAS (see ``matmul``)."""
    elements = quaternion.elements if isinstance(quaternion, Quaternion) else quaternion
    w, x, y, z = (float(v) for v in elements)
    s = 2.0 / (w * w + x * x + y * y + z * z)
    return np.array(
        [
            [1.0 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1.0 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1.0 - s * (x * x + y * y)],
        ]
    )


def yaw_quaternion(yaw: float) -> Quaternion:
    return Quaternion(axis=[0.0, 0.0, 1.0], angle=float(yaw))


def camera_rotation(spec: CameraSpec) -> Quaternion:
    """Camera-to-ego rotation: the level camera turned by its yaw (about [0.5,-0.5,0.5,-0.5] at 0)."""
    yaw = np.deg2rad(spec.yaw_deg)
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return Quaternion(matrix=matmul(rz, _CAMERA_AXES_IN_EGO))


def intrinsic(spec: CameraSpec, width: int, height: int) -> np.ndarray:
    """Pinhole intrinsics for an image of width x height with the real camera's field of view."""
    focal = spec.focal_1600 * width / 1600.0
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


def rotation_matrix_z(yaw: np.ndarray) -> np.ndarray:
    """Stack of 2-D rotation matrices, shape (..., 2, 2)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def box_corners(center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Corners of yaw-only boxes, (N, 8, 3); size is nuScenes' [width, length, height]."""
    width, length, height = size[:, 0], size[:, 1], size[:, 2]
    sx = np.array([1, 1, 1, 1, -1, -1, -1, -1]) / 2.0
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1]) / 2.0
    sz = np.array([1, 1, -1, -1, 1, 1, -1, -1]) / 2.0
    local = np.stack([length[:, None] * sx, width[:, None] * sy, height[:, None] * sz], -1)  # (N, 8, 3)
    rot = rotation_matrix_z(yaw)  # (N, 2, 2)
    xy = np.einsum("nij,nkj->nki", rot, local[..., :2])
    return np.concatenate([xy, local[..., 2:]], -1) + center[:, None, :]


@dataclass(frozen=True)
class Pose:
    """A rigid transform child -> parent: p_parent = R p_child + t."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    quaternion: Quaternion | None = None  # kept when known, so records need no matrix round trip

    @classmethod
    def from_quaternion(cls, q: Quaternion, t) -> Pose:
        return cls(rotation_matrix(q), np.asarray(t, dtype=float), q)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return matmul(points, self.rotation.T) + self.translation

    def inverse_apply(self, points: np.ndarray) -> np.ndarray:
        return matmul(points - self.translation, self.rotation)


# Box edges as corner-index pairs, for clipping against the camera's near plane.
BOX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


def project_box_silhouette(corners_cam: np.ndarray, K: np.ndarray, near: float = 0.1) -> np.ndarray | None:
    """Image-plane points whose convex hull is the box's silhouette, clipped at the near plane.

    The silhouette of a convex box cut by the plane z = near is the hull of the projected corners
    in front of the plane plus the points where edges cross it. Returns (M, 2) or None if the box
    lies wholly behind the camera.
    """
    z = corners_cam[:, 2]
    front = z > near
    if not front.any():
        return None
    points = [corners_cam[front]]
    a, b = corners_cam[BOX_EDGES[:, 0]], corners_cam[BOX_EDGES[:, 1]]
    crossing = (a[:, 2] > near) != (b[:, 2] > near)
    if crossing.any():
        a, b = a[crossing], b[crossing]
        frac = (near - a[:, 2]) / (b[:, 2] - a[:, 2])
        points.append(a + frac[:, None] * (b - a))
    pts = np.concatenate(points)
    uvw = matmul(pts, K.T)
    return uvw[:, :2] / uvw[:, 2:3]


def image_polygon(points: np.ndarray, width: float, height: float) -> np.ndarray:
    """The convex hull of image-plane points clipped to [0, width] x [0, height] (shapely), as
    (M, 2) vertices without the closing repeat; (0, 2) when nothing of it lies in the image."""
    clipped = MultiPoint(points).convex_hull.intersection(shapely.box(0.0, 0.0, width, height))
    if not isinstance(clipped, Polygon) or clipped.is_empty:
        return np.zeros((0, 2))
    return np.asarray(clipped.exterior.coords)[:-1]


def polygon_area(poly: np.ndarray) -> float:
    return float(Polygon(poly).area) if len(poly) >= 3 else 0.0


SECTORS = ("front", "front left", "front right", "back", "back left", "back right")


def ego_sector(x: float, y: float) -> str:
    """DriveLM's six directions around the ego car, 60 degrees each, for an ego-frame position."""
    bearing = np.degrees(np.arctan2(y, x))
    if -30.0 <= bearing <= 30.0:
        return "front"
    if 30.0 < bearing <= 90.0:
        return "front left"
    if 90.0 < bearing <= 150.0:
        return "back left"
    if -90.0 <= bearing < -30.0:
        return "front right"
    if -150.0 <= bearing < -90.0:
        return "back right"
    return "back"
