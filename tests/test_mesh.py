"""Delaunay tables: orientation, neighbour symmetry, hull faces, and named input errors."""

import warnings

import numpy as np
import pytest
from conftest import random_foam

from radfoam_cl.fields import delaunay
from radfoam_cl.fields.delaunay import FACE_VERTS, WALK_UNDECIDED, build_mesh, has_duplicates


def check_tables(points, mesh):
    tets, nb = mesh.tets, mesh.neighbors
    v = points[tets]
    volumes = np.linalg.det(v[:, 1:] - v[:, :1])
    assert (volumes > 0).all(), "every kept tet must be positively oriented"
    for t in range(len(tets)):
        for k in range(4):
            other = nb[t, k]
            face = set(tets[t]) - {tets[t, k]}
            if other < 0:
                continue
            assert t in nb[other], "neighbour relation must be symmetric"
            k_back = list(nb[other]).index(t)
            assert set(tets[other]) - {tets[other, k_back]} == face, "neighbours share the face"
    # Hull faces point outward: the tet's fourth vertex lies behind them.
    for a, b, c, code in mesh.hull_faces:
        tet, k = divmod(int(code), 4)
        assert nb[tet, k] == -1
        assert list(tets[tet, FACE_VERTS[k]]) == [a, b, c]
        normal = np.cross(points[b] - points[a], points[c] - points[a])
        assert normal @ (points[tets[tet, k]] - points[a]) < 0


def test_random_points_give_valid_tables(rng):
    points = rng.uniform(-1, 1, (300, 3))
    mesh = build_mesh(points)
    check_tables(points, mesh)
    # Euler: every tet face is shared by two tets or on the hull.
    assert (4 * mesh.n_tets - len(mesh.hull_faces)) % 2 == 0


def failing_tetrahedralize(points):
    raise delaunay.TetrahedralizeError("tetrahedralization failed: a test")


@pytest.mark.parametrize("builder", ["ours", "qhull"])
def test_box_corners_drop_flat_hull_tets(builder, monkeypatch):
    """Corners of a box face are coplanar: qhull (the fallback) leaves zero-volume tets
    there, which must be dropped; our tetrahedralization makes none."""
    if builder == "qhull":
        monkeypatch.setattr(delaunay, "tetrahedralize", failing_tetrahedralize)
    axis = np.linspace(0.0, 1.0, 4)
    points = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the fallback's notice
        mesh = build_mesh(points)
    v = points[mesh.tets]
    volumes = np.abs(np.linalg.det(v[:, 1:] - v[:, :1]))
    assert np.isclose(volumes.sum() / 6.0, 1.0), "the tets must tile the unit cube"
    touches_hull = (mesh.neighbors < 0).any(axis=1)
    assert (volumes[touches_hull] > 1e-12).all()
    # Hull faces all lie on the cube's faces.
    hull_points = points[mesh.hull_faces[:, :3]]
    on_box = np.isclose(hull_points, 0.0) | np.isclose(hull_points, 1.0)
    assert on_box.all(axis=1).any(axis=1).all()


@pytest.mark.parametrize("n_queries", [5, 200])  # one by one, and walks in chunks
def test_locate_finds_the_containing_tet(rng, n_queries):
    points = rng.uniform(-1, 1, (200, 3))
    mesh = build_mesh(points)
    queries = rng.uniform(-0.5, 0.5, (n_queries, 3))
    located = mesh.locate(queries)
    assert (located >= 0).all()
    for q, t in zip(queries, located, strict=True):
        v = points[mesh.tets[t]]
        lam = np.linalg.solve((v[1:] - v[0]).T, q - v[0])
        assert (lam >= -1e-9).all() and lam.sum() <= 1 + 1e-9
    assert (mesh.locate(np.array([[5.0, 5.0, 5.0]])) == -1).all()
    # A mesh vertex lies in several tets; any of them will do, but one must be found.
    assert mesh.locate(points[:3]).min() >= 0


def test_the_walk_finds_what_the_box_search_finds_in_a_mesh_whose_points_moved(rng):
    """One position at a time is located by a walk from the nearest point (the box
    search only where the walk cannot tell): the same tet for interior positions, in a
    fresh mesh and, for robustness, in one whose points moved (no longer Delaunay, no
    tet inverted: a walk there may circle, but these do not)."""
    points = rng.normal(size=(3000, 3))
    mesh = build_mesh(points)
    queries = rng.normal(scale=0.7, size=(60, 3))
    for moved in (False, True):
        if moved:  # as training moves them: back where a tet would invert
            jitter = rng.normal(scale=0.03, size=points.shape)
            for _ in range(50):
                v = (points + jitter)[mesh.tets]
                inverted = np.linalg.det(v[:, 1:] - v[:, :1]) <= 0
                if not inverted.any():
                    break
                jitter[mesh.tets[inverted].ravel()] = 0.0
            assert not inverted.any() and (jitter != 0).any(axis=1).mean() > 0.3
            mesh.points[:] = points + jitter
            mesh._boxes = mesh._tree = None  # caches of the old positions
            mesh._located.clear()
        walked = mesh._walk(queries)
        assert (walked != WALK_UNDECIDED).all()
        assert walked.tolist() == [mesh._box_search(q) for q in queries]
        # Walking together takes each position the way it goes alone.
        assert walked.tolist() == [int(mesh._walk(q[None])[0]) for q in queries]
        assert mesh.locate(queries).tolist() == walked.tolist()
    assert mesh._walk(np.array([[50.0, 0.0, 0.0]]))[0] == WALK_UNDECIDED  # beyond the hull
    assert mesh.locate(np.array([[50.0, 0.0, 0.0]]))[0] == -1


def test_locations_are_remembered_per_mesh(rng):
    """A trainer locates the same camera centres step after step: the second time
    the answers come from the memo, the same as the first, and a new mesh of other
    points starts without it."""
    points = rng.normal(size=(2000, 3))
    mesh = build_mesh(points)
    queries = rng.normal(scale=0.5, size=(16, 3))
    first = mesh.locate(queries)
    assert len(mesh._located) == 16
    mesh.points[:] += 10.0  # were the memo not used, nothing would be found
    assert mesh.locate(queries[::-1]).tolist() == first[::-1].tolist()
    assert build_mesh(points + 0.01)._located == {}


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((3, 3)), "at least 4 points"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]]), "non-finite"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 3, 0]]), "coplanar"),
        (
            np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 0, 1]]),
            "2 duplicate point",
        ),
        (np.zeros((5, 2)), "shape"),
    ],
    ids=["too-few", "nan", "coplanar", "duplicates", "bad-shape"],
)
def test_bad_points_raise_named_errors(points, message):
    with pytest.raises(ValueError, match=message):
        build_mesh(points)


def test_duplicates_are_found_by_value(rng, monkeypatch):
    """The hash check agrees with np.unique: equal rows are found wherever they are,
    -0.0 equals 0.0, and rows one float apart are distinct."""
    points = rng.normal(size=(5000, 3))
    assert not has_duplicates(points)
    repeated = np.vstack([points, points[1234:1235]])
    assert has_duplicates(repeated[rng.permutation(len(repeated))])
    signed = np.array([[0.0, 1.0, 2.0], [-0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    assert has_duplicates(signed)
    apart = np.array([[0.5, 1.0, 2.0], [np.nextafter(0.5, 1.0), 1.0, 2.0]])
    assert not has_duplicates(apart)
    # Hashes that collide without the rows being equal are settled exactly: with the
    # multipliers zeroed every hash is 0.
    monkeypatch.setattr(delaunay, "_HASH_MULTIPLIERS", np.zeros(3, dtype=np.uint64))
    assert not has_duplicates(points)
    assert has_duplicates(repeated)


def test_device_inversion_test_is_the_reference_in_any_vertex_order(device, rng):
    """cl/mesh.cl counts and marks the tets that the float64 reference calls inverted
    (below -tolerance x the rms edge cubed), on points moved until some tets invert;
    the same tets with their vertices listed in other even orders (the same
    orientation, as another triangulator may list them) give the same answers."""
    import pyopencl as cl

    from radfoam_cl.device import as_float4
    from radfoam_cl.reference.mesh import inverted_tets

    foam = random_foam(rng, n_points=400)
    moved = foam.mesh.points[: foam.n_points] + rng.normal(scale=0.04, size=(foam.n_points, 3))
    tolerance = 1e-3
    expected = inverted_tets(moved, foam.mesh.tets, tolerance)
    loose = inverted_tets(moved, foam.mesh.tets, 0.0) & ~expected
    assert 10 < expected.sum() < len(expected) // 4 and loose.any()  # the tolerance matters
    marked_expected = np.zeros(foam.n_points, bool)
    marked_expected[foam.mesh.tets[expected].ravel()] = True
    buffers = foam.device_buffers(device)
    cl.enqueue_copy(device.queue, buffers["points"], as_float4(moved.astype(np.float32)))
    counter = cl.Buffer(device.context, cl.mem_flags.READ_WRITE, 4)
    marked = cl.Buffer(device.context, cl.mem_flags.READ_WRITE, 4 * foam.n_points)
    for order in ((0, 1, 2, 3), (1, 2, 0, 3), (1, 0, 3, 2), (3, 2, 1, 0)):
        tets = np.ascontiguousarray(foam.mesh.tets[:, order], dtype=np.int32)
        cl.enqueue_copy(device.queue, buffers["tets"], tets)
        assert foam.field_model.count_inverted(foam, device, tolerance, counter) == expected.sum()
        cl.enqueue_fill_buffer(device.queue, marked, np.int32(0), 0, 4 * foam.n_points)
        foam.field_model.mark_inverted(foam, device, tolerance, marked)
        got = np.empty(foam.n_points, np.int32)
        cl.enqueue_copy(device.queue, got, marked)
        assert got.astype(bool).tolist() == marked_expected.tolist()
