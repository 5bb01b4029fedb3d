"""Our Delaunay tetrahedralization (fields/tetrahedralize.py): the same tets as qhull
where the Delaunay tetrahedralization is unique, valid empty-sphere tables where it is
not (grids, spheres), exact predicates, growth of its arrays, and the fallback."""

import itertools
from fractions import Fraction

import numpy as np
import pytest
from scipy.spatial import ConvexHull, Delaunay
from test_mesh import check_tables, failing_tetrahedralize

from radfoam_cl.fields import delaunay
from radfoam_cl.fields import tetrahedralize as tz
from radfoam_cl.fields.delaunay import build_mesh


def tet_set(tets):
    return {tuple(sorted(t)) for t in np.asarray(tets).tolist()}


def foam_like(rng, n_inner=3000, n_shell=200):
    """Points as a trainer has them: float32 positions, a dense middle, a far shell."""
    inner = rng.normal(size=(n_inner, 3))
    shell = rng.normal(size=(n_shell, 3))
    shell *= 40.0 / np.linalg.norm(shell, axis=1, keepdims=True)
    return np.concatenate([inner, shell]).astype(np.float32).astype(np.float64)


@pytest.mark.parametrize(
    "make",
    [
        lambda rng: rng.uniform(-1, 1, (2000, 3)),
        lambda rng: foam_like(rng),
        lambda rng: rng.uniform(-1, 1, (500, 3)) * [1e-8, 1e-8, 1e-8] + 3e-8,
        lambda rng: rng.normal(size=(500, 3)) * 1e8,
    ],
    ids=["uniform", "foam-like", "tiny", "huge"],
)
def test_the_tets_are_qhulls_where_delaunay_is_unique(rng, make):
    points = make(rng)
    tets, neighbors = tz.tetrahedralize(points)
    assert tet_set(tets) == tet_set(Delaunay(points).simplices)
    check_tables(points, build_mesh(points))


def empty_sphere_violations(points, tets):
    """(tet, point) pairs with the point strictly inside the tet's circumsphere, by
    exact arithmetic."""
    bad = []
    for t, tet in enumerate(tets):
        corners = [c for i in tet for c in points[i]]
        for p in range(len(points)):
            if p in tet:
                continue
            if tz.exact_insphere(corners + list(points[p])) > 0:
                bad.append((t, p))
    return bad


def cube_grid(n):
    axis = np.arange(n, dtype=np.float64)
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)


def sphere_points(rng, n):
    """Points on the unit sphere (float rounding leaves them a few ulps off)."""
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize(
    "make",
    [
        lambda rng: cube_grid(4),
        lambda rng: sphere_points(rng, 60),
        lambda rng: np.concatenate([cube_grid(3), rng.uniform(0, 2, (20, 3))]),
        lambda rng: np.concatenate(
            [np.column_stack([rng.uniform(0, 1, (30, 2)), np.full(30, z)]) for z in (0.0, 1.0)]
        ),
    ],
    ids=["grid", "sphere", "grid+random", "two-planes"],
)
def test_degenerate_points_give_valid_delaunay_tables(rng, make):
    """Cospherical and coplanar points: many Delaunay tetrahedralizations exist; ours
    must be one (empty spheres, exactly), tile the hull and have no flat tet."""
    points = make(rng)
    mesh = build_mesh(points)
    check_tables(points, mesh)
    assert empty_sphere_violations(points, mesh.tets) == []
    v = points[mesh.tets]
    volume = np.linalg.det(v[:, 1:] - v[:, :1]).sum() / 6.0
    assert np.isclose(volume, ConvexHull(points).volume, rtol=1e-9)


def test_the_predicates_agree_with_exact_arithmetic_near_degeneracy(rng):
    """Near-cospherical and near-coplanar cases, where the float64 determinant is
    mostly rounding: the filtered predicates must give the exact sign."""
    on_sphere = sphere_points(rng, 400)
    on_sphere[:, 2] += rng.choice([-1, 0, 1], size=400) * np.spacing(on_sphere[:, 2])
    # Radii off by ~1e-13: determinants a few times their rounding bound, so the float
    # filter decides some and must decide them right.
    near_sphere = sphere_points(rng, 400) * (1.0 + 1e-13 * rng.normal(size=(400, 1)))
    quintuples = rng.integers(0, 400, size=(3000, 5))
    quintuples = quintuples[[len(set(q)) == 5 for q in quintuples.tolist()]]
    for base, (a, b, c, d, e) in itertools.product((on_sphere, near_sphere), quintuples.tolist()):
        orient = tz._orient(base, a, b, c, d)
        expected = tz.exact_orient([x for i in (a, b, c, d) for x in base[i]])
        assert orient == expected
        if orient > 0:  # _insphere's convention: a positively oriented tet
            assert tz._insphere(base, a, b, c, d, e) == tz.exact_insphere(
                [x for i in (a, b, c, d, e) for x in base[i]]
            )


def test_exact_predicates_match_fractions(rng):
    """The integer evaluation against a plain rational one (signs of the same
    determinants), including exact zeros."""

    def orient_fraction(a, b, c, d):
        m = [[Fraction(x) - Fraction(y) for x, y in zip(q, a, strict=True)] for q in (b, c, d)]
        det = (
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        )
        return (det > 0) - (det < 0)

    cases = [rng.normal(size=(4, 3)) for _ in range(50)]
    cases += [np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.25, 0.5, 0.0]])]  # coplanar
    for c in cases:
        assert tz.exact_orient(c.ravel().tolist()) == orient_fraction(*c.tolist())
    assert tz.exact_orient([0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1]) == 1  # DESIGN's orientation
    # The corners of a cube are cospherical: exactly zero.
    corners = cube_grid(2)
    assert tz.exact_insphere(corners[[0, 1, 2, 4, 7]].ravel().tolist()) == 0


def test_insphere_sign_convention(rng):
    """> 0 inside the circumsphere of a positively oriented tet, < 0 outside."""
    tet = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    points = np.concatenate([tet, [[0.2, 0.2, 0.2], [3.0, 3.0, 3.0]]])
    assert tz._orient(points, 0, 1, 2, 3) > 0
    assert tz._insphere(points, 0, 1, 2, 3, 4) == 1
    assert tz._insphere(points, 0, 1, 2, 3, 5) == -1


def test_the_result_is_deterministic_and_the_arrays_grow(rng):
    """The same points give the same arrays; starting the tet and cavity arrays tiny
    (so both grow many times) changes nothing."""
    points = foam_like(rng, 1500, 100)
    first = tz.tetrahedralize(points)
    again = tz.tetrahedralize(points.copy())
    assert all(np.array_equal(x, y) for x, y in zip(first, again, strict=True))
    ordered = np.ascontiguousarray(points[tz.insertion_order(points)])
    status, tets, neighbors = tz._tetrahedralize(ordered)
    status_small, tets_small, neighbors_small = tz._tetrahedralize(ordered, capacity=8, scratch=4)
    assert status == status_small == tz.OK
    assert tet_set(tets) == tet_set(tets_small)


def test_duplicates_and_flat_sets_are_refused():
    square = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.3, 0.4, 0.0]], float)
    with pytest.raises(tz.TetrahedralizeError, match="coplanar"):
        tz.tetrahedralize(square)
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.2, 0.2, 0.2]], float)
    with pytest.raises(tz.TetrahedralizeError, match="coincide"):
        tz.tetrahedralize(np.concatenate([points, points[4:]]))


def test_build_mesh_falls_back_to_qhull(rng, monkeypatch):
    points = rng.uniform(-1, 1, (300, 3))
    ours = build_mesh(points)
    monkeypatch.setattr(delaunay, "tetrahedralize", failing_tetrahedralize)
    with pytest.warns(RuntimeWarning, match="qhull"):
        fallback = build_mesh(points)
    check_tables(points, fallback)
    assert tet_set(fallback.tets) == tet_set(ours.tets)


def test_vertex_neighbours_are_scipys(rng):
    points = rng.normal(size=(1500, 3))
    start, neighbours = build_mesh(points).adjacency()
    scipy_start, scipy_neighbours = Delaunay(points).vertex_neighbor_vertices
    assert start.dtype == neighbours.dtype == np.int32
    for v in range(len(points)):
        mine = neighbours[start[v] : start[v + 1]].tolist()
        assert mine == sorted(scipy_neighbours[scipy_start[v] : scipy_start[v + 1]].tolist())


def test_many_positions_are_located_by_walks(rng):
    """More positions than the box search takes walk in chunks; those beyond the hull
    give -1 (the hull of a Delaunay mesh is convex)."""
    points = rng.uniform(-1, 1, (2000, 3))
    mesh = build_mesh(points)
    inside = rng.uniform(-0.9, 0.9, (500, 3))
    outside = rng.uniform(2, 3, (100, 3)) * rng.choice([-1, 1], size=(100, 3))
    located = mesh.locate(np.concatenate([inside, outside]))
    assert (located[500:] == -1).all()
    expected = Delaunay(points).find_simplex(inside)
    scipy_tets = Delaunay(points).simplices
    for t, s in itertools.islice(zip(located[:500], expected, strict=True), 500):
        assert set(mesh.tets[t]) == set(scipy_tets[s])
