"""The Voronoi field (DESIGN.md section 5, the published Radiant Foam model): constant
density and SH per Voronoi cell of the points; a ray walks cell to cell through
bisector planes with the Delaunay neighbours (cl/voronoi_trace.cl). Cells cover all of
space, so every ray starts in the cell of the site nearest its origin."""

from __future__ import annotations

import numpy as np

from .base import Field


class VoronoiField(Field):
    name = "voronoi"
    stage = "voronoi_trace"
    supports_objects = True

    def describe(self, mesh) -> str:
        return f"{len(mesh.points)} cells"

    def upload_topology(self, mesh, upload) -> dict:
        start, neighbours = mesh.adjacency()
        return {"adjacency_start": upload(start), "adjacency": upload(neighbours)}

    def walk_arguments(self, buffers: dict) -> list:
        return [buffers["adjacency_start"], buffers["adjacency"]]

    def locate(self, mesh, positions: np.ndarray) -> np.ndarray:
        return mesh.nearest(positions)

    def outside(self, located: int) -> bool:
        return False  # no outside: the nearest site's cell holds every origin

    def start(self, foam, device, buffers, rays, located_buf, hull_faces, timings, allocate=None,
              located_stride=1):  # fmt: skip
        if located_stride != 1:
            raise ValueError("the Voronoi field's kernels read one located cell per ray")
        return [located_buf]

    def split(self, foam, error, n_inner, count, rng, shell=False):
        """New sites inside large, erroneous cells, with the cell's values
        (split_cells); the shell's cells are never split."""
        start, neighbours = foam.mesh.adjacency()
        return split_cells(
            foam.points, foam.density_raw, foam.sh, start, neighbours, error, n_inner, count, rng
        )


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
