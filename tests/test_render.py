"""Kernel forward render vs the float64 brute-force reference (DESIGN.md 4.1, 4.2)."""

import numpy as np
import pytest
from conftest import assert_finite, inside_rays, outside_rays, random_foam

import radfoam_cl as rf
from radfoam_cl.reference import tet_render as ref

ATOL, RTOL = 1e-4, 1e-3
BACKGROUND = (0.2, 0.3, 0.4)


def compare(foam, origins, directions, device, threshold=0.0, depth_sq=True, near=0.0):
    """Kernel vs reference. ``depth_sq=False`` for rays through vertices and along
    edges: the second moment takes t^2 linear per segment, so it depends on where the
    ray is cut into segments, which such rays leave to each tracer's own tie-breaking
    (colour, alpha and depth do not)."""
    out = rf.render_rays(
        foam,
        origins,
        directions,
        background=BACKGROUND,
        transmittance_threshold=threshold,
        device=device,
        near=near,
    )
    assert_finite(out.rgb, out.alpha, out.depth, out.depth_sq)
    rgb, alpha, depth, want_depth_sq = ref.render_rays(
        foam.mesh.points,
        foam.density_raw,
        foam.sh,
        foam.mesh.tets,
        origins,
        directions,
        BACKGROUND,
        transmittance_threshold=threshold,
        with_depth_sq=True,
        near=near,
    )
    np.testing.assert_allclose(out.rgb, rgb, atol=ATOL, rtol=RTOL)
    np.testing.assert_allclose(out.alpha, alpha, atol=ATOL, rtol=RTOL)
    np.testing.assert_allclose(out.depth, depth, atol=ATOL, rtol=RTOL)
    if depth_sq:
        np.testing.assert_allclose(out.depth_sq, want_depth_sq, atol=ATOL, rtol=RTOL)
    return out


@pytest.fixture(params=[1, 8], ids=["scalar", "packets"])
def lanes(request, device, monkeypatch):
    """Both forward kernels: one ray per work-item, and LANES rays in vector lanes."""
    monkeypatch.setattr(device, "packet_lanes", request.param)
    return request.param


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
@pytest.mark.parametrize(
    "density_mean", [-6.0, 0.0, 3.0, 8.0], ids=["transparent", "medium", "dense", "opaque"]
)
def test_random_foam_matches_reference(device, rng, sh_degree, density_mean, lanes):
    foam = random_foam(rng, n_points=250, sh_degree=sh_degree, density_mean=density_mean)
    o_in, d_in = inside_rays(rng, 12)
    o_out, d_out = outside_rays(rng, 12)
    out = compare(foam, np.concatenate([o_in, o_out]), np.concatenate([d_in, d_out]), device)
    assert (out.steps > 0).all()
    assert ((out.alpha >= 0) & (out.alpha <= 1)).all()


def test_default_threshold_stops_early_and_stays_close(device, rng):
    foam = random_foam(rng, n_points=250, density_mean=6.0)
    origins, directions = inside_rays(rng, 32)
    full = rf.render_rays(foam, origins, directions, transmittance_threshold=0.0, device=device)
    early = rf.render_rays(foam, origins, directions, device=device)
    assert early.steps.sum() < full.steps.sum()
    np.testing.assert_allclose(early.rgb, full.rgb, atol=2e-4)
    np.testing.assert_allclose(early.alpha, full.alpha, atol=2e-4)


def test_missing_rays_return_background(device, rng):
    foam = random_foam(rng, n_points=100)
    origins = np.array([[0.0, 0.0, 5.0], [5.0, 5.0, 5.0], [0.0, 0.0, -5.0]])
    directions = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    out = rf.render_rays(foam, origins, directions, background=BACKGROUND, device=device)
    np.testing.assert_array_equal(out.steps, 0)
    np.testing.assert_array_equal(out.alpha, 0.0)
    np.testing.assert_array_equal(out.depth, 0.0)
    np.testing.assert_allclose(out.rgb, np.tile(BACKGROUND, (3, 1)), rtol=1e-6)


def test_directions_need_not_be_unit(device, rng):
    foam = random_foam(rng, n_points=150)
    origins, directions = inside_rays(rng, 16)
    unit = rf.render_rays(
        foam, origins, directions / np.linalg.norm(directions, axis=1)[:, None], device=device
    )
    scaled = rf.render_rays(
        foam, origins, directions * rng.uniform(0.1, 10.0, (16, 1)), device=device
    )
    np.testing.assert_allclose(scaled.rgb, unit.rgb, atol=1e-6)
    np.testing.assert_allclose(scaled.depth, unit.depth, atol=1e-6)


def test_rays_through_vertices_and_edges(device, rng, lanes):
    """Constructed hits on vertices, on edge points, and rays lying along edges.

    Along-edge rays use interior edges only: a ray along a hull edge grazes the
    boundary of the domain, where "miss" and "inside" are both valid limits."""
    foam = random_foam(rng, n_points=200, sh_degree=2, density_mean=1.0)
    points = foam.mesh.points
    tets = foam.mesh.tets
    interior = np.nonzero(np.abs(points).max(axis=1) < 0.6)[0]
    on_hull = np.zeros(len(points), dtype=bool)
    on_hull[foam.mesh.hull_faces[:, :3].ravel()] = True
    origins, directions = [], []
    for vertex in interior[:8]:  # from inside and outside, exactly through a vertex
        for origin in (rng.uniform(-0.7, 0.7, 3), np.array([0.3, -0.2, 3.0])):
            origins.append(origin)
            directions.append(points[vertex] - origin)
    for tet in rng.choice(len(tets), 8, replace=False):  # through edge points
        a, b = points[tets[tet, 0]], points[tets[tet, 1]]
        target = a + rng.uniform(0.2, 0.8) * (b - a)
        origin = np.array([-3.0, 0.1, 0.2])
        origins.append(origin)
        directions.append(target - origin)
    interior_edges = [(u, v) for u, v in tets[:, 2:] if not (on_hull[u] or on_hull[v])]
    for k in rng.choice(len(interior_edges), 6, replace=False):  # along an edge
        a, b = points[interior_edges[k][0]], points[interior_edges[k][1]]
        origins.append(a - 4.0 * (b - a))  # from outside, through both end points
        directions.append(b - a)
        origins.append(a + 0.25 * (a - b))  # from inside, on the edge's line
        directions.append(b - a)
        origins.append(0.5 * (a + b))  # from the middle of the edge, along it
        directions.append(a - b)
    out = compare(foam, np.array(origins), np.array(directions), device, depth_sq=False)
    assert (out.steps < 10_000).all()


def test_axis_aligned_rays_through_a_regular_grid(device):
    """A cubic lattice: cospherical points and flat tets, rays exactly along lattice
    edges (through every vertex on the line) and generic axis-aligned rays.

    No ray lies inside a lattice plane: a lattice's Delaunay mesh is not unique, and
    the two sides of a square face may split it by different diagonals, so the field
    is genuinely two-valued there."""
    axis = np.linspace(-1.0, 1.0, 5)
    points = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    rng = np.random.default_rng(3)
    foam = rf.Foam(
        points, rng.normal(0.5, 1.0, len(points)), rng.normal(0, 0.3, (len(points), 4, 3))
    )
    lattice = [(-0.5, -0.5), (0.0, 0.0), (0.5, 0.0), (0.0, -0.5)]
    generic = [(0.25, 0.3), (-0.3, 0.1), (0.6, -0.7)]
    origins, directions = [], []
    for x, y in lattice + generic:
        origins += [[x, y, -3.0], [-3.0, x, y], [x, 0.7, y]]
        directions += [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    out = compare(foam, np.array(origins, float), np.array(directions, float), device)
    assert (out.steps > 0).all()


def test_render_camera_matches_render_rays(device, rng):
    foam = random_foam(rng, n_points=300, sh_degree=3)
    for eye in ([0.1, -0.2, 0.05], [0.0, -3.0, 0.5]):  # inside, then outside the hull
        camera = rf.Camera.pinhole(24, 16, 20.0, 20.0, 12.0, 8.0, rf.look_at(eye, [0, 0, 0]))
        image = rf.render(foam, camera, background=BACKGROUND, device=device)
        assert image.rgb.shape == (16, 24, 3) and image.alpha.shape == (16, 24)
        origins, directions = camera.rays()
        rays = rf.render_rays(foam, origins, directions, background=BACKGROUND, device=device)
        np.testing.assert_allclose(image.rgb.reshape(-1, 3), rays.rgb, atol=2e-5)
        np.testing.assert_allclose(image.depth.reshape(-1), rays.depth, atol=2e-5, rtol=1e-5)
        assert_finite(image.rgb, image.depth)
        if eye[1] < -1:
            assert (image.alpha > 0).any() and (image.alpha == 0).any()


def test_windows_of_several_cameras_trace_as_each_camera_alone(device, rng):
    """trace_windows: the rays of each window, in order, as trace_camera traces them
    (one camera inside the hull, one outside)."""
    from radfoam_cl.rendering import trace_camera, trace_windows

    foam = random_foam(rng, n_points=300, sh_degree=1)
    cameras = [
        rf.Camera.pinhole(24, 16, 20.0, 20.0, 12.0, 8.0, rf.look_at(eye, [0, 0, 0]))
        for eye in ([0.1, -0.2, 0.05], [0.0, -3.0, 0.5], [0.2, 0.1, -0.1])
    ]
    windows = [(3, 2, 8, 8), (10, 5, 8, 8), (0, 0, 8, 8)]
    out = trace_windows(foam, cameras, windows, BACKGROUND, device=device).output()
    assert_finite(out.rgb, out.depth)
    for k, (camera, window) in enumerate(zip(cameras, windows, strict=True)):
        alone = trace_camera(foam, camera, BACKGROUND, device=device, window=window).output()
        rows = slice(64 * k, 64 * (k + 1))
        np.testing.assert_array_equal(out.rgb[rows], alone.rgb)
        np.testing.assert_array_equal(out.depth[rows], alone.depth)
    assert (out.alpha[64:128] > 0).any()
    with pytest.raises(ValueError, match="one window per camera"):
        trace_windows(foam, cameras, windows[:2], device=device)


@pytest.mark.parametrize("near", [0.05, 0.4])
def test_near_distance_cuts_the_ray(device, rng, near, lanes):
    """Only the ray beyond ``near`` is composited (cut inside a tet where it falls)."""
    foam = random_foam(rng, n_points=200, sh_degree=1, density_mean=1.0)
    o_in, d_in = inside_rays(rng, 20)
    o_out, d_out = outside_rays(rng, 20)
    origins, directions = np.concatenate([o_in, o_out]), np.concatenate([d_in, d_out])
    cut = compare(foam, origins, directions, device, near=near)
    whole = rf.render_rays(foam, origins, directions, background=BACKGROUND, device=device)
    assert (cut.alpha <= whole.alpha + 1e-6).all() and (cut.alpha < whole.alpha - 1e-3).any()


def test_no_rays_give_empty_outputs(device, rng):
    foam = random_foam(rng, n_points=50, sh_degree=0, density_mean=0.0)
    out = rf.render_rays(foam, np.zeros((0, 3)), np.zeros((0, 3)), device=device)
    assert out.rgb.shape == (0, 3)
    assert all(len(v) == 0 for v in (out.alpha, out.depth, out.steps, out.depth_sq))


def render_with_lanes(device, monkeypatch, lanes, foam, origins, directions, **options):
    monkeypatch.setattr(device, "packet_lanes", lanes)
    return rf.render_rays(foam, origins, directions, device=device, **options)


# 16 lanes (the CPU default) at both ends of the SH degrees; 8 lanes at SH 1 only, the
# degree the tiled tests build them for: each (lanes, degree) is a program to compile,
# ~20 s on a cold kernel cache.
@pytest.mark.parametrize(("packet_lanes", "sh_degree"), [(16, 0), (16, 3), (8, 1)])
def test_packet_walk_is_the_scalar_walk_bit_for_bit(device, rng, monkeypatch, packet_lanes,
                                                    sh_degree):  # fmt: skip
    """The packet kernel (tet_trace_forward_packet) shares the scalar walk's edge tests,
    SH basis and exponentials and writes every other expression in its order: the same
    images, steps and moments exactly, for thin, thick and opaque segments (every
    quadrature tier), near cuts, thresholds, rays that miss, and a ray count that is
    not a multiple of the lanes."""
    for density_mean in (-4.0, 1.0, 6.0):
        foam = random_foam(rng, n_points=300, sh_degree=sh_degree, density_mean=density_mean)
        o_in, d_in = inside_rays(rng, 37)
        o_out, d_out = outside_rays(rng, 29)
        o_miss = np.full((3, 3), 5.0)
        origins = np.concatenate([o_in, o_out, o_miss])
        directions = np.concatenate([d_in, d_out, np.ones((3, 3))])
        for options in (
            {},
            {"near": 0.3, "transmittance_threshold": 0.05, "background": BACKGROUND},
            {"max_steps": 7},
        ):
            scalar = render_with_lanes(device, monkeypatch, 1, foam, origins, directions, **options)
            packet = render_with_lanes(
                device, monkeypatch, packet_lanes, foam, origins, directions, **options
            )
            assert_finite(packet.rgb, packet.alpha, packet.depth, packet.depth_sq)
            for name in ("rgb", "alpha", "depth", "depth_sq", "steps"):
                np.testing.assert_array_equal(getattr(packet, name), getattr(scalar, name), name)


def test_packet_rows_hold_the_foam_side_by_side(device, rng, monkeypatch):
    """What the packet kernels load: each point's position, density and SH coefficients
    in one row padded with zeros to whole blocks of lanes (pack_vertex_rows), and each
    tet's vertices then neighbours (TetField.packet_topology), the latter uploaded only
    once a packet kernel runs."""
    import pyopencl as cl

    foam = random_foam(rng, n_points=60, sh_degree=0, density_mean=0.0)
    origins, directions = inside_rays(rng, 5)
    render_with_lanes(device, monkeypatch, 1, foam, origins, directions)
    assert foam.on(device)._packet_buffers is None  # a scalar walk never uploads them
    render_with_lanes(device, monkeypatch, 16, foam, origins, directions)
    buffers = foam.device_buffers(device)
    n = foam.n_points
    rows = np.empty((n, 16), np.float32)  # SH 0: 7 values, one block of 16 lanes
    sigma = np.empty(n, np.float32)
    cl.enqueue_copy(device.queue, rows, device.scratch("trace.vertex_rows", rows.nbytes))
    cl.enqueue_copy(device.queue, sigma, buffers["sigma"])
    expected = np.zeros((n, 16), np.float32)
    expected[:, :3] = foam.points
    expected[:, 3] = sigma
    expected[:, 4:7] = foam.sh.reshape(n, 3)
    np.testing.assert_array_equal(rows, expected)
    tet_rows = np.empty((foam.mesh.n_tets, 8), np.int32)
    cl.enqueue_copy(device.queue, tet_rows, foam.on(device).packet_buffers()["tet_rows"])
    np.testing.assert_array_equal(tet_rows[:, :4], foam.mesh.tets)
    np.testing.assert_array_equal(tet_rows[:, 4:], foam.mesh.neighbors)


@pytest.mark.parametrize("packet_lanes", [8, 16])
def test_tiled_windows_trace_as_the_scalar_walk(device, rng, monkeypatch, packet_lanes):
    """Windows are walked in tiles of pixels (cl/tet_trace.cl packet_ray): every pixel
    still gets its own ray's result, the scalar walk's bit for bit, in whole tiles, in
    the columns left over (widths 23 and 3) and in the rows after the last band."""
    from radfoam_cl.rendering import trace_camera, trace_windows, window_tile_width

    assert window_tile_width([20], [13]) == 20 and window_tile_width([18], [8]) == 18
    assert window_tile_width([8, 8], [6, 8]) == 0 and window_tile_width([8, 8], [8, 6]) == 8
    assert window_tile_width([8, 12], [8, 8]) == 0
    foam = random_foam(rng, n_points=300, sh_degree=1, density_mean=1.0)
    cameras = [rf.Camera.pinhole(24, 16, 20.0, 20.0, 12.0, 8.0, rf.look_at(eye, [0, 0, 0]))
               for eye in ([0.1, -0.2, 0.05], [0.0, -3.0, 0.5])]  # fmt: skip
    outputs = {}
    for lanes in (1, packet_lanes):
        monkeypatch.setattr(device, "packet_lanes", lanes)
        windows = ((2, 1, 20, 13), (1, 0, 23, 9), (0, 0, 3, 16))
        traced = [trace_camera(foam, c, BACKGROUND, device=device, window=window)
                  for c in cameras for window in windows]  # fmt: skip
        traced.append(trace_windows(foam, cameras, [(0, 0, 12, 8), (4, 3, 12, 11)], BACKGROUND,
                                    device=device))  # fmt: skip
        assert [t.tile_width for t in traced] == [20, 23, 3] * 2 + [12]
        outputs[lanes] = [t.output() for t in traced]
    for packet, scalar in zip(outputs[packet_lanes], outputs[1], strict=True):
        for name in ("rgb", "alpha", "depth", "depth_sq", "steps"):
            np.testing.assert_array_equal(getattr(packet, name), getattr(scalar, name), name)
    assert (outputs[1][3].alpha > 0).any()


def test_device_lanes_choice(monkeypatch):
    """A CPU's packets are as wide as its float registers (PoCL: 16 with AVX-512, 8 with
    AVX), 8 where they are narrower; GPUs walk one ray per work-item."""
    from radfoam_cl import device as device_module

    monkeypatch.delenv(device_module.LANES_ENV_VAR, raising=False)
    lanes = device_module._packet_lanes
    assert (lanes("cpu", 16), lanes("cpu", 8), lanes("cpu", 4), lanes("cpu", 32)) == (16, 8, 8, 16)
    assert lanes("gpu", 16) == lanes("gpu", 1) == 1
    monkeypatch.setenv(device_module.LANES_ENV_VAR, "16")
    assert lanes("gpu", 1) == lanes("cpu", 8) == 16
    monkeypatch.setenv(device_module.LANES_ENV_VAR, "5")
    with pytest.raises(rf.DeviceError, match="1, 8 or 16"):
        lanes("cpu", 16)


def _located_on_device(foam, device, position, monkeypatch=None, max_steps=None):
    import pyopencl as cl

    from radfoam_cl.fields import tet

    if max_steps is not None:
        monkeypatch.setattr(tet, "LOCATE_MAX_STEPS", max_steps)

    def allocate(name, nbytes):
        return cl.Buffer(device.context, cl.mem_flags.READ_WRITE, size=nbytes)

    buffer = foam.field_model.locate_on_device(foam, device, position, allocate)
    located = np.empty(1, dtype=np.int32)
    cl.enqueue_copy(device.queue, located, buffer)
    return int(located[0])


def _holds(foam, tet, position, tolerance=1e-5):
    corners = foam.points[foam.mesh.tets[tet]].astype(np.float64)
    lam = np.linalg.solve(
        np.vstack([corners.T, np.ones(4)]), np.append(np.asarray(position, np.float64), 1.0)
    )
    return lam.min() >= -tolerance


@pytest.mark.parametrize("max_steps", [None, 0], ids=["walk", "scan"])
def test_device_location_finds_the_host_tet(device, rng, monkeypatch, max_steps):
    """locate_position (a walk, or with no steps every tet tried) puts positions in the
    tet the host's locate finds, -1 outside the mesh; a position on a face or at a
    vertex goes to a tet that holds it."""
    foam = random_foam(rng, n_points=400, sh_degree=1)
    inside = rng.uniform(-0.8, 0.8, (40, 3))
    for position in inside:
        found = _located_on_device(foam, device, position, monkeypatch, max_steps)
        assert found == foam.mesh.locate(position[None])[0]
    for position in ([3.0, 0.0, 0.0], [0.0, -2.5, 1.0]):
        assert _located_on_device(foam, device, position, monkeypatch, max_steps) == -1
    tet = foam.mesh.tets[7]
    on_face = foam.points[tet[:3]].astype(np.float64).mean(axis=0)
    for position in (on_face, foam.points[tet[0]]):
        found = _located_on_device(foam, device, position, monkeypatch, max_steps)
        assert found >= 0 and _holds(foam, found, position)


def test_device_location_follows_moved_points(device, rng):
    """Between rebuilds the points move and some tets invert: the walk locates the
    camera in the points' current positions (where the kernels trace), a tet that holds
    it there."""
    foam = random_foam(rng, n_points=400, sh_degree=1)
    foam.points[:] += rng.normal(0.0, 0.03, foam.points.shape).astype(foam.points.dtype)
    corners = foam.points[foam.mesh.tets].astype(np.float64)
    inverted = (np.linalg.det(corners[:, 1:] - corners[:, :1]) < 0).sum()
    assert inverted > 0  # the case this test is for
    for position in rng.uniform(-0.7, 0.7, (30, 3)):
        found = _located_on_device(foam, device, position)
        assert found >= 0 and _holds(foam, found, position, tolerance=1e-4)


def test_cameras_located_on_device_render_as_located_on_the_host(device, rng):
    """trace_camera(locate_on_device=True) (the trainer's steps) gives the host path's
    image, inside the hull and outside it, forward and backward."""
    from radfoam_cl.rendering import trace_camera

    foam = random_foam(rng, n_points=300, sh_degree=1)
    cotangent = rng.normal(0.0, 1.0, (24 * 16, 3))
    for eye in ([0.1, -0.2, 0.05], [0.0, -3.0, 0.5]):
        camera = rf.Camera.pinhole(24, 16, 20.0, 20.0, 12.0, 8.0, rf.look_at(eye, [0, 0, 0]))
        results = []
        for on_device in (False, True):
            traced = trace_camera(
                foam, camera, BACKGROUND, device=device, locate_on_device=on_device
            )
            results.append((traced.output(), traced.backward(cotangent)))
        (host, host_grad), (dev, dev_grad) = results
        np.testing.assert_array_equal(dev.rgb, host.rgb)
        np.testing.assert_array_equal(dev.depth, host.depth)
        np.testing.assert_array_equal(dev_grad.points, host_grad.points)
        np.testing.assert_array_equal(dev_grad.sh, host_grad.sh)
