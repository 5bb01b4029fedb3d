"""Delaunay tetrahedralization by incremental insertion (Bowyer-Watson), compiled by numba.

Why our own: scipy's qhull took ~84 s for 1M points here (issue 10 asks for <= 10 s), and
the fast triangulators on PyPI are GPL/AGPL (CGAL, TetGen) or do not expose the tets.

How it works (the textbook algorithm; no code from elsewhere):
- Points are inserted in rounds (a random half of them last, a quarter before, ...),
  each round in Morton order: each walk starts near its point, and each stage is a
  uniform sample of the whole, so the cavities stay small (insertion_order).
- The triangulation is closed by one *infinite vertex* (index N): every hull face has a
  "ghost" tet made of the face and the infinite vertex, so a point outside the hull is
  inserted exactly like one inside, and there is no bounding super-tetrahedron whose
  far corners would cost the predicates their precision.
- Inserting p: walk to the tet holding it (or to a ghost whose hull face it lies beyond),
  grow the cavity of tets whose circumsphere holds p strictly, replace it by p joined to
  the cavity's boundary faces. Every new tet is a cavity tet with one vertex replaced by
  p, so it keeps that tet's orientation.
- Predicates are exact: a float64 determinant whose magnitude exceeds a bound on its
  rounding error (Shewchuk's static filter, doubled) decides; otherwise Python's integers
  evaluate the determinant exactly (rare: near-degenerate point sets such as points on a
  sphere). With exact predicates and the strict conflict test, no flat tet can arise
  (a point on a boundary face's plane is in one neighbour's circumsphere exactly when it
  is in the other's), and the result is Delaunay; it is the Delaunay tetrahedralization
  qhull returns wherever that is unique (a test compares them).

Orientation conventions are DESIGN.md's: det[v1-v0, v2-v0, v3-v0] > 0, face k opposite
vertex k with the outward vertex order FACE_VERTS. A ghost tet is positively oriented
when its finite face, in FACE_VERTS order, has the hull's inside on its positive side.
"""

from __future__ import annotations

import numpy as np
from numba import njit, objmode

# Status codes of _tetrahedralize.
OK = 0
DUPLICATE_POINT = 1  # a point lies on an existing vertex (validate_points excludes it)
FLAT_START = 2  # no four points span a volume
INCONSISTENT = 3  # a walk without end or a face without neighbour: a bug (exact predicates)

_EPSILON = 2.0**-53
# Shewchuk's static error bounds for the first-stage determinants, doubled for margin.
_ORIENT_BOUND = 2.0 * (7.0 + 56.0 * _EPSILON) * _EPSILON
_INSPHERE_BOUND = 2.0 * (16.0 + 224.0 * _EPSILON) * _EPSILON


def _integers(values):
    """The floats as integers over one common power-of-two denominator (exact)."""
    ratios = [float(v).as_integer_ratio() for v in values]
    denominator = max(d for _, d in ratios)
    return [n * (denominator // d) for n, d in ratios]


def _det3(a, b, c):
    return (
        a[0] * (b[1] * c[2] - b[2] * c[1])
        - a[1] * (b[0] * c[2] - b[2] * c[0])
        + a[2] * (b[0] * c[1] - b[1] * c[0])
    )


def _sign(value) -> int:
    return (value > 0) - (value < 0)


def exact_orient(coordinates) -> int:
    """Sign of det[b-a, c-a, d-a] for the 12 floats a, b, c, d, exactly."""
    v = _integers(coordinates)
    a, b, c, d = v[0:3], v[3:6], v[6:9], v[9:12]
    return _sign(
        _det3(
            [b[i] - a[i] for i in range(3)],
            [c[i] - a[i] for i in range(3)],
            [d[i] - a[i] for i in range(3)],
        )
    )


def exact_insphere(coordinates) -> int:
    """Sign of the lifted determinant of a, b, c, d relative to e (15 floats), exactly,
    with the sign convention of _insphere."""
    v = _integers(coordinates)
    e = v[12:15]
    rows = []
    for k in range(4):
        x = [v[3 * k + i] - e[i] for i in range(3)]
        rows.append(x + [x[0] * x[0] + x[1] * x[1] + x[2] * x[2]])
    return _sign(_lifted_det(rows))


def _lifted_det(rows):
    """-det of the 4x4 [x y z |x|^2] rows expanded along the last column: positive when
    the fifth point is inside the sphere of a positively oriented tet."""
    a, b, c, d = rows
    return (
        a[3] * _det3(b, c, d)
        - b[3] * _det3(a, c, d)
        + c[3] * _det3(a, b, d)
        - d[3] * _det3(a, b, c)
    )


# No numba runtime (_nrt=False): these functions allocate nothing, and without it
# numba cannot wrap array accesses in atomic reference counting, which took 41% of the
# time while arrays were reassigned in the insertion loop and 23% once they were not.
_JIT = dict(cache=True, nogil=True, _nrt=False)


@njit(**_JIT)
def _orient(points, a, b, c, d):
    """Sign of det[b-a, c-a, d-a]: > 0 when d is on the positive side of (a, b, c)."""
    ax, ay, az = points[a, 0], points[a, 1], points[a, 2]
    bx, by, bz = points[b, 0] - ax, points[b, 1] - ay, points[b, 2] - az
    cx, cy, cz = points[c, 0] - ax, points[c, 1] - ay, points[c, 2] - az
    dx, dy, dz = points[d, 0] - ax, points[d, 1] - ay, points[d, 2] - az
    m1, m2, m3 = cy * dz - cz * dy, cx * dz - cz * dx, cx * dy - cy * dx
    det = bx * m1 - by * m2 + bz * m3
    # First a cheaper bound on the permanent (each of its 6 terms is at most the
    # product of the columns' largest magnitudes); it nearly always decides.
    mx = max(abs(bx), abs(cx), abs(dx))
    my = max(abs(by), abs(cy), abs(dy))
    mz = max(abs(bz), abs(cz), abs(dz))
    if abs(det) > 6.0 * _ORIENT_BOUND * (mx * my * mz):
        return 1 if det > 0 else -1
    permanent = (
        abs(bx) * (abs(cy * dz) + abs(cz * dy))
        + abs(by) * (abs(cx * dz) + abs(cz * dx))
        + abs(bz) * (abs(cx * dy) + abs(cy * dx))
    )
    if det > _ORIENT_BOUND * permanent:
        return 1
    if -det > _ORIENT_BOUND * permanent:
        return -1
    return _orient_exactly(points, a, b, c, d)


# nogil=False: the objmode block takes the GIL anyway (numba warns otherwise).
@njit(cache=True, _nrt=False)
def _orient_exactly(points, a, b, c, d):
    # Only floats cross into Python (arrays would need numba's reference counting).
    ax, ay, az = points[a, 0], points[a, 1], points[a, 2]
    bx, by, bz = points[b, 0], points[b, 1], points[b, 2]
    cx, cy, cz = points[c, 0], points[c, 1], points[c, 2]
    dx, dy, dz = points[d, 0], points[d, 1], points[d, 2]
    with objmode(sign="int64"):
        sign = exact_orient((ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz))
    return sign


@njit(**_JIT)
def _insphere(points, a, b, c, d, e):
    """> 0 when e is strictly inside the circumsphere of the positively oriented tet
    (a, b, c, d), < 0 outside, 0 on it."""
    ex, ey, ez = points[e, 0], points[e, 1], points[e, 2]
    ax, ay, az = points[a, 0] - ex, points[a, 1] - ey, points[a, 2] - ez
    bx, by, bz = points[b, 0] - ex, points[b, 1] - ey, points[b, 2] - ez
    cx, cy, cz = points[c, 0] - ex, points[c, 1] - ey, points[c, 2] - ez
    dx, dy, dz = points[d, 0] - ex, points[d, 1] - ey, points[d, 2] - ez
    aw = ax * ax + ay * ay + az * az
    bw = bx * bx + by * by + bz * bz
    cw = cx * cx + cy * cy + cz * cz
    dw = dx * dx + dy * dy + dz * dz
    # 2x2 minors of the xy columns, shared by the four 3x3 cofactors.
    ab, ac, ad = ax * by - bx * ay, ax * cy - cx * ay, ax * dy - dx * ay
    bc, bd, cd = bx * cy - cx * by, bx * dy - dx * by, cx * dy - dx * cy
    # det3 of rows (x y z) as z-weighted 2x2 minors: det(p,q,r) = pz*qr - qz*pr + rz*pq.
    bcd = bz * cd - cz * bd + dz * bc
    acd = az * cd - cz * ad + dz * ac
    abd = az * bd - bz * ad + dz * ab
    abc = az * bc - bz * ac + cz * ab
    det = aw * bcd - bw * acd + cw * abd - dw * abc
    # The cheaper bound first, as in _orient: 4 rows x 6 terms of the permanent.
    mx = max(abs(ax), abs(bx), abs(cx), abs(dx))
    my = max(abs(ay), abs(by), abs(cy), abs(dy))
    mz = max(abs(az), abs(bz), abs(cz), abs(dz))
    mw = max(aw, bw, cw, dw)
    if abs(det) > 24.0 * _INSPHERE_BOUND * (mw * mx * my * mz):
        return 1 if det > 0 else -1
    abs_ab, abs_ac, abs_ad = (
        abs(ax * by) + abs(bx * ay),
        abs(ax * cy) + abs(cx * ay),
        abs(ax * dy) + abs(dx * ay),
    )
    abs_bc, abs_bd, abs_cd = (
        abs(bx * cy) + abs(cx * by),
        abs(bx * dy) + abs(dx * by),
        abs(cx * dy) + abs(dx * cy),
    )
    permanent = (
        aw * (abs(bz) * abs_cd + abs(cz) * abs_bd + abs(dz) * abs_bc)
        + bw * (abs(az) * abs_cd + abs(cz) * abs_ad + abs(dz) * abs_ac)
        + cw * (abs(az) * abs_bd + abs(bz) * abs_ad + abs(dz) * abs_ab)
        + dw * (abs(az) * abs_bc + abs(bz) * abs_ac + abs(cz) * abs_ab)
    )
    if det > _INSPHERE_BOUND * permanent:
        return 1
    if -det > _INSPHERE_BOUND * permanent:
        return -1
    return _insphere_exactly(points, a, b, c, d, e)


@njit(cache=True, _nrt=False)
def _insphere_exactly(points, a, b, c, d, e):
    ax, ay, az = points[a, 0], points[a, 1], points[a, 2]
    bx, by, bz = points[b, 0], points[b, 1], points[b, 2]
    cx, cy, cz = points[c, 0], points[c, 1], points[c, 2]
    dx, dy, dz = points[d, 0], points[d, 1], points[d, 2]
    ex, ey, ez = points[e, 0], points[e, 1], points[e, 2]
    with objmode(sign="int64"):
        sign = exact_insphere((ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, ex, ey, ez))
    return sign


# FACE_VERTS (fields/delaunay.py), here as a constant numba compiles in.
_FACE_SLOTS = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


@njit(**_JIT)
def _face(tet_vertices, t, k):
    """Vertices of face k of tet t in outward order (FACE_VERTS)."""
    return (
        tet_vertices[t, _FACE_SLOTS[k, 0]],
        tet_vertices[t, _FACE_SLOTS[k, 1]],
        tet_vertices[t, _FACE_SLOTS[k, 2]],
    )


@njit(**_JIT)
def _infinite_slot(tet_vertices, t, infinite):
    for k in range(4):
        if tet_vertices[t, k] == infinite:
            return k
    return -1


@njit(**_JIT)
def _in_conflict(points, tet_vertices, tet_neighbors, t, p, infinite):
    """Whether p is strictly inside tet t's circumsphere; for a ghost, strictly beyond
    its hull face, or on that face's plane and inside its circumcircle (which is where
    the finite neighbour's circumsphere meets the plane)."""
    j = _infinite_slot(tet_vertices, t, infinite)
    if j < 0:
        return (
            _insphere(
                points,
                tet_vertices[t, 0],
                tet_vertices[t, 1],
                tet_vertices[t, 2],
                tet_vertices[t, 3],
                p,
            )
            > 0
        )
    a, b, c = _face(tet_vertices, t, j)
    side = _orient(points, a, b, c, p)
    if side != 0:
        return side < 0
    u = tet_neighbors[t, j]
    return (
        _insphere(
            points,
            tet_vertices[u, 0],
            tet_vertices[u, 1],
            tet_vertices[u, 2],
            tet_vertices[u, 3],
            p,
        )
        > 0
    )


@njit(**_JIT)
def _face_slot(k, e):
    """Slot of the e-th vertex (0..2) of face k in FACE_VERTS order."""
    return _FACE_SLOTS[k, e]


@njit(**_JIT)
def _link_new(
    tet_neighbors,
    tet_vertices,
    new_tets,
    slot_of_p,
    n_new,
    stamp,
    local_id,
    local_stamp,
    edge_owner,
):
    """Neighbours among the tets just made around a new point p. Their faces opposite p
    (the cavity's boundary faces, in FACE_VERTS order, outward) form a closed,
    consistently oriented surface: the new tet on face (a, b, c) neighbours, across
    its face (p, a, b), the new tet whose boundary face has the directed edge b -> a.
    The boundary's vertices get small local numbers, so an edge is a cell of
    ``edge_owner`` [L, L] int64 (tet * 4 + slot), written before it is read: no hash,
    nothing to clear. ``local_id``, ``local_stamp`` [N + 1] int64 (the infinite vertex
    too; _insert checks beforehand that the boundary's vertices fit, by Euler's formula).
    Returns False if they do not or the surface is not closed (a bug)."""
    size = len(edge_owner)
    n_local = 0
    for i in range(n_new):
        t = new_tets[i]
        k = slot_of_p[i]
        for e in range(3):
            v = tet_vertices[t, _face_slot(k, e)]
            if local_stamp[v] != stamp:
                if n_local == size:
                    return False
                local_stamp[v] = stamp
                local_id[v] = n_local
                n_local += 1
    for i in range(n_new):
        t = new_tets[i]
        k = slot_of_p[i]
        for e in range(3):
            a = local_id[tet_vertices[t, _face_slot(k, e)]]
            b = local_id[tet_vertices[t, _face_slot(k, (e + 1) % 3)]]
            edge_owner[a, b] = 4 * t + _face_slot(k, (e + 2) % 3)
    for i in range(n_new):
        t = new_tets[i]
        k = slot_of_p[i]
        for e in range(3):
            va = tet_vertices[t, _face_slot(k, e)]
            vb = tet_vertices[t, _face_slot(k, (e + 1) % 3)]
            other = edge_owner[local_id[vb], local_id[va]]
            u = other >> 2
            # The cell may hold an earlier insertion's tet if the surface is not closed.
            if u < 0 or u >= len(tet_vertices):
                return False
            hits = 0
            for s in range(4):
                w = tet_vertices[u, s]
                hits += (w == va) + (w == vb)
            if hits != 2:
                return False
            tet_neighbors[t, _face_slot(k, (e + 2) % 3)] = u
    return True


@njit(**_JIT)
def _first_tet(points):
    """Four points spanning a volume, the first ones that do, or (-1, ...) when all
    points are coplanar."""
    n = len(points)
    for i2 in range(2, n):
        for i3 in range(i2 + 1, n):
            if _orient(points, 0, 1, i2, i3) != 0:
                return 0, 1, i2, i3
        # point 1 may lie on the line through point 0 and every later point; rare
        # enough to try the next pair without cleverness
    return -1, -1, -1, -1


@njit(**_JIT)
def _start(
    points,
    first,
    tet_vertices,
    tet_neighbors,
    new_tets,
    slot_of_p,
    local_id,
    local_stamp,
    edge_owner,
):
    """The first tet (slot 0) and its four ghosts (slots 1-4)."""
    infinite = len(points)
    v = first  # the caller's copy
    if _orient(points, v[0], v[1], v[2], v[3]) < 0:
        v[0], v[1] = v[1], v[0]
    for k in range(4):
        tet_vertices[0, k] = v[k]
    for k in range(4):
        ghost = 1 + k
        for s in range(4):
            tet_vertices[ghost, s] = v[s]
        tet_vertices[ghost, k] = infinite
        # Two vertices swapped: the shared face seen from the other side.
        s1, s2 = (k + 1) % 4, (k + 2) % 4
        tet_vertices[ghost, s1], tet_vertices[ghost, s2] = v[s2], v[s1]
        tet_neighbors[0, k] = ghost
        tet_neighbors[ghost, k] = 0
        new_tets[k] = ghost
        slot_of_p[k] = k
    _link_new(
        tet_neighbors, tet_vertices, new_tets, slot_of_p, 4, 0, local_id, local_stamp, edge_owner
    )


# _insert's state, an int64 array: the next point, the free-stack depth, the slots in
# use, the tet to start the next walk from, the last stamp used (one per attempt at a
# point: a point retried after its arrays grew must not meet its first attempt's marks).
NEXT, N_FREE, N_USED, LAST, STAMP = 0, 1, 2, 3, 4
# _insert's returns besides the statuses: it stopped for more room.
NEED_TETS = -1
NEED_SCRATCH = -2


@njit(**_JIT)
def _insert(
    points,
    inserted,
    state,
    tet_vertices,
    tet_neighbors,
    mark,
    free,
    cavity,
    boundary,
    new_tets,
    slot_of_p,
    local_id,
    local_stamp,
    edge_owner,
):
    """Insert points state[NEXT].. in index order, skipping ``inserted`` ones. No
    array is reassigned here (see _JIT).
    When the tets or the scratch arrays run out, returns NEED_TETS or NEED_SCRATCH
    before touching the mesh for that point; the caller grows them and calls again.

    points [N, 3] float64; inserted [N] bool; tet_vertices, tet_neighbors [C, 4]
    int32 (-1 vertex 0: free slot; vertex N: the infinite vertex); mark [C]
    int32 (2 stamp + 1: in the cavity of the insertion with that stamp; 2 stamp: tested
    by it and not in conflict; one array, so that the cavity's search reads one
    word per tet); free [C] int64
    stack of free slots; cavity [S] int64; boundary [S, 2] int64 (cavity tet, face);
    new_tets, slot_of_p [S] int64; local_id, local_stamp [N + 1] int64 and edge_owner
    [L, L] int64: _link_new's."""
    n = len(points)
    infinite = n
    capacity = len(tet_vertices)
    scratch = len(cavity)
    n_free = state[N_FREE]
    n_used = state[N_USED]
    last = state[LAST]
    for p in range(state[NEXT], n):
        if inserted[p]:
            continue
        state[STAMP] += 1
        stamp = state[STAMP]
        state[NEXT] = p
        state[N_FREE] = n_free
        state[N_USED] = n_used
        state[LAST] = last

        # Visibility walk from the last new tet; ends in a tet holding p or at a
        # ghost whose hull face p lies beyond. Delaunay meshes have no walk cycles.
        t = last
        came_from = -1
        steps = 0
        while True:
            if _infinite_slot(tet_vertices, t, infinite) >= 0:
                break
            moved = False
            for k in range(4):
                u = tet_neighbors[t, k]
                if u == came_from:
                    continue
                a, b, c = _face(tet_vertices, t, k)
                if _orient(points, a, b, c, p) > 0:
                    came_from = t
                    t = u
                    moved = True
                    break
            if not moved:
                break
            steps += 1
            if steps > n_used + 16:
                return INCONSISTENT
        if not _in_conflict(points, tet_vertices, tet_neighbors, t, p, infinite):
            return DUPLICATE_POINT

        # The cavity: every tet connected to t whose circumsphere holds p.
        in_cavity = 2 * stamp + 1
        mark[t] = in_cavity
        cavity[0] = t
        n_cavity = 1
        n_boundary = 0
        i = 0
        while i < n_cavity:
            c = cavity[i]
            i += 1
            for k in range(4):
                u = tet_neighbors[c, k]
                if mark[u] == in_cavity:
                    continue
                if mark[u] != in_cavity - 1:
                    mark[u] = in_cavity - 1
                    if _in_conflict(points, tet_vertices, tet_neighbors, u, p, infinite):
                        mark[u] = in_cavity
                        if n_cavity == scratch:
                            return NEED_SCRATCH
                        cavity[n_cavity] = u
                        n_cavity += 1
                        continue
                if n_boundary == scratch:
                    return NEED_SCRATCH
                boundary[n_boundary, 0] = c
                boundary[n_boundary, 1] = k
                n_boundary += 1
        if n_used + n_boundary > capacity + n_free:
            return NEED_TETS
        if n_boundary // 2 + 2 > len(edge_owner):  # the boundary's vertices (Euler)
            return NEED_SCRATCH

        # One new tet per boundary face: the cavity tet with p in the face's
        # opposite slot (the same orientation, p being on that vertex's side).
        for b in range(n_boundary):
            c, k = boundary[b, 0], boundary[b, 1]
            if n_free > 0:
                n_free -= 1
                t = free[n_free]
            else:
                t = n_used
                n_used += 1
            mark[t] = 0
            for s in range(4):
                tet_vertices[t, s] = tet_vertices[c, s]
            tet_vertices[t, k] = p
            u = tet_neighbors[c, k]
            tet_neighbors[t, k] = u
            for s in range(4):
                if tet_neighbors[u, s] == c:
                    tet_neighbors[u, s] = t
            new_tets[b] = t
            slot_of_p[b] = k
        if not _link_new(
            tet_neighbors,
            tet_vertices,
            new_tets,
            slot_of_p,
            n_boundary,
            stamp,
            local_id,
            local_stamp,
            edge_owner,
        ):
            return INCONSISTENT
        for i in range(n_cavity):
            c = cavity[i]
            tet_vertices[c, 0] = -1
            free[n_free] = c
            n_free += 1
        inserted[p] = True
        last = -1
        for b in range(n_boundary):
            t = new_tets[b]
            if _infinite_slot(tet_vertices, t, infinite) < 0:
                last = t
                break
        if last < 0:
            t = new_tets[0]
            last = tet_neighbors[t, _infinite_slot(tet_vertices, t, infinite)]
    state[NEXT] = n
    state[N_FREE] = n_free
    state[N_USED] = n_used
    state[LAST] = last
    return OK


@njit(cache=True, nogil=True)
def _finite_tets(tet_vertices, tet_neighbors, n_used, infinite):
    """The finite tets compacted, [T, 4] int32 each, in slot order; faces towards
    ghosts -1."""
    index_of = np.full(n_used, -1, np.int64)
    count = 0
    for t in range(n_used):
        if tet_vertices[t, 0] >= 0 and _infinite_slot(tet_vertices, t, infinite) < 0:
            index_of[t] = count
            count += 1
    tets = np.empty((count, 4), np.int32)
    neighbors = np.empty((count, 4), np.int32)
    for t in range(n_used):
        i = index_of[t]
        if i < 0:
            continue
        for s in range(4):
            tets[i, s] = tet_vertices[t, s]
            neighbors[i, s] = index_of[tet_neighbors[t, s]]
    return tets, neighbors


@njit(cache=True, nogil=True)
def _spread(x):
    """x's low 21 bits with two zero bits inserted between each (uint64)."""
    x &= np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    return (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)


@njit(cache=True, nogil=True)
def _cell_code(x, y, z, low, span, cells):
    """Morton code of (x, y, z) on a grid of ``cells`` per axis over [low, low + span]."""
    code = np.uint64(0)
    for axis, value in enumerate((x, y, z)):
        cell = np.uint64(max(0.0, (value - low[axis]) / span[axis] * cells))
        code |= _spread(cell) << np.uint64(axis)
    return code


@njit(cache=True, nogil=True)
def _morton_codes(points, low, span, cells):
    codes = np.empty(len(points), np.uint64)
    for i in range(len(points)):
        codes[i] = _cell_code(points[i, 0], points[i, 1], points[i, 2], low, span, cells)
    return codes


@njit(cache=True, nogil=True)
def _centroid_codes(points, tets, low, span, cells):
    """Morton code of each tet's centroid."""
    codes = np.empty(len(tets), np.uint64)
    for t in range(len(tets)):
        a, b, c, d = tets[t, 0], tets[t, 1], tets[t, 2], tets[t, 3]
        x = 0.25 * (points[a, 0] + points[b, 0] + points[c, 0] + points[d, 0])
        y = 0.25 * (points[a, 1] + points[b, 1] + points[c, 1] + points[d, 1])
        z = 0.25 * (points[a, 2] + points[b, 2] + points[c, 2] + points[d, 2])
        codes[t] = _cell_code(x, y, z, low, span, cells)
    return codes


@njit(cache=True, nogil=True)
def _permuted(tets, neighbors, order):
    """tets[order] and neighbours renumbered to match."""
    position = np.empty(len(order), np.int64)
    for i in range(len(order)):
        position[order[i]] = i
    out_tets = np.empty_like(tets)
    out_neighbors = np.empty_like(neighbors)
    for i in range(len(order)):
        t = order[i]
        for s in range(4):
            out_tets[i, s] = tets[t, s]
            u = neighbors[t, s]
            out_neighbors[i, s] = position[u] if u >= 0 else -1
    return out_tets, out_neighbors


def _spatially_sorted(points, tets, neighbors):
    """The tets in Morton order of their centroids, so that a ray's next tet is often
    near it in memory. Measured on the forward kernel (bench_render, 100k points, each
    alternated twice): 50-55 M tet-steps/s against 47-51 in the order the insertions
    left them and 49-51 ordered by their last-inserted vertex; outside the foam 38-44
    against 33-39 and 36-37."""
    low, span = _grid(points)
    codes = _centroid_codes(points, tets, low, span, float(2**MORTON_BITS - 1))
    return _permuted(tets, neighbors, np.argsort(codes))


# Bits per axis of the insertion order's Morton codes (3 x 21 = 63 bits).
MORTON_BITS = 21


def _grid(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Morton grid's corner and extent: the points' bounding box (a flat axis gets
    a tiny extent, as its cells then are all 0)."""
    low = points.min(axis=0)
    return low, np.maximum(points.max(axis=0) - low, 1e-12)


def morton_codes(points: np.ndarray, bits: int = MORTON_BITS) -> np.ndarray:
    """Morton codes (3 ``bits`` each, at most 21) of the (N, 3) points over their
    bounding box; train.morton_order sorts the inner points by them (10 bits)."""
    points = np.ascontiguousarray(points, np.float64)
    low, span = _grid(points)
    return _morton_codes(points, low, span, float(2**bits - 1))


# Seed of the insertion order's rounds: fixed, so that a point set always gives the same
# tets (runs and resumes are bit-identical).
ORDER_SEED = 0x5EED


def insertion_order(points: np.ndarray) -> np.ndarray:
    """A biased randomized insertion order (BRIO): rounds of a random half, quarter, ...
    of the points, each round in Morton order. Morton order alone keeps each walk short
    but fills space region by region, so every insertion met a cavity of big tets
    reaching to the unfilled regions (29 tets on average at 100k uniform points, 1.8 s);
    random rounds keep each stage a uniform sample of the whole, so cavities stay
    small, while the Morton order within a round keeps the walks short."""
    n = len(points)
    rank = np.random.default_rng(ORDER_SEED).permutation(n)
    # A point's round: 0 for the first of the random order, then 1, 1, 2, 2, 2, 2, ...
    rounds = np.ceil(np.log2(rank + 1.0)).astype(np.uint64)
    return np.lexsort((morton_codes(points), rounds)).astype(np.int64)


class TetrahedralizeError(ValueError):
    pass


_STATUS_TEXT = {
    DUPLICATE_POINT: "two points coincide",
    FLAT_START: "all points are coplanar",
    INCONSISTENT: "the insertion lost its way (a bug: please report it)",
}


def _grown(array: np.ndarray, rows: int, fill: int) -> np.ndarray:
    bigger = np.full((rows,) + array.shape[1:], fill, array.dtype)
    bigger[: len(array)] = array
    return bigger


def _tetrahedralize(
    points: np.ndarray, capacity: int | None = None, scratch: int = 256
) -> tuple[int, np.ndarray, np.ndarray]:
    """Delaunay tets of distinct ``points`` [N, 3] float64 inserted in index order:
    (status, tets, neighbors). ``capacity`` (tet slots) and ``scratch`` (cavity size)
    are where the arrays start; they grow as needed (tests start them small)."""
    n = len(points)
    first = _first_tet(points)
    if first[0] < 0:
        return FLAT_START, np.zeros((0, 4), np.int32), np.zeros((0, 4), np.int32)
    # About 6.7 tets per point in the end (uniform points); the cavities' churn reuses
    # freed slots, so this rarely grows.
    if capacity is None:
        capacity = 7 * n + 64
    tet_vertices = np.full((capacity, 4), -1, np.int32)
    tet_neighbors = np.full((capacity, 4), -1, np.int32)
    mark = np.zeros(capacity, np.int32)
    free = np.zeros(capacity, np.int64)
    cavity = np.zeros(scratch, np.int64)
    boundary = np.zeros((scratch, 2), np.int64)
    new_tets = np.zeros(scratch, np.int64)
    slot_of_p = np.zeros(scratch, np.int64)
    local_id = np.zeros(n + 1, np.int64)
    local_stamp = np.full(n + 1, -1, np.int64)  # _start's stamp is 0, _insert's from 1
    edge_owner = np.zeros((scratch // 2 + 2, scratch // 2 + 2), np.int64)
    _start(
        points,
        np.array(first, np.int64),
        tet_vertices,
        tet_neighbors,
        new_tets,
        slot_of_p,
        local_id,
        local_stamp,
        edge_owner,
    )
    inserted = np.zeros(n, dtype=bool)
    inserted[list(first)] = True
    state = np.array([0, 0, 5, 0, 0], np.int64)
    while True:
        status = _insert(
            points,
            inserted,
            state,
            tet_vertices,
            tet_neighbors,
            mark,
            free,
            cavity,
            boundary,
            new_tets,
            slot_of_p,
            local_id,
            local_stamp,
            edge_owner,
        )
        if status == NEED_TETS:
            capacity *= 2
            tet_vertices = _grown(tet_vertices, capacity, -1)
            tet_neighbors = _grown(tet_neighbors, capacity, -1)
            mark = _grown(mark, capacity, 0)
            free = _grown(free, capacity, 0)
        elif status == NEED_SCRATCH:
            scratch *= 2
            cavity = _grown(cavity, scratch, 0)
            boundary = _grown(boundary, scratch, 0)
            new_tets = _grown(new_tets, scratch, 0)
            slot_of_p = _grown(slot_of_p, scratch, 0)
            edge_owner = np.zeros((scratch // 2 + 2, scratch // 2 + 2), np.int64)
        elif status != OK:
            return status, np.zeros((0, 4), np.int32), np.zeros((0, 4), np.int32)
        else:
            tets, neighbors = _finite_tets(tet_vertices, tet_neighbors, state[N_USED], n)
            return OK, tets, neighbors


def tetrahedralize(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Delaunay tets [T, 4] int32 (positively oriented) and neighbours [T, 4] int32 (-1 on
    the hull, face k opposite vertex k) of distinct (N, 3) points."""
    points = np.asarray(points, dtype=np.float64)
    order = insertion_order(points)
    # Vertices numbered in insertion order: consecutive insertions read neighbouring rows.
    ordered = np.ascontiguousarray(points[order])
    status, tets, neighbors = _tetrahedralize(ordered)
    if status != OK:
        raise TetrahedralizeError(f"tetrahedralization failed: {_STATUS_TEXT[status]}")
    tets, neighbors = _spatially_sorted(ordered, tets, neighbors)
    return order.astype(np.int32)[tets], neighbors


@njit(cache=True, nogil=True)
def vertex_neighbours(tets: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Delaunay neighbours of each of the n points as CSR: start [n + 1] int32 and the
    neighbours [E] int32, each point's in increasing order. Per point, the vertices of
    its tets, deduplicated with a stamp per point (np.unique of the 12 T directed
    edges took 46 s at 1M points)."""
    incident_start = np.zeros(n + 1, np.int64)
    for t in range(len(tets)):
        for s in range(4):
            incident_start[tets[t, s] + 1] += 1
    for v in range(n):
        incident_start[v + 1] += incident_start[v]
    incident = np.empty(incident_start[n], np.int64)
    fill = incident_start[:n].copy()
    for t in range(len(tets)):
        for s in range(4):
            v = tets[t, s]
            incident[fill[v]] = t
            fill[v] += 1
    seen = np.full(n, -1, np.int64)
    start = np.zeros(n + 1, np.int64)
    for v in range(n):
        count = 0
        for i in range(incident_start[v], incident_start[v + 1]):
            t = incident[i]
            for s in range(4):
                w = tets[t, s]
                if w != v and seen[w] != v:
                    seen[w] = v
                    count += 1
        start[v + 1] = start[v] + count
    neighbours = np.empty(start[n], np.int32)
    seen[:] = -1
    for v in range(n):
        end = start[v]
        for i in range(incident_start[v], incident_start[v + 1]):
            t = incident[i]
            for s in range(4):
                w = tets[t, s]
                if w != v and seen[w] != v:
                    seen[w] = v
                    # insertion sort into place: a point has ~15 neighbours
                    j = end
                    while j > start[v] and neighbours[j - 1] > w:
                        neighbours[j] = neighbours[j - 1]
                        j -= 1
                    neighbours[j] = w
                    end += 1
    return start.astype(np.int32), neighbours
