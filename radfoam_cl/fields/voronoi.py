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

    def upload_topology(self, mesh, upload) -> dict:
        start, neighbours = mesh.adjacency()
        return {"adjacency_start": upload(start), "adjacency": upload(neighbours)}

    def walk_arguments(self, buffers: dict) -> list:
        return [buffers["adjacency_start"], buffers["adjacency"]]

    def locate(self, mesh, positions: np.ndarray) -> np.ndarray:
        return mesh.nearest(positions)

    def outside(self, located: int) -> bool:
        return False  # no outside: the nearest site's cell holds every origin

    def start(self, foam, device, buffers, rays, located_buf, hull_faces, timings):
        return [located_buf]

    def split(self, foam, error, n_inner, count, rng, shell=False):
        """New sites inside large, erroneous cells, with the cell's values
        (densify.split_cells); the shell's cells are never split."""
        from ..densify import split_cells

        start, neighbours = foam.mesh.adjacency()
        return split_cells(
            foam.points, foam.density_raw, foam.sh, start, neighbours, error, n_inner, count, rng
        )
