"""Delaunay tetrahedralization and the tables the traversal walks (DESIGN.md section 3).

``tets[T, 4]`` are positively oriented (det[v1-v0, v2-v0, v3-v0] > 0) and
``neighbors[T, 4]`` holds the tet across the face opposite vertex k, -1 on the hull.
The tets come from our own incremental insertion with exact predicates
(tetrahedralize.py: no flat tets, 4-5x faster than qhull). scipy's qhull remains the
fallback should that ever fail; its zero-volume tets on the hull (coplanar hull points,
e.g. the corners of a box face) are dropped, exposing their neighbours' faces as hull
faces; interior zero-volume tets are kept, since the walk only ever crosses them as
zero-length segments and never inverts their matrices.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from .tetrahedralize import TetrahedralizeError, tetrahedralize, vertex_neighbours

# Outward faces of a positively oriented tet, face k opposite vertex k; kernels use the
# same table (FACE_VERTS in cl/tet_trace.cl).
FACE_VERTS = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int32)

# |det| below this fraction of (longest edge)^3 counts as zero volume.
FLAT_TOLERANCE = 1e-9

# Up to this many distinct positions are located one by one (a walk from the nearest
# point, the bounding-box search over our own tets where the walk cannot tell) and
# remembered; more walk in chunks of WALK_CHUNK, and a walk that leaves the hull means
# outside (the hull of a Delaunay mesh is convex). The box search is linear in the tets
# (~40 ms of host time at 32k points on a 2-core Xeon), the walk a few steps from the
# nearest point (~1 ms).
BOX_SEARCH_MAX = 64
WALK_CHUNK = 65536
WALK_MAX_STEPS = 200
WALK_UNDECIDED = -2  # _walk: the box search decides
# Remembered locations per mesh (DelaunayMesh._located) before the memo starts over.
LOCATED_MAX = 4096


@dataclass
class DelaunayMesh:
    tets: np.ndarray  # [T, 4] int32, positively oriented (flat interior tets excepted)
    neighbors: np.ndarray  # [T, 4] int32, -1 on the hull
    hull_faces: np.ndarray  # [H, 4] int32: outward-ordered vertex ids, tet*4 + face
    points: np.ndarray  # [N, 3] float64, the positions the mesh was built on
    _boxes: tuple | None = field(default=None, repr=False, compare=False)
    _tree: object = field(default=None, repr=False, compare=False)
    _incident: np.ndarray | None = field(default=None, repr=False, compare=False)
    _located: dict = field(default_factory=dict, repr=False, compare=False)

    # What a checkpoint stores of the mesh (checkpoint.py), under these names.
    CHECKPOINT_ARRAYS = ("tets", "neighbors")

    def checkpoint_arrays(self) -> dict[str, np.ndarray]:
        return {"tets": self.tets, "neighbors": self.neighbors}

    def matches(self, stored: dict[str, np.ndarray]) -> bool:
        """Whether arrays read from a checkpoint are this mesh's (same points, same
        tetrahedralization)."""
        return np.array_equal(self.tets, stored["tets"])

    def same_tets(self, stored: dict[str, np.ndarray]) -> bool:
        """Whether stored tables hold this mesh's tets, in any order (a checkpoint
        written before session 26 has qhull's order)."""
        return len(self.tets) == len(stored["tets"]) and np.array_equal(
            canonical_tets(self.tets), canonical_tets(stored["tets"])
        )

    def with_tables(self, stored: dict[str, np.ndarray]) -> DelaunayMesh:
        """This mesh's tets in the stored order (same_tets): a resumed run then sums in
        the order the checkpointed one did, bit for bit."""
        return _mesh_from_tables(self.points, stored["tets"], stored["neighbors"])

    def adjacency(self) -> tuple[np.ndarray, np.ndarray]:
        """Delaunay neighbours of every point as CSR (start [N + 1], neighbours [E]),
        int32: the faces of the Voronoi cells (a cell's faces are the bisector planes
        with exactly these points)."""
        return vertex_neighbours(self.tets, len(self.points))

    def nearest(self, positions: np.ndarray) -> np.ndarray:
        """Index of the point nearest each position (whose Voronoi cell holds it)."""
        from scipy.spatial import cKDTree

        if self._tree is None:
            self._tree = cKDTree(self.points)
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        return self._tree.query(positions)[1].astype(np.int32)

    @property
    def n_tets(self) -> int:
        return len(self.tets)

    def locate(self, positions: np.ndarray) -> np.ndarray:
        """Index of the tet containing each position, -1 outside the mesh."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        if len(positions) == 0:
            return np.zeros(0, dtype=np.int32)
        unique, inverse = np.unique(positions, axis=0, return_inverse=True)
        if len(unique) <= BOX_SEARCH_MAX:
            found = self._locate_few(unique)
        else:
            found = np.concatenate(
                [
                    self._walk(unique[i : i + WALK_CHUNK], hull_is_outside=True)
                    for i in range(0, len(unique), WALK_CHUNK)
                ]
            )
            for i in np.nonzero(found == WALK_UNDECIDED)[0]:
                found[i] = self._box_search(unique[i])
        return found[inverse.reshape(-1)].astype(np.int32)

    def _locate_few(self, positions: np.ndarray) -> np.ndarray:
        """locate() of distinct positions by walks (the box search where a walk cannot
        tell), each answer remembered: a trainer locates the same few camera centres
        in every step between two rebuilds (sixteen a step with patches of sixteen
        views), and the mesh never changes once built."""
        keys = [p.tobytes() for p in positions]
        todo = [i for i, key in enumerate(keys) if key not in self._located]
        if todo:
            walked = self._walk(positions[todo])
            for i, tet in zip(todo, walked, strict=True):
                if tet == WALK_UNDECIDED:
                    tet = self._box_search(positions[i])
                if len(self._located) >= LOCATED_MAX:
                    self._located.clear()
                self._located[keys[i]] = int(tet)
        return np.array([self._located[key] for key in keys], dtype=np.int64)

    def _walk(self, positions: np.ndarray, hull_is_outside: bool = False) -> np.ndarray:
        """The tet holding each position (barycentric coordinates >= 0 within
        rounding), found by walking from a tet of the nearest point across, at each
        step, the face behind which the position lies farthest; WALK_UNDECIDED where
        the walk cannot tell (a flat tet, no end within WALK_MAX_STEPS, or the hull
        unless ``hull_is_outside``, when leaving it gives -1).
        In a Delaunay mesh of its points, which this is, such a walk always ends; the
        bound guards rounding. All positions walk together, one step each per round
        (each takes the steps it would take alone)."""
        points = self.points
        if self._incident is None:
            self._incident = np.full(len(points), -1, dtype=np.int64)
            self._incident[self.tets.ravel()] = np.repeat(np.arange(len(self.tets)), 4)
        tet = self._incident[self.nearest(positions)].astype(np.int64)
        result = np.full(len(positions), WALK_UNDECIDED, dtype=np.int64)
        walking = np.nonzero(tet >= 0)[0]
        for _ in range(WALK_MAX_STEPS):
            if len(walking) == 0:
                break
            here = tet[walking]
            corners = np.repeat(points[self.tets[here]][:, None], 5, axis=1)  # [W, 5, 4, 3]
            for k in range(4):
                corners[:, k + 1, k] = positions[walking]
            volumes = _corner_volumes(corners.reshape(-1, 4, 3)).reshape(-1, 5)
            face = np.argmin(volumes[:, 1:], axis=1)
            inside = volumes[np.arange(len(walking)), 1 + face] >= -1e-9 * volumes[:, 0]
            flat = volumes[:, 0] <= 0
            done = ~flat & inside
            result[walking[done]] = here[done]
            onward = ~flat & ~inside
            step_to = self.neighbors[here[onward], face[onward]]
            tet[walking[onward]] = step_to
            if hull_is_outside:
                result[walking[onward][step_to < 0]] = -1
            walking = walking[onward][step_to >= 0]
        return result

    def _box_search(self, position: np.ndarray) -> int:
        """The tet whose bounding box holds ``position`` and whose smallest barycentric
        coordinate there is largest (>= 0 within rounding), else -1. Flat tets never
        contain a point in their interior and are skipped."""
        points = self.points
        if self._boxes is None:
            corners = points[self.tets]
            self._boxes = (corners.min(axis=1), corners.max(axis=1))
        low, high = self._boxes
        candidates = np.nonzero(((low <= position) & (position <= high)).all(axis=1))[0]
        if len(candidates) == 0:
            return -1
        v = points[self.tets[candidates]]  # [K, 4, 3]
        volume = _corner_volumes(v)
        lam = np.empty((len(candidates), 4))
        for k in range(4):
            w = v.copy()
            w[:, k] = position
            lam[:, k] = _corner_volumes(w)
        usable = volume > 0
        lam = np.where(usable[:, None], lam / np.where(usable, volume, 1.0)[:, None], -np.inf)
        best = int(np.argmax(lam.min(axis=1)))
        return int(candidates[best]) if lam[best].min() >= -1e-9 else -1


# The float32 kernels reproduce the float64 reference for foams (and ray origins) with
# coordinates within +-COORDINATE_LIMIT and spanning at least MIN_SPAN (measured at
# 1e-12 .. 1e12 across; at 1e15 the walk's cubic terms overflow, at 1e-20 they
# underflow): outside that, renders would be wrong without a word.
COORDINATE_LIMIT = 1e10
MIN_SPAN = 1e-10


def check_coordinate_range(values: np.ndarray, what: str) -> None:
    largest = float(np.abs(values).max()) if values.size else 0.0
    if largest > COORDINATE_LIMIT:
        raise ValueError(
            f"{what} reach {largest:.3g}: coordinates must lie within +-{COORDINATE_LIMIT:g} "
            "(the float32 kernels are exact there); rescale the scene"
        )


def validate_points(points: np.ndarray) -> np.ndarray:
    """Check points are usable for a Delaunay mesh; ValueError naming the problem."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if len(points) < 4:
        raise ValueError(f"need at least 4 points for a tetrahedral mesh, got {len(points)}")
    points = points.astype(np.float64)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise ValueError(f"{int(bad.sum())} point(s) have non-finite coordinates (NaN or inf)")
    check_coordinate_range(points, "points")
    span = float((points.max(axis=0) - points.min(axis=0)).max())
    if span < MIN_SPAN:
        raise ValueError(
            f"points span only {span:.3g}: a foam must be at least {MIN_SPAN:g} across "
            "(the float32 kernels are exact there); rescale the scene"
        )
    if has_duplicates(points):
        n_unique = len(np.unique(points, axis=0))
        raise ValueError(
            f"{len(points) - n_unique} duplicate point(s): every point must be distinct"
        )
    centred = points - points.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[0] == 0 or singular[2] <= 1e-12 * singular[0]:
        raise ValueError("all points are coplanar (or collinear): the mesh would have no volume")
    return points


# Odd 64-bit multipliers that mix a point's three coordinates into one hash.
_HASH_MULTIPLIERS = np.array(
    [0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64
)


def has_duplicates(points: np.ndarray) -> bool:
    """Whether two of the (N, 3) finite ``points`` are equal. Sorting one hash per point
    takes ~1 ms at 32k points where np.unique of the rows takes ~40 ms (it ran twice
    per mesh rebuild); equal hashes are settled exactly."""
    # + 0.0 turns -0.0 into 0.0, the one pair of equal floats with different bits.
    rows = np.ascontiguousarray(np.asarray(points, dtype=np.float64) + 0.0)
    keys = rows.view(np.uint64).reshape(-1, 3)
    # Folding the high half in first: float32 positions (what a trainer has) leave the
    # low 29 bits of each float64 zero, and a product's low bits depend only on its
    # factors' low bits, so the hash was 35 bits wide and 1M points found ~15 equal
    # hashes, sending every rebuild to np.unique (1.3 s at 1M points).
    keys = keys ^ (keys >> np.uint64(32))
    mixed = keys * _HASH_MULTIPLIERS
    hashes = np.sort(mixed[:, 0] ^ mixed[:, 1] ^ mixed[:, 2])
    if not (hashes[1:] == hashes[:-1]).any():
        return False
    return len(np.unique(rows, axis=0)) < len(rows)


def _edge_volumes(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """det[a, b, c] of (K, 3) edge vectors, by cofactors: 3-4x faster than
    np.linalg.det on (K, 3, 3) stacks, which factorizes each one."""
    ax, ay, az = a.T
    bx, by, bz = b.T
    cx, cy, cz = c.T
    return ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)


def _corner_volumes(v: np.ndarray) -> np.ndarray:
    """det[v1 - v0, v2 - v0, v3 - v0] of (K, 4, 3) corners (6x the signed volume)."""
    return _edge_volumes(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], v[:, 3] - v[:, 0])


def _volumes_and_flat(points: np.ndarray, simplices: np.ndarray):
    """(T,) signed volumes (6x) of ``simplices`` and whether each is flat: |volume| at
    most FLAT_TOLERANCE times the cube of its longest edge."""
    v = points[simplices]
    a, b, c = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], v[:, 3] - v[:, 0]
    volumes = _edge_volumes(a, b, c)
    longest_sq = np.maximum.reduce(
        [np.einsum("ij,ij->i", e, e) for e in (a, b, c, b - a, c - a, c - b)]
    )
    return volumes, np.abs(volumes) <= FLAT_TOLERANCE * longest_sq**1.5


def build_mesh(points: np.ndarray) -> DelaunayMesh:
    points = validate_points(points)
    try:
        tets, neighbors = tetrahedralize(points)
    except TetrahedralizeError as exc:
        warnings.warn(f"{exc}; using scipy's qhull instead", RuntimeWarning, stacklevel=2)
        tets, neighbors = _qhull_tables(points)
    return _mesh_from_tables(points, tets, neighbors)


def _mesh_from_tables(points, tets, neighbors) -> DelaunayMesh:
    hull_tet, hull_face = np.nonzero(neighbors < 0)
    hull_verts = np.take_along_axis(tets[hull_tet], FACE_VERTS[hull_face], axis=1)
    hull_faces = np.column_stack([hull_verts, hull_tet * 4 + hull_face]).astype(np.int32)
    return DelaunayMesh(
        tets=np.ascontiguousarray(tets, dtype=np.int32),
        neighbors=np.ascontiguousarray(neighbors, dtype=np.int32),
        hull_faces=np.ascontiguousarray(hull_faces),
        points=points,
    )


def canonical_tets(tets: np.ndarray) -> np.ndarray:
    """The same tets named the same way whatever order a triangulator wrote them in:
    each row's vertex ids ascending, rows in lexicographic order (int64). Comparing
    meshes (same_tets) and random draws over tets (fields/tet.py split_points) then
    depend on the mesh, not on how it was built: our triangulator and the qhull
    fallback give the same tets in different orders."""
    rows = np.sort(np.asarray(tets, dtype=np.int64), axis=1)
    return rows[np.lexsort(rows.T[::-1])]


def _qhull_tables(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """tets and neighbours from scipy's qhull: oriented, flat hull tets dropped."""
    from scipy.spatial import Delaunay, QhullError

    try:
        delaunay = Delaunay(points)
    except QhullError as exc:
        raise ValueError(f"Delaunay tetrahedralization failed: {str(exc).splitlines()[0]}") from exc
    simplices = delaunay.simplices.astype(np.int64).copy()
    neighbors = delaunay.neighbors.astype(np.int64).copy()

    volumes, flat = _volumes_and_flat(points, simplices)
    negative = volumes < 0
    simplices[negative, 0], simplices[negative, 1] = (
        simplices[negative, 1].copy(),
        simplices[negative, 0].copy(),
    )
    neighbors[negative, 0], neighbors[negative, 1] = (
        neighbors[negative, 1].copy(),
        neighbors[negative, 0].copy(),
    )

    keep = _drop_flat_hull_tets(neighbors, flat)
    qhull_to_tet = np.full(len(simplices), -1, dtype=np.int64)
    qhull_to_tet[keep] = np.arange(int(keep.sum()))
    nb = neighbors[keep]
    nb = np.where(nb >= 0, qhull_to_tet[np.maximum(nb, 0)], -1)
    return simplices[keep], nb


def _drop_flat_hull_tets(neighbors: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Keep-mask after repeatedly removing flat tets that touch the hull."""
    keep = np.ones(len(neighbors), dtype=bool)
    while True:
        on_hull = (neighbors < 0) | ~keep[np.maximum(neighbors, 0)]
        drop = keep & flat & on_hull.any(axis=1)
        if not drop.any():
            return keep
        keep &= ~drop
