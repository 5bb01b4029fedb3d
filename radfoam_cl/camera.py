"""Cameras (DESIGN.md section 3: OpenCV frame, x right, y down, z forward)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# NeRF-synthetic / OpenGL cameras look down -z with y up.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


# Largest |R^T R - I| entry accepted as a rotation (float32 round trips of a rotation
# stay near 1e-7; a scaled or sheared pose is far above).
ORTHONORMAL_TOLERANCE = 1e-3


def pose_problem(c2w) -> str | None:
    """What is wrong with a camera-to-world matrix as a rigid pose, or None."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape != (4, 4):
        return f"camera-to-world matrix must be 4x4, got shape {c2w.shape}"
    if not np.isfinite(c2w).all():
        return "camera-to-world matrix has non-finite entries"
    rotation = c2w[:3, :3]
    if np.abs(rotation.T @ rotation - np.eye(3)).max() > ORTHONORMAL_TOLERANCE:
        return "rotation part is not orthonormal (singular, scaled or sheared)"
    if np.linalg.det(rotation) < 0:
        return "rotation part is a reflection (determinant -1)"
    if np.abs(c2w[3] - [0.0, 0.0, 0.0, 1.0]).max() > ORTHONORMAL_TOLERANCE:
        return f"last row of the camera-to-world matrix is {c2w[3].tolist()}, not [0, 0, 0, 1]"
    return None


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    c2w: np.ndarray  # (4, 4) camera-to-world, OpenCV convention
    model: str = "pinhole"
    # Distorted models: (H*W, 3) unit camera-frame rays through the pixel centres,
    # row-major (fx..cy then only describe the camera roughly, e.g. for orbits).
    ray_table: np.ndarray | None = field(default=None, repr=False, compare=False)

    @classmethod
    def pinhole(cls, width, height, fx, fy, cx, cy, c2w) -> Camera:
        problem = pose_problem(c2w)
        if problem:
            raise ValueError(problem)
        c2w = np.asarray(c2w, dtype=np.float64)
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        if not (fx > 0 and fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={fx}, fy={fy}")
        return cls(int(width), int(height), float(fx), float(fy), float(cx), float(cy), c2w)

    @classmethod
    def with_ray_table(cls, width, height, fx, fy, cx, cy, c2w, model: str, table) -> Camera:
        base = cls.pinhole(width, height, fx, fy, cx, cy, c2w)
        table = np.ascontiguousarray(table, dtype=np.float64)
        if table.shape != (base.n_pixels, 3) or not np.isfinite(table).all():
            raise ValueError(f"ray table must be finite, shaped ({base.n_pixels}, 3)")
        return cls(base.width, base.height, fx, fy, cx, cy, base.c2w, model, table)

    def shifted(self, dx: float, dy: float) -> Camera:
        """The camera whose ray for pixel (x, y) passes through image point
        (x + 0.5 + dx, y + 0.5 + dy) instead of the pixel centre: one sample of a
        pixel's footprint (pinhole cameras only)."""
        if self.ray_table is not None:
            raise ValueError(f"sub-pixel samples need pinhole cameras; this one is {self.model!r}")
        return Camera.pinhole(
            self.width, self.height, self.fx, self.fy, self.cx - dx, self.cy - dy, self.c2w
        )

    @property
    def centre(self) -> np.ndarray:
        return self.c2w[:3, 3].copy()

    @property
    def n_pixels(self) -> int:
        return self.width * self.height

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Host (float64) rays, (H*W, 3) origins and unit directions, row-major pixels."""
        if self.ray_table is not None:
            d_cam = self.ray_table
        else:
            cols, rows = np.meshgrid(np.arange(self.width), np.arange(self.height))
            x = (cols.reshape(-1) + 0.5 - self.cx) / self.fx
            y = (rows.reshape(-1) + 0.5 - self.cy) / self.fy
            d_cam = np.stack([x, y, np.ones_like(x)], axis=1)
        d = d_cam @ self.c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(self.centre, d.shape).copy()
        return o, d


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """c2w (OpenCV) for a camera at ``eye`` looking at ``target``; image-up is ``up``."""
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-9:  # looking along `up`: pick any perpendicular
        right = np.cross(forward, [1.0, 0.0, 0.0] if abs(forward[0]) < 0.9 else [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w


def focus_point(cameras) -> tuple[np.ndarray, float]:
    """Least-squares intersection of the cameras' optical axes, and the median camera
    distance to it (the centroid of the cameras when their axes are near parallel)."""
    centres = np.array([c.centre for c in cameras])
    axes = np.array([c.c2w[:3, 2] for c in cameras])
    projectors = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    lhs = projectors.sum(axis=0)
    rhs = np.einsum("nij,nj->i", projectors, centres)
    if np.linalg.cond(lhs) > 1e6:
        focus = centres.mean(axis=0)
    else:
        focus = np.linalg.solve(lhs, rhs)
    distance = float(np.median(np.linalg.norm(centres - focus, axis=1)))
    return focus, max(distance, 1e-6)


def orbit_cameras(cameras, n_views: int):
    """N cameras on a circle around the training cameras' focus point (where their
    optical axes meet), at their mean distance and height, with the first camera's
    intrinsics."""
    focus, _ = focus_point(cameras)
    # The scene's up: opposite the mean image-down axis of the training cameras.
    up = -np.mean([c.c2w[:3, 1] for c in cameras], axis=0)
    up /= np.linalg.norm(up)
    offsets = np.array([c.centre for c in cameras]) - focus
    height = float((offsets @ up).mean())
    radius = float(np.linalg.norm(offsets - np.outer(offsets @ up, up), axis=1).mean())
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    first = cameras[0]
    out = []
    for angle in np.linspace(0.0, 2.0 * np.pi, n_views, endpoint=False):
        eye = focus + radius * (np.cos(angle) * e1 + np.sin(angle) * e2) + height * up
        out.append(
            Camera.pinhole(
                first.width,
                first.height,
                first.fx,
                first.fy,
                first.cx,
                first.cy,
                look_at(eye, focus, up),
            )
        )
    return out
