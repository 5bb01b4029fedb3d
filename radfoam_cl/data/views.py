"""What the two pose-only initializations (data/triangulate.py, data/stereo.py) share:
which views are near each other, and which datasets they can handle."""

from __future__ import annotations

import numpy as np


def nearest_views(cameras, neighbours: int) -> np.ndarray:
    """(V, K) indices: each view's ``neighbours`` nearest others (K = min(neighbours,
    V - 1)), nearness being the angle between optical axes plus the distance between
    centres (in the normalized frame the cameras' bounding radius is 1, so both are of
    order 1); ties keep index order."""
    axes = np.array([c.c2w[:3, 2] for c in cameras], dtype=np.float64)
    centres = np.array([c.c2w[:3, 3] for c in cameras], dtype=np.float64)
    angle = np.arccos(np.clip(axes @ axes.T, -1.0, 1.0))
    distance = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    score = angle + distance
    np.fill_diagonal(score, np.inf)
    k = min(neighbours, len(cameras) - 1)
    return np.argsort(score, axis=1, kind="stable")[:, :k]


def pinhole_views_problem(dataset, min_views: int, method: str) -> str | None:
    """Why ``method`` cannot use ``dataset``'s views (too few, or not all pinhole), or
    None."""
    if len(dataset) < min_views:
        return f"{len(dataset)} training views ({method} needs at least {min_views})"
    odd = [c.model for c in dataset.cameras if c.model != "pinhole" or c.ray_table is not None]
    if odd:
        return f"{len(odd)} camera(s) are not pinhole (e.g. {odd[0]!r})"
    return None
