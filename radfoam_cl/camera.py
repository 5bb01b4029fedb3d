"""Cameras (DESIGN.md section 3: OpenCV frame, x right, y down, z forward)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# NeRF-synthetic / OpenGL cameras look down -z with y up.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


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
        c2w = np.asarray(c2w, dtype=np.float64)
        if c2w.shape != (4, 4):
            raise ValueError(f"c2w must be 4x4, got {c2w.shape}")
        if not np.isfinite(c2w).all():
            raise ValueError("c2w has non-finite entries")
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
