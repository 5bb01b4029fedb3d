"""Adaptive density control: statistics gathered on the device during training, and the
host's decisions from them: where to add points (split) and which to remove (prune).

Statistics per point, summed since the last densification (cl/tet_trace.cl,
``accumulate_point_stats``): the norm of its position gradient in each iteration (where
the model is wrong), the compositing weight it received (what it contributes) and the
number of iterations in which it received any.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TET_EDGES = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])


class PointStats:
    """Per-point statistics on the device: float4 rows (error, weight, seen, 0)."""

    def __init__(self, device, n_points: int, values: np.ndarray | None = None):
        self.device = device
        self.load(np.zeros((n_points, 4), np.float32) if values is None else values)

    def load(self, values: np.ndarray) -> None:
        import pyopencl as cl

        values = np.ascontiguousarray(values, dtype=np.float32).reshape(-1, 4)
        self.n_points = len(values)
        flags = cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR
        host = values if len(values) else np.zeros((1, 4), np.float32)
        self.buffer = cl.Buffer(self.device.context, flags, hostbuf=host)

    def accumulate(self, foam) -> None:
        """Add the gradients of the last backward pass (the foam's gradient buffers)."""
        grads = foam.gradient_buffers(self.device)
        self.device.launch(
            self.device.kernel(
                "point_gradients", "accumulate_point_stats", SH_DEGREE=foam.sh_degree
            ),
            foam.n_points,
            np.int32(foam.n_points),
            grads["points"],
            grads["contribution"],
            self.buffer,
        )

    def read(self) -> np.ndarray:
        import pyopencl as cl

        values = np.empty((max(self.n_points, 1), 4), np.float32)
        cl.enqueue_copy(self.device.queue, values, self.buffer)
        self.device.queue.finish()
        return values[: self.n_points]

    def remap(self, source: np.ndarray) -> None:
        """Row i takes old row source[i] (-1: zeros)."""
        old = self.read()
        new = np.zeros((len(source), 4), np.float32)
        keep = source >= 0
        new[keep] = old[source[keep]]
        self.load(new)

    def reset(self, n_points: int) -> None:
        self.load(np.zeros((n_points, 4), np.float32))


@dataclass
class DensifyPlan:
    keep: np.ndarray  # (N,) bool over the current points
    new_points: np.ndarray  # (M, 3)
    new_density_raw: np.ndarray  # (M,)
    new_sh: np.ndarray  # (M, K, 3)

    @property
    def n_pruned(self) -> int:
        return int((~self.keep).sum())

    @property
    def n_added(self) -> int:
        return len(self.new_points)


def contribution_share(stats: np.ndarray, n_inner: int) -> np.ndarray:
    """Each point's received weight relative to the mean over the inner points."""
    weight = stats[:, 1].astype(np.float64)
    mean = weight[:n_inner].mean() if n_inner else 0.0
    return weight / mean if mean > 0 else np.zeros_like(weight)


def prune_mask(share: np.ndarray, tets: np.ndarray, n_inner: int, threshold: float) -> np.ndarray:
    """True for points to keep. A point goes when its share and those of all its mesh
    neighbours are below ``threshold``: a negligible point next to a visible one may
    still shape the visible one's cells. The shell (rows from n_inner) always stays."""
    low = share < threshold
    neighbour_max = np.zeros(len(share))
    for a, b in TET_EDGES:
        np.maximum.at(neighbour_max, tets[:, a], share[tets[:, b]])
        np.maximum.at(neighbour_max, tets[:, b], share[tets[:, a]])
    prune = low & (neighbour_max < threshold)
    prune[n_inner:] = False
    return ~prune


def split_points(
    points: np.ndarray,
    density_raw: np.ndarray,
    sh: np.ndarray,
    tets: np.ndarray,
    error: np.ndarray,
    n_inner: int,
    count: int,
    rng: np.random.Generator,
    shell_tets: bool = False,
):
    """``count`` new points, one each in distinct tets drawn with probability proportional
    to (mean vertex error) x (cell size, the cube root of its volume), at a uniformly
    random position in the tet; density and SH interpolated there. Tets touching the
    shell (the background) are split only with ``shell_tets``, their size counted as at
    most the largest inner tet's (they span the space out to the shell and would
    otherwise take every draw)."""
    k = sh.shape[1]
    empty = (np.zeros((0, 3)), np.zeros(0), np.zeros((0, k, 3)))
    if count <= 0 or len(tets) == 0:
        return empty
    corners = points[tets].astype(np.float64)
    volume = np.abs(np.linalg.det(corners[:, 1:] - corners[:, :1])) / 6.0
    size = np.cbrt(volume)
    touches_shell = (tets >= n_inner).any(axis=1)
    if shell_tets:
        largest_inner = size[~touches_shell].max() if (~touches_shell).any() else size.max()
        size = np.minimum(size, largest_inner)
    else:
        size[touches_shell] = 0.0
    score = error[tets].mean(axis=1) * size
    candidates = np.nonzero(score > 0)[0]
    if len(candidates) == 0:
        return empty
    count = min(count, len(candidates))
    # Weighted sampling without replacement: the top-k of log(p) + Gumbel noise.
    keys = np.log(score[candidates]) + rng.gumbel(size=len(candidates))
    chosen = candidates[np.argpartition(-keys, count - 1)[:count]]
    chosen.sort()
    lam = rng.dirichlet(np.ones(4), size=count)
    ids = tets[chosen]
    new_points = np.einsum("nk,nkd->nd", lam, points[ids].astype(np.float64))
    new_density = np.einsum("nk,nk->n", lam, density_raw[ids].astype(np.float64))
    new_sh = np.einsum("nk,nkcd->ncd", lam, sh[ids].astype(np.float64))
    return new_points, new_density, new_sh


def cell_radii(points: np.ndarray, adjacency_start: np.ndarray, adjacency: np.ndarray):
    """(farthest Delaunay neighbour [N], its distance [N]): a Voronoi cell's radius
    (points without neighbours: themselves, 0)."""
    n = len(points)
    counts = np.diff(adjacency_start)
    owner = np.repeat(np.arange(n), counts)
    distance = np.linalg.norm(points[adjacency].astype(np.float64) - points[owner], axis=1)
    radius = np.zeros(n)
    np.maximum.at(radius, owner, distance)
    farthest = np.arange(n)
    is_max = distance >= radius[owner]
    farthest[owner[is_max]] = adjacency[is_max]
    return farthest, radius


def split_cells(
    points: np.ndarray,
    density_raw: np.ndarray,
    sh: np.ndarray,
    adjacency_start: np.ndarray,
    adjacency: np.ndarray,
    error: np.ndarray,
    n_inner: int,
    count: int,
    rng: np.random.Generator,
):
    """The Voronoi field's split (after the published method): ``count`` distinct inner
    cells drawn with probability proportional to error x cell radius (the distance to
    the farthest Delaunay neighbour); each gets a new site a quarter of the way to that
    neighbour, moved by a random tenth of that step, with the cell's own (constant)
    density and SH."""
    k = sh.shape[1]
    empty = (np.zeros((0, 3)), np.zeros(0), np.zeros((0, k, 3)))
    if count <= 0 or n_inner == 0:
        return empty
    farthest, radius = cell_radii(points, adjacency_start, adjacency)
    score = error[:n_inner] * radius[:n_inner]
    candidates = np.nonzero(score > 0)[0]
    if len(candidates) == 0:
        return empty
    count = min(count, len(candidates))
    keys = np.log(score[candidates]) + rng.gumbel(size=len(candidates))
    chosen = np.sort(candidates[np.argpartition(-keys, count - 1)[:count]])
    site = points[chosen].astype(np.float64)
    step = 0.25 * (points[farthest[chosen]].astype(np.float64) - site)
    wobble = rng.normal(size=step.shape)
    wobble /= np.maximum(np.linalg.norm(wobble, axis=1, keepdims=True), 1e-12)
    step += 0.1 * np.linalg.norm(step, axis=1, keepdims=True) * wobble
    return (
        site + step,
        density_raw[chosen].astype(np.float64),
        sh[chosen].astype(np.float64),
    )


def count_to_add(current: int, target: int, remaining_steps: int) -> int:
    """Points to add now so that the inner count reaches ``target`` linearly over the
    remaining densification steps (this one included)."""
    return max(0, int(round((target - current) / max(remaining_steps, 1))))
