"""Built-in procedural foams for the demo and benchmarks (no data needed)."""

from __future__ import annotations

import numpy as np

from .foam import Foam


def blob_foam(
    n_points: int = 20_000, seed: int = 0, sh_degree: int = 1, extent: float = 1.0
) -> Foam:
    """Points uniform in a cube of half-size ``extent``, dense inside a few coloured
    blobs and nearly empty elsewhere, with a little view dependence in the SH."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-extent, extent, (n_points, 3))
    centres = np.array([[0.35, 0.0, 0.0], [-0.35, 0.25, 0.1], [0.0, -0.35, -0.2]]) * extent
    radii = np.array([0.30, 0.25, 0.22]) * extent
    colours = np.array([[0.9, 0.3, 0.2], [0.2, 0.7, 0.3], [0.25, 0.35, 0.9]])
    distance = np.linalg.norm(points[:, None, :] - centres[None], axis=2) / radii
    nearest = distance.argmin(axis=1)
    inside = distance.min(axis=1) < 1.0
    density_raw = np.where(inside, 4.0, -8.0) / extent
    k = (sh_degree + 1) ** 2
    sh = np.zeros((n_points, k, 3))
    # SH DC so that 0.5 + Y0 * dc = the blob colour, with some per-point texture.
    texture = 0.15 * np.sin(7.0 * points.sum(axis=1) / extent)[:, None]
    sh[:, 0] = (colours[nearest] + texture - 0.5) / 0.28209479
    if k > 1:
        sh[:, 1:] = rng.normal(0.0, 0.05, (n_points, k - 1, 3))
    return Foam(points, density_raw, sh)


def orbit_cameras(
    n_views: int,
    radius: float,
    width: int,
    height: int,
    fov_degrees: float = 50.0,
    elevation: float = 0.3,
):
    """Pinhole cameras on a circle around the origin, looking at it."""
    from .camera import Camera, look_at

    focal = 0.5 * width / np.tan(0.5 * np.radians(fov_degrees))
    cameras = []
    for angle in np.linspace(0.0, 2.0 * np.pi, n_views, endpoint=False):
        eye = radius * np.array([np.cos(angle), np.sin(angle), elevation])
        cameras.append(
            Camera.pinhole(
                width, height, focal, focal, width / 2, height / 2, look_at(eye, [0.0, 0.0, 0.0])
            )
        )
    return cameras
