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
    # Non-central models (orthographic): (H*W, 3) camera-frame ray origins.
    origin_table: np.ndarray | None = field(default=None, repr=False, compare=False)
    # (H*W,) bool: pixels that see anything (a fisheye's corners beyond 360 degrees do
    # not); None: all. Others render as background with alpha 0.
    valid: np.ndarray | None = field(default=None, repr=False, compare=False)
    # OpenCV fisheye coefficients (k1..k4); zeros for the equidistant fisheye.
    distortion: tuple = (0.0, 0.0, 0.0, 0.0)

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

    @classmethod
    def fisheye(
        cls, width, height, fov_deg, c2w, model: str = "equidistant", distortion=(0, 0, 0, 0)
    ) -> Camera:
        """A fisheye whose field of view ``fov_deg`` spans the image width (any angle up
        to 360), principal point at the image centre, square pixels. ``model``:
        "equidistant" (r = f theta) or "opencv" (OpenCV's fisheye model: r = f
        theta_d, theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4
        theta^8), ``distortion`` = (k1, k2, k3, k4)). Pixels beyond theta = 180 deg
        see nothing (``valid``)."""
        if model not in ("equidistant", "opencv"):
            raise ValueError(f"fisheye model must be 'equidistant' or 'opencv', got {model!r}")
        if not 0 < fov_deg <= 360:
            raise ValueError(f"fisheye field of view must be in (0, 360] degrees, got {fov_deg}")
        k = np.asarray(distortion if model == "opencv" else (0, 0, 0, 0), np.float64)
        if k.shape != (4,) or not np.isfinite(k).all():
            raise ValueError(f"fisheye distortion must be 4 finite numbers, got {distortion}")
        base = cls.pinhole(width, height, 1.0, 1.0, 0.5 * width, 0.5 * height, c2w)
        half = np.radians(fov_deg) / 2
        focal = 0.5 * base.width / _fisheye_distort(half, k)
        x, y = _pixel_offsets(base, focal, focal)
        theta = _fisheye_undistort(np.hypot(x, y), k)
        azimuth = np.arctan2(y, x)
        table = np.stack(
            [np.sin(theta) * np.cos(azimuth), np.sin(theta) * np.sin(azimuth), np.cos(theta)],
            axis=1,
        )
        valid = theta <= np.pi
        table[~valid] = (0.0, 0.0, 1.0)
        return cls(base.width, base.height, focal, focal, base.cx, base.cy, base.c2w,
                   f"fisheye_{model}", table, valid=None if valid.all() else valid,
                   distortion=tuple(float(v) for v in k))  # fmt: skip

    @classmethod
    def equirect(cls, width, height, c2w) -> Camera:
        """A 360 x 180 degree panorama from the camera centre. In the OpenCV camera frame
        (x right, y down, z forward): longitude grows along the image x axis from -180
        deg (left edge) to +180 deg (right edge), 0 at the image centre looking along
        +z and +90 deg looking along +x; latitude runs from +90 deg (top row, looking
        along -y) to -90 deg (bottom row, +y). Usually width = 2 x height."""
        base = cls.pinhole(width, height, 1.0, 1.0, 0.5 * width, 0.5 * height, c2w)
        cols, rows = _pixel_grid(base)
        longitude = (cols + 0.5) / base.width * 2 * np.pi - np.pi
        latitude = np.pi / 2 - (rows + 0.5) / base.height * np.pi
        table = np.stack(
            [
                np.cos(latitude) * np.sin(longitude),
                -np.sin(latitude),
                np.cos(latitude) * np.cos(longitude),
            ],
            axis=1,
        )
        fx, fy = base.width / (2 * np.pi), base.height / np.pi  # pixels per radian
        return cls(base.width, base.height, fx, fy, base.cx, base.cy, base.c2w, "equirect", table)

    @classmethod
    def orthographic(cls, width, height, extent_width, extent_height, c2w) -> Camera:
        """Parallel rays along the camera's +z; the image plane through the camera centre
        spans ``extent_width`` x ``extent_height`` world units, pixel edge to edge."""
        if not (extent_width > 0 and extent_height > 0):
            raise ValueError(
                f"orthographic extent must be positive, got {extent_width} x {extent_height}"
            )
        fx, fy = width / extent_width, height / extent_height  # pixels per world unit
        base = cls.pinhole(width, height, fx, fy, 0.5 * width, 0.5 * height, c2w)
        x, y = _pixel_offsets(base, base.fx, base.fy)
        origins = np.stack([x, y, np.zeros_like(x)], axis=1)
        table = np.tile([0.0, 0.0, 1.0], (base.n_pixels, 1))
        return cls(base.width, base.height, base.fx, base.fy, base.cx, base.cy, base.c2w,
                   "orthographic", table, origin_table=origins)  # fmt: skip

    def project(self, d_cam: np.ndarray) -> np.ndarray:
        """(P, 2) pixel coordinates (x, y; pixel centres at +0.5) of camera-frame
        directions (P, 3) for the central models: the inverse of their rays (pinhole,
        fisheye and equirect; distorted COLMAP models go through pycolmap)."""
        d = np.asarray(d_cam, np.float64)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        if self.model == "pinhole":
            return np.stack([self.fx * d[:, 0] / d[:, 2] + self.cx,
                             self.fy * d[:, 1] / d[:, 2] + self.cy], axis=1)  # fmt: skip
        if self.model.startswith("fisheye_"):
            theta = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
            k = np.asarray(self.distortion, np.float64)
            r = self.fx * _fisheye_distort(theta, k)
            azimuth = np.arctan2(d[:, 1], d[:, 0])
            return np.stack([self.cx + r * np.cos(azimuth), self.cy + r * np.sin(azimuth)], axis=1)
        if self.model == "equirect":
            longitude = np.arctan2(d[:, 0], d[:, 2])
            latitude = np.arcsin(np.clip(-d[:, 1], -1.0, 1.0))
            return np.stack([(longitude + np.pi) / (2 * np.pi) * self.width,
                             (np.pi / 2 - latitude) / np.pi * self.height], axis=1)  # fmt: skip
        raise ValueError(f"project() does not handle {self.model!r} cameras")

    @property
    def is_central(self) -> bool:
        """Do all rays start at the camera centre?"""
        return self.origin_table is None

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
        """Host (float64) world rays of every model, (H*W, 3) origins and unit
        directions, in the row-major pixel order of rf.render's images."""
        if self.ray_table is not None:
            d_cam = self.ray_table
        else:
            x, y = _pixel_offsets(self, self.fx, self.fy)
            d_cam = np.stack([x, y, np.ones_like(x)], axis=1)
        d = d_cam @ self.c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        if self.origin_table is None:
            o = np.broadcast_to(self.centre, d.shape).copy()
        else:
            o = self.origin_table @ self.c2w[:3, :3].T + self.centre
        return o, d


def _pixel_grid(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Column and row of every pixel, row-major, flattened."""
    cols, rows = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    return cols.reshape(-1).astype(np.float64), rows.reshape(-1).astype(np.float64)


def _pixel_offsets(camera: Camera, fx: float, fy: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres relative to the principal point, divided by the focal lengths."""
    cols, rows = _pixel_grid(camera)
    return (cols + 0.5 - camera.cx) / fx, (rows + 0.5 - camera.cy) / fy


def _fisheye_distort(theta, k: np.ndarray):
    t2 = np.asarray(theta, np.float64) ** 2
    return theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _fisheye_undistort(theta_d: np.ndarray, k: np.ndarray) -> np.ndarray:
    """theta with _fisheye_distort(theta) = theta_d, by Newton's method."""
    theta = np.array(theta_d, np.float64)
    if not k.any():
        return theta
    for _ in range(30):
        t2 = theta * theta
        f = _fisheye_distort(theta, k) - theta_d
        df = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
        theta = theta - f / np.where(np.abs(df) > 1e-12, df, 1e-12)
    if not np.allclose(_fisheye_distort(theta, k), theta_d, atol=1e-9):
        raise ValueError("fisheye distortion is not invertible over this field of view")
    return theta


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


def scene_up(cameras) -> np.ndarray:
    """The scene's up: opposite the mean image-down axis of the cameras (the way their
    photos were held); +z when that is undefined."""
    up = -np.mean([c.c2w[:3, 1] for c in cameras], axis=0)
    norm = np.linalg.norm(up)
    return up / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])


RENDER_MODELS = ("pinhole", "fisheye", "equirect", "orthographic")


def with_model(
    camera: Camera, model: str, fov_deg: float = 180.0, size=None, extent=None, distance=1.0
) -> Camera:
    """``camera``'s pose with another model: "pinhole" (the camera as it is),
    "fisheye" (equidistant, ``fov_deg`` across the width), "equirect" (default size
    2H x H) or "orthographic" (``extent`` world units across the width; default: what
    the camera sees at ``distance``). ``size``: (width, height) instead of the
    camera's."""
    if model not in RENDER_MODELS:
        raise ValueError(f"unknown camera model {model!r}; choose from {', '.join(RENDER_MODELS)}")
    width, height = size or (camera.width, camera.height)
    if model == "pinhole":
        if size is None:
            return camera
        if camera.ray_table is not None:
            raise ValueError(
                f"a {camera.model} camera cannot be resized here (its distortion is a ray "
                "table at its own size): render it without --size"
            )
        sx, sy = width / camera.width, height / camera.height
        return Camera.pinhole(width, height, camera.fx * sx, camera.fy * sy, camera.cx * sx,
                              camera.cy * sy, camera.c2w)  # fmt: skip
    if model == "fisheye":
        return Camera.fisheye(width, height, fov_deg, camera.c2w)
    if model == "equirect":
        if size is None:
            width, height = 2 * camera.height, camera.height
        return Camera.equirect(width, height, camera.c2w)
    extent_width = extent or distance * camera.width / camera.fx
    return Camera.orthographic(width, height, extent_width, extent_width * height / width,
                               camera.c2w)  # fmt: skip


def orbit_cameras(cameras, n_views: int):
    """N cameras on a circle around the training cameras' focus point (where their
    optical axes meet), at their mean distance and height, with the first camera's
    intrinsics."""
    focus, _ = focus_point(cameras)
    up = scene_up(cameras)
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
