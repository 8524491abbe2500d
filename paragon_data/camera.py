"""The camera of a scene: look-at pose, pinhole intrinsics, and pixel <-> table conversion.

The camera is stored with every scene (``scenes.camera`` JSON), so any consumer can turn a
pixel into table metres and back without PyBullet, and estimate where an object stands on the
table from its pixel box alone (``footprints_from_boxes``: what a robot with a detector and a
calibrated camera observes). Conventions: pixel ``u`` grows to the right,
``v`` downwards, origin at the top-left corner of the image; OpenGL matrices are column-major
16-lists as PyBullet takes them.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass

import numpy as np

TABLE_TOP_Z = 0.626  # height of pybullet_data's table/table.urdf top, metres

NOMINAL_EYE = (0.0, -0.62, 1.22)
NOMINAL_TARGET = (0.0, 0.03, TABLE_TOP_Z)
NOMINAL_FOV_DEG = 45.0  # vertical field of view


@dataclass(frozen=True)
class Camera:
    """A pinhole camera looking from ``eye`` at ``target``."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float
    width: int
    height: int
    near: float = 0.05
    far: float = 5.0

    @property
    def fx(self) -> float:
        """Focal length in pixels (square pixels, so also fy)."""
        return (self.height / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def intrinsics(self) -> np.ndarray:
        """The 3x3 matrix K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
        return np.array([[self.fx, 0.0, self.width / 2.0], [0.0, self.fx, self.height / 2.0], [0.0, 0.0, 1.0]])

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit vectors (right, down, forward) of the camera in world coordinates (read-only)."""
        return _axes(tuple(self.eye), tuple(self.target), tuple(self.up))

    def view_matrix(self) -> list[float]:
        """OpenGL view matrix (column-major), equal to ``pybullet.computeViewMatrix``."""
        return list(_view_matrix(tuple(self.eye), tuple(self.target), tuple(self.up)))

    def projection_matrix(self) -> list[float]:
        """OpenGL projection matrix (column-major), equal to ``pybullet.computeProjectionMatrixFOV``."""
        return list(_projection_matrix(self.fov_deg, self.width / self.height, self.near, self.far))

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` to pixels ``(N, 2)`` as (u, v)."""
        points = np.atleast_2d(np.asarray(points, float))
        right, down, forward = self.axes()
        rel = points - np.asarray(self.eye, float)  # (N, 3)
        depth = rel @ forward  # (N,)
        if np.any(depth <= 0):
            raise ValueError("a point lies behind the camera")
        u = self.width / 2.0 + self.fx * (rel @ right) / depth
        v = self.height / 2.0 + self.fx * (rel @ down) / depth
        return np.stack([u, v], axis=-1)

    def pixel_to_table(self, pixels: np.ndarray, z: float = TABLE_TOP_Z) -> np.ndarray:
        """Pixels ``(N, 2)`` to world points ``(N, 3)`` where their rays meet the plane at height ``z``."""
        pixels = np.atleast_2d(np.asarray(pixels, float))
        right, down, forward = self.axes()
        x = (pixels[:, 0] - self.width / 2.0) / self.fx
        y = (pixels[:, 1] - self.height / 2.0) / self.fx
        rays = forward[None] + x[:, None] * right[None] + y[:, None] * down[None]  # (N, 3)
        eye = np.asarray(self.eye, float)
        if np.any(np.abs(rays[:, 2]) < 1e-9):
            raise ValueError("a pixel's ray is parallel to the table")
        t = (z - eye[2]) / rays[:, 2]
        if np.any(t <= 0):
            raise ValueError("a pixel's ray does not reach the table (it points above the horizon)")
        return eye[None] + t[:, None] * rays

    def footprints_from_boxes(self, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Footprint centres ``(O, 2)`` (world x, y) and radii ``(O,)`` estimated from pixel boxes
        ``(O, 4)`` (x0, y0, x1, y1) by back-projection onto the table plane.

        The lowest row of an object's silhouette is taken as where its footprint's nearest edge
        meets the table: the box's bottom corners back-projected onto the table give the
        footprint's width (twice the radius), and the centre lies one radius beyond the bottom
        middle, along the camera's viewing direction on the table. An approximation: bodies
        wider above the table (bowls, mugs), rounded bottoms (balls), perspective away from the
        image centre and boxes cut by occlusion or the image border err, by how much
        docs/model.md measures (a median of 15 mm; fitting a flat disc to the box's edges
        exactly was measured worse on the catalog's objects, 18 mm, and 10x slower).
        """
        boxes = np.atleast_2d(np.asarray(boxes, float))
        x0, x1, bottom = boxes[:, 0], boxes[:, 2], boxes[:, 3]
        left = self.pixel_to_table(np.stack([x0, bottom], axis=-1))[:, :2]  # (O, 2)
        right = self.pixel_to_table(np.stack([x1, bottom], axis=-1))[:, :2]
        front = self.pixel_to_table(np.stack([(x0 + x1) / 2, bottom], axis=-1))[:, :2]
        radii = np.linalg.norm(right - left, axis=-1) / 2  # (O,)
        forward = self.axes()[2][:2]
        away = forward / np.linalg.norm(forward)  # the viewing direction on the table
        return front + radii[:, None] * away[None], radii

    def to_json(self) -> str:
        data = asdict(self)
        data.update(
            intrinsics=self.intrinsics.tolist(),
            view_matrix=self.view_matrix(),
            projection_matrix=self.projection_matrix(),
        )
        return json.dumps(data)

    @classmethod
    def from_json(cls, text: str) -> "Camera":
        data = json.loads(text)
        return cls(
            eye=tuple(data["eye"]),
            target=tuple(data["target"]),
            up=tuple(data["up"]),
            fov_deg=float(data["fov_deg"]),
            width=int(data["width"]),
            height=int(data["height"]),
            near=float(data["near"]),
            far=float(data["far"]),
        )


def sample_camera(rng: np.random.Generator, width: int, height: int, jitter_m: float, jitter_deg: float) -> Camera:
    """The nominal front view with a small random shift of the eye and a small yaw about the table centre."""
    yaw = math.radians(rng.uniform(-jitter_deg, jitter_deg))
    ex, ey, ez = NOMINAL_EYE
    eye = np.array([ex * math.cos(yaw) - ey * math.sin(yaw), ex * math.sin(yaw) + ey * math.cos(yaw), ez])
    eye = eye + rng.uniform(-jitter_m, jitter_m, size=3)
    target = np.asarray(NOMINAL_TARGET) + np.append(rng.uniform(-jitter_m / 2, jitter_m / 2, size=2), 0.0)
    return Camera(
        eye=tuple(float(c) for c in eye),
        target=tuple(float(c) for c in target),
        up=(0.0, 0.0, 1.0),
        fov_deg=NOMINAL_FOV_DEG,
        width=width,
        height=height,
    )


# A scene renders its camera several times and projects with it often: the camera's axes and
# matrices are computed once per pose (a millisecond of small numpy calls each time otherwise).
@functools.lru_cache(maxsize=1024)
def _axes(eye: tuple, target: tuple, up: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    forward = _unit(np.subtract(target, eye))
    right = _unit(np.cross(forward, up))
    down = np.cross(forward, right)
    for axis in (right, down, forward):
        axis.flags.writeable = False  # shared by every caller
    return right, down, forward


@functools.lru_cache(maxsize=1024)
def _view_matrix(eye: tuple, target: tuple, up: tuple) -> tuple[float, ...]:
    right, down, forward = _axes(eye, target, up)
    rot = np.stack([right, -down, -forward])  # (3, 3) rows: camera x, y, z in world
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = -rot @ np.asarray(eye, float)
    return tuple(m.T.reshape(-1).tolist())


@functools.lru_cache(maxsize=1024)
def _projection_matrix(fov_deg: float, aspect: float, n: float, fa: float) -> tuple[float, ...]:
    f = 1.0 / math.tan(math.radians(fov_deg) / 2.0)
    m = np.zeros((4, 4))
    m[0, 0] = f / aspect
    m[1, 1] = f
    m[2, 2] = (fa + n) / (n - fa)
    m[2, 3] = 2 * fa * n / (n - fa)
    m[3, 2] = -1.0
    return tuple(m.T.reshape(-1).tolist())


def _unit(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, float) / float(np.linalg.norm(v))
