"""Float64 reference of cl/mesh.cl's inversion test, tests only."""

import numpy as np

EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def inverted_tets(points, tets, tolerance):
    """(T,) bool: tets whose signed volume (det of the edges from vertex 0) is below
    -tolerance x the cube of their root-mean-square edge."""
    corners = np.asarray(points, dtype=np.float64)[np.asarray(tets)]  # (T, 4, 3)
    det = np.linalg.det(corners[:, 1:] - corners[:, :1])
    edges_sq = [np.sum((corners[:, j] - corners[:, i]) ** 2, axis=1) for i, j in EDGES]
    mean_sq = np.mean(edges_sq, axis=0)
    return det < -tolerance * mean_sq**1.5
