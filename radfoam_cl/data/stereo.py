"""Initial points for datasets that have poses but no SfM points (the NeRF-synthetic
layout), by plane-sweep stereo with the dataset's own poses: for each training view,
depth hypotheses on planes in front of it are scored by how well its image agrees with
its nearest views warped onto each plane (zero-mean normalized cross-correlation over a
small window), the best plane per pixel is kept where the window has texture, the
agreement is good and the depth agrees with the neighbours' own depth maps; the
surviving pixels' 3D points and colours are what an SfM model would give, denser and on
every textured surface (triangulated SIFT corners, data/triangulate.py, leave the
surfaces without corners, a far floor above all).

Why: on checker360 the foam initialized from 2,763 surface points (the COLMAP layout's)
scored 22.22 dB on the validation views at the quick preset against 20.93 from random
points (benchmarks/README.md, session 13).

NumPy only, deterministic (no random draws but the final subsample, seeded). The
reference views' depth maps are independent, so they are swept on a thread per core:
scipy.ndimage's filters and NumPy's elementwise loops release the GIL, and the maps are
gathered in view order whatever thread finishes first.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields

import numpy as np
from scipy.ndimage import uniform_filter

from .images import block_means
from .views import nearest_views, pinhole_views_problem

# Views swept for depth maps, spread over the dataset (initial points need far fewer
# pixels than all views hold).
DEFAULT_REFERENCES = 24
# Views a depth map is scored against: the nearest by optical axis and centre.
DEFAULT_NEIGHBOURS = 4
# Depth hypotheses per view, uniform in inverse depth between near and far.
DEFAULT_PLANES = 96
# Side of the correlation window, in working-resolution pixels.
DEFAULT_WINDOW = 7
# Images are box-downsampled until their longer side is at most this (the sweep's cost
# grows with the pixels; initial points need no more).
DEFAULT_MAX_SIDE = 200
# A pixel's depth is kept when the mean of its best half of the neighbours' correlations
# reaches this, its window's grey-level standard deviation reaches MIN_TEXTURE ...
MIN_CORRELATION = 0.7
MIN_TEXTURE = 0.02
# ... and at least MIN_CONSISTENT of the CONSISTENCY_VIEWS nearest other swept views'
# depth maps put a surface within CONSISTENT_PLANES plane spacings (in inverse depth) of it.
CONSISTENCY_VIEWS = 2
MIN_CONSISTENT = 1
CONSISTENT_PLANES = 2.0
MIN_VIEWS = 3
# ground_planes: a second family of DEFAULT_PLANES planes parallel to the ground (the
# cameras' mean up), at heights below each swept camera uniform in inverse height from
# GROUND_HEIGHTS[0] to [1] times the sweep's near depth: a floor seen at grazing angles
# crosses many fronto-parallel planes within one correlation window and matches none.
GROUND_HEIGHTS = (0.15, 5.0)
# The cameras' up vectors must agree this much (the length of their mean) for a ground.
MIN_UP_AGREEMENT = 0.5
# Threads that sweep reference views at once (one per usable core, at most this many).
MAX_WORKERS = 8


@dataclass
class PinholeView:
    """A view's pinhole intrinsics (at working resolution) and camera-to-world pose."""

    fx: float
    fy: float
    cx: float
    cy: float
    rotation: np.ndarray  # (3, 3) camera-to-world
    centre: np.ndarray  # (3,)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v; pixel centres at +0.5) and camera depth z of world
        points (..., 3)."""
        local = (points - self.centre) @ self.rotation
        z = local[..., 2]
        safe = np.where(z > 1e-9, z, 1e-9)
        return self.fx * local[..., 0] / safe + self.cx, self.fy * local[..., 1] / safe + self.cy, z

    def sample(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P,) the value of ``image`` ((H, W) at this view's resolution) at the pixel
        each world point projects into (NaN outside the image or behind the camera),
        and the points' camera depths."""
        u, v, z = self.project(points)
        col, row = np.floor(u), np.floor(v)
        h, w = image.shape
        inside = (col >= 0) & (row >= 0) & (col < w) & (row < h) & (z > 0)
        values = np.full(len(points), np.nan)
        values[inside] = image[row[inside].astype(np.int64), col[inside].astype(np.int64)]
        return values, z


@dataclass
class DepthView(PinholeView):
    """One swept view's consistent depths: what it saw, and how far off (clearance.py
    StereoFreeSpace carves the space in front of them)."""

    depth: np.ndarray = None  # (H, W) camera z of the consistent pixels, NaN elsewhere


@dataclass
class StereoPoints:
    points: np.ndarray  # (P, 3) in the dataset's (normalized) frame
    colours: np.ndarray  # (P, 3) in [0, 1]
    candidates: int  # consistent depth pixels over all views, before the subsample
    seconds: float
    # The reference views' consistent depth maps, and the sweep's plane spacing in
    # inverse depth (the depths' resolution).
    depth_views: list[DepthView] = field(default_factory=list)
    inverse_depth_step: float = 0.0


def stereo_problem(dataset) -> str | None:
    """Why ``dataset``'s views cannot be swept, or None."""
    return pinhole_views_problem(dataset, MIN_VIEWS, "stereo")


@dataclass
class _View(PinholeView):
    """One view at working resolution: its grey and colour images."""

    grey: np.ndarray = None  # (H, W) float32
    colour: np.ndarray = None  # (H, W, 3) float32

    @property
    def shape(self) -> tuple[int, int]:
        return self.grey.shape

    def camera_rays(self) -> np.ndarray:
        """(H*W, 3) camera-frame rays with z = 1 through the pixel centres."""
        h, w = self.shape
        cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        x = (cols.reshape(-1) - self.cx) / self.fx
        y = (rows.reshape(-1) - self.cy) / self.fy
        return np.stack([x, y, np.ones_like(x)], axis=1)


def _working_view(camera, image: np.ndarray, max_side: int) -> _View:
    factor = max(1, int(np.ceil(max(camera.width, camera.height) / max_side)))
    colour = block_means(image, factor).astype(np.float32)
    grey = colour @ np.array([0.299, 0.587, 0.114], np.float32)
    return _View(
        camera.fx / factor, camera.fy / factor, camera.cx / factor, camera.cy / factor,
        camera.c2w[:3, :3].copy(), camera.c2w[:3, 3].copy(), grey, colour,
    )  # fmt: skip


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """image sampled at (x, y) in pixel-index units (pixel centres at integers),
    clamped to the image (callers mask what falls outside)."""
    h, w = image.shape
    x = np.clip(x, 0, w - 1.001)
    y = np.clip(y, 0, h - 1.001)
    x0, y0 = x.astype(np.int32), y.astype(np.int32)
    fx, fy = x - x0, y - y0
    flat = image.reshape(-1)
    i = y0 * w + x0
    top = flat[i] + (flat[i + 1] - flat[i]) * fx
    bottom = flat[i + w] + (flat[i + w + 1] - flat[i + w]) * fx
    return top + (bottom - top) * fy


def _window_stats(grey: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) mean and variance of ``grey`` over each pixel's window."""
    mean = uniform_filter(grey, window)
    return mean, uniform_filter(grey * grey, window) - mean * mean


def _cost_volume(
    ref: _View, ref_stats: tuple[np.ndarray, np.ndarray], other: _View, depths: np.ndarray,
    window: int,
) -> np.ndarray:  # fmt: skip
    """(D, H, W) 1 - ZNCC between ``ref`` (its window mean and variance: ``ref_stats``)
    and ``other`` warped onto each plane (2 where the warp leaves ``other``, its window
    has no contrast or the pixel's ray misses the plane). ``depths``: (D,) camera depths
    of fronto-parallel planes, or (D, H*W) each pixel's depth on each plane (NaN: the
    ray misses it)."""
    h, w = ref.shape
    # A pixel's point at depth z, in the other camera's frame: offset + z * ray (a
    # plane-induced homography, evaluated per plane in float32).
    offset = ((ref.centre - other.centre) @ other.rotation).astype(np.float32)
    rays = (ref.camera_rays() @ ref.rotation.T @ other.rotation).astype(np.float32)
    warped = np.empty((len(depths), h, w), np.float32)
    valid = np.empty((len(depths), h, w), bool)
    height, width = other.shape
    fx, fy = np.float32(other.fx), np.float32(other.fy)
    cx, cy = np.float32(other.cx - 0.5), np.float32(other.cy - 0.5)  # pixel-index units
    per_pixel = depths.ndim == 2
    for k, z in enumerate(depths.astype(np.float32)):
        if per_pixel:  # rays that miss the plane (NaN): no warp
            hits = np.isfinite(z)
            z = np.where(hits, z, np.float32(1.0))
        local_z = offset[2] + z * rays[:, 2]
        in_front = local_z > 1e-6
        if per_pixel:
            in_front &= hits
        inverse = np.float32(1.0) / np.where(in_front, local_z, np.float32(1.0))
        x = (offset[0] + z * rays[:, 0]) * inverse * fx + cx
        y = (offset[1] + z * rays[:, 1]) * inverse * fy + cy
        inside = in_front & (x >= 0) & (y >= 0) & (x <= width - 1) & (y <= height - 1)
        warped[k] = _bilinear(other.grey, x, y).reshape(h, w)
        valid[k] = inside.reshape(h, w)
    size = (1, window, window)
    mean_r, var_r = ref_stats[0][None], ref_stats[1][None]
    mean_w = uniform_filter(warped, size)
    var_w = uniform_filter(warped * warped, size) - mean_w * mean_w
    cov = uniform_filter(warped * ref.grey[None], size) - mean_w * mean_r
    denominator = np.sqrt(np.maximum(var_r, 0) * np.maximum(var_w, 0))
    ok = valid & (denominator > 1e-6)
    cov /= np.where(ok, denominator, np.float32(1.0))
    return np.where(ok, np.float32(1.0) - cov, np.float32(2.0))


def _best_half_mean(costs: list[np.ndarray]) -> np.ndarray:
    """The mean of the lower half of the neighbours' costs, elementwise: a surface
    occluded in some neighbours still scores by the others."""
    if len(costs) == 4:  # the default, without a partition of the whole stack
        low_ab, high_ab = np.minimum(costs[0], costs[1]), np.maximum(costs[0], costs[1])
        low_cd, high_cd = np.minimum(costs[2], costs[3]), np.maximum(costs[2], costs[3])
        second = np.minimum(np.maximum(low_ab, low_cd), np.minimum(high_ab, high_cd))
        return 0.5 * (np.minimum(low_ab, low_cd) + second)
    best_half = max(1, (len(costs) + 1) // 2)
    return np.partition(np.stack(costs), best_half - 1, axis=0)[:best_half].mean(axis=0)


def depth_map(
    ref: _View, others: list[_View], depths: np.ndarray, window: int, ground=None
) -> np.ndarray:
    """(H, W) camera depth of each pixel of ``ref`` (NaN where rejected). ``ground``:
    None, or (up, heights) for a second family of planes, parallel to the ground
    (ground_planes): each pixel takes the better of the two families' best planes."""
    stats = _window_stats(ref.grey, window)
    families = [depths]
    if ground is not None:
        families.append(ground_plane_depths(ref, *ground, depths[0], depths[-1]))
    best_depth, best_cost = _best_planes(ref, stats, others, families[0], window)
    for family in families[1:]:
        depth, cost = _best_planes(ref, stats, others, family, window)
        better = cost < best_cost
        best_depth, best_cost = np.where(better, depth, best_depth), np.minimum(cost, best_cost)
    std_r = np.sqrt(np.maximum(stats[1], 0))
    keep = (best_cost <= 1.0 - MIN_CORRELATION) & (std_r >= MIN_TEXTURE)
    return np.where(keep, best_depth, np.nan)


def _best_planes(ref, stats, others, depths: np.ndarray, window: int):
    """(H, W) depth of each pixel's best plane of ``depths`` ((D,) fronto-parallel, or
    (D, H*W) per pixel, NaN: the ray misses it), refined by a parabola through its
    neighbours' costs in inverse depth, and its cost (2 where the best is the first or
    last plane: no minimum inside)."""
    h, w = ref.shape
    aggregated = _best_half_mean(
        [_cost_volume(ref, stats, other, depths, window) for other in others]
    )
    best = np.argmin(aggregated, axis=0)
    cost = np.take_along_axis(aggregated, best[None], axis=0)[0]
    inner = np.clip(best, 1, len(depths) - 2)

    def at_plane(volume, offset):
        return np.take_along_axis(volume, (inner + offset)[None], axis=0)[0]

    inverse = 1.0 / depths
    if depths.ndim == 2:
        inverse = inverse.reshape(len(depths), h, w)

    def inverse_at(offset):
        """Each pixel's inverse depth on its best plane + offset."""
        if inverse.ndim == 1:  # fronto-parallel: one depth per plane
            return inverse[inner + offset]
        return at_plane(inverse, offset)

    before, at, after = (at_plane(aggregated, k) for k in (-1, 0, 1))
    curvature = before - 2 * at + after
    shift = np.where(curvature > 1e-6, 0.5 * (before - after) / np.maximum(curvature, 1e-6), 0.0)
    step = 0.5 * (inverse_at(1) - inverse_at(-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        refined = 1.0 / (inverse_at(0) + np.clip(shift, -0.5, 0.5) * step)
    interior = (best > 0) & (best < len(depths) - 1) & np.isfinite(refined) & (refined > 0)
    return np.where(interior, refined, np.nan), np.where(interior, cost, 2.0)


def scene_up(cameras) -> np.ndarray | None:
    """The cameras' mean up direction (world; a camera's up is minus its y axis), or
    None where they do not agree on one (rolled every way: no ground to sweep)."""
    ups = -np.array([camera.c2w[:3, 1] for camera in cameras])
    mean = ups.mean(axis=0)
    length = float(np.linalg.norm(mean))
    return mean / length if length >= MIN_UP_AGREEMENT else None


def ground_plane_depths(
    view: _View, up: np.ndarray, heights: np.ndarray, near: float, far: float
) -> np.ndarray:
    """(G, H*W) camera depth of each pixel of ``view`` on the planes ``heights`` below
    its centre along ``up`` (NaN where the ray misses a plane or meets it outside
    ``near``..``far``)."""
    down = (view.camera_rays() @ view.rotation.T) @ up  # (H*W,) per unit of camera z
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = -heights[:, None] / np.where(down < -1e-6, down, np.nan)[None]
    return np.where((depth >= near) & (depth <= far), depth, np.nan)


def stereo_points(
    dataset,
    n_points: int,
    near: float,
    far: float,
    references: int = DEFAULT_REFERENCES,
    neighbours: int = DEFAULT_NEIGHBOURS,
    planes: int = DEFAULT_PLANES,
    window: int = DEFAULT_WINDOW,
    max_side: int = DEFAULT_MAX_SIDE,
    seed: int = 0,
    tell=None,
    workers: int | None = None,
    ground_planes: bool = False,
) -> StereoPoints:
    """At most ``n_points`` surface points of ``dataset``'s training views (depths swept
    from ``near`` to ``far`` in the dataset's normalized units, camera z), drawn evenly
    from the consistent depth pixels of ``references`` views spread over the dataset
    (each matched against its ``neighbours`` nearest views, checked against the depth
    maps of the nearest other references). ``workers`` threads sweep the views (default:
    one per usable core, at most MAX_WORKERS). ``ground_planes``: also sweep planes
    parallel to the ground (GROUND_HEIGHTS; twice the time), where the cameras agree on
    an up direction."""
    problem = stereo_problem(dataset)
    if problem:
        raise ValueError(f"cannot sweep depths: {problem}")
    if not 0.0 < near < far:
        raise ValueError(f"cannot sweep depths from {near} to {far}: need 0 < near < far")
    tell = tell or (lambda message: None)
    start = time.perf_counter()
    cameras = dataset.cameras
    views = [_working_view(c, im, max_side) for c, im in zip(cameras, dataset.images, strict=True)]
    chosen = np.unique(
        np.linspace(0, len(views) - 1, min(references, len(views))).round().astype(int)
    )
    nearest = nearest_views(cameras, neighbours)
    depths = 1.0 / np.linspace(1.0 / near, 1.0 / far, planes)
    ground = None
    up = scene_up(cameras) if ground_planes else None
    if up is not None:
        low, high = GROUND_HEIGHTS[0] * near, GROUND_HEIGHTS[1] * near
        ground = (up, 1.0 / np.linspace(1.0 / low, 1.0 / high, planes))
    families = f"{planes} planes" + (f" and {planes} parallel to the ground" if ground else "")
    tell(
        f"stereo: depth maps of {len(chosen)} of {len(views)} views ({families}, "
        f"{nearest.shape[1]} neighbours each)"
    )
    maps = _depth_maps(views, chosen, nearest, depths, window, workers or _usable_cores(), ground)
    checked_against = nearest_views([cameras[i] for i in chosen], CONSISTENCY_VIEWS)
    step = (1.0 / near - 1.0 / far) / (planes - 1)
    all_points, all_colours, depth_views = [], [], []
    for a, i in enumerate(chosen):
        view = views[i]
        z = maps[a].reshape(-1)
        has = np.isfinite(z)
        points = view.centre + z[has, None] * (view.camera_rays()[has] @ view.rotation.T)
        agree = np.zeros(len(points), dtype=np.int32)
        for b in checked_against[a]:
            agree += _agrees(views[chosen[b]], maps[b], points, CONSISTENT_PLANES * step)
        ok = agree >= MIN_CONSISTENT
        all_points.append(points[ok])
        all_colours.append(view.colour.reshape(-1, 3)[has][ok])
        consistent = np.full(z.shape, np.nan)
        consistent[np.nonzero(has)[0][ok]] = z[has][ok]
        depth_views.append(_depth_view(view, consistent.reshape(view.shape)))
    points = np.concatenate(all_points)
    colours = np.concatenate(all_colours).astype(np.float64)
    candidates = len(points)
    if candidates > n_points:
        take = np.sort(np.random.default_rng(seed).choice(candidates, n_points, replace=False))
        points, colours = points[take], colours[take]
    seconds = time.perf_counter() - start
    return StereoPoints(points, colours, candidates, seconds, depth_views, step)


def _depth_view(view: _View, depth: np.ndarray) -> DepthView:
    pose = {spec.name: getattr(view, spec.name) for spec in fields(PinholeView)}
    return DepthView(**pose, depth=depth)


def _usable_cores() -> int:
    """The cores this process may run on (its affinity, not the machine's count, where
    the OS tells), at most MAX_WORKERS: each thread holds up to ~200 MB of cost volumes at 200²."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, MAX_WORKERS))


def _depth_maps(
    views, chosen, nearest, depths, window: int, workers: int, ground=None
) -> list[np.ndarray]:
    """The depth map of each chosen view, in the order of ``chosen``."""

    def one(i: int) -> np.ndarray:
        return depth_map(views[i], [views[j] for j in nearest[i]], depths, window, ground)

    if workers <= 1 or len(chosen) <= 1:
        return [one(i) for i in chosen]
    with ThreadPoolExecutor(max_workers=min(workers, len(chosen))) as pool:
        return list(pool.map(one, chosen))


def _agrees(view: _View, depths: np.ndarray, points: np.ndarray, tolerance: float) -> np.ndarray:
    """(P,) bool: ``view``'s depth map (NaN: none) puts a surface within ``tolerance``
    in inverse depth of each world point it sees."""
    theirs, z = view.sample(depths, points)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.isfinite(theirs) & (np.abs(1.0 / z - 1.0 / theirs) <= tolerance)
