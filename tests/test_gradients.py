"""Gradients of the tet render (DESIGN.md 4.3).

(a) the float64 reference's analytic gradients against central finite differences of
the float64 reference forward; (b) the kernel's backward, as a vector-Jacobian product
with one random cotangent, against the reference. Rays are random, so they avoid
faces and edges with probability one: no outliers are allowed."""

import numpy as np
import pyopencl as cl
import pytest
from conftest import assert_packet_sums, inside_rays, outside_rays, random_foam

import radfoam_cl as rf
from radfoam_cl.reference import tet_gradients, tet_render

BACKGROUND = (0.3, 0.2, 0.1)


def cotangent(rng, n):
    return rng.normal(size=(n, 3)), rng.normal(size=n), rng.normal(size=n)


def cotangent_with_depth_sq(rng, n):
    return (*cotangent(rng, n), rng.normal(size=n))


def reference_gradients(foam, origins, directions, cotangents, near=0.0):
    """The float64 reference's gradients of the cotangent-weighted outputs
    (grad_rgb, grad_alpha, grad_depth, grad_depth_sq), rays traced to the end."""
    grad_rgb, grad_alpha, grad_depth, grad_depth_sq = cotangents
    return tet_gradients.render_gradients(
        foam.mesh.points,
        foam.density_raw,
        foam.sh,
        foam.mesh.tets,
        origins,
        directions,
        grad_rgb,
        grad_alpha,
        grad_depth,
        BACKGROUND,
        grad_depth_sq,
        near,
    )


def weighted_outputs(points, density, sh, tets, origins, directions, cotangents, near=0.0):
    """The reference forward's outputs weighted by the cotangents: the scalar whose
    finite differences the analytic gradients are checked against."""
    grad_rgb, grad_alpha, grad_depth, grad_depth_sq = cotangents
    rgb, alpha, depth, depth_sq = tet_render.render_rays(
        points, density, sh, tets, origins, directions, BACKGROUND, 0.0, True, near
    )
    return (
        (rgb * grad_rgb).sum() + alpha @ grad_alpha + depth @ grad_depth + depth_sq @ grad_depth_sq
    )


def kernel_and_reference_gradients(device, foam, origins, directions, cotangents, near=0.0):
    """The kernel's backward and the reference's gradients for one cotangent."""
    traced = rf.trace(
        foam,
        origins,
        directions,
        background=BACKGROUND,
        transmittance_threshold=0.0,
        device=device,
        near=near,
    )
    grads = traced.backward(*cotangents)
    expected = reference_gradients(foam, origins, directions, cotangents, near)
    return (grads.points, grads.density_raw, grads.sh), expected


def assert_gradients_match(got, want, tolerance, names=("points", "density_raw", "sh")):
    """Worst error relative to each entry plus 1e-3 of the largest, per parameter."""
    for name, g, w in zip(names, got, want, strict=False):
        assert g.shape == w.shape and np.isfinite(g).all()
        scale = np.abs(w).max()
        assert scale > 0
        error = np.abs(g - w) / (np.abs(w) + 1e-3 * scale)
        assert error.max() < tolerance, f"{name}: worst relative error {error.max():.2e}"


def mixed_rays(rng, n_inside, n_outside):
    o_in, d_in = inside_rays(rng, n_inside)
    o_out, d_out = outside_rays(rng, n_outside)
    return np.concatenate([o_in, o_out]), np.concatenate([d_in, d_out])


def test_reference_gradients_match_finite_differences(rng):
    foam = random_foam(rng, n_points=60, sh_degree=2, density_mean=0.5)
    points = foam.mesh.points.copy()
    density = foam.density_raw.astype(np.float64)
    sh = foam.sh.astype(np.float64)
    tets = foam.mesh.tets
    origins, directions = mixed_rays(rng, 3, 3)
    cotangents = cotangent_with_depth_sq(rng, len(origins))

    def loss(p, d, s):
        return weighted_outputs(p, d, s, tets, origins, directions, cotangents)

    g_points, g_density, g_sh = reference_gradients(foam, origins, directions, cotangents)
    touched = np.nonzero(np.abs(g_density) > 1e-6)[0]
    assert len(touched) >= 6, "the rays must see some points"
    h = 1e-6
    for i in rng.choice(touched, 6, replace=False):
        for name, array, index, analytic in (
            ("points", points, (i, int(rng.integers(3))), g_points),
            ("density", density, (i,), g_density),
            ("sh", sh, (i, int(rng.integers(sh.shape[1])), int(rng.integers(3))), g_sh),
        ):
            plus, minus = array.copy(), array.copy()
            plus[index] += h
            minus[index] -= h
            args_plus = [plus if a is array else a for a in (points, density, sh)]
            args_minus = [minus if a is array else a for a in (points, density, sh)]
            numeric = (loss(*args_plus) - loss(*args_minus)) / (2 * h)
            assert abs(analytic[index] - numeric) <= 1e-6 + 1e-5 * abs(numeric), (
                f"{name}{index}: analytic {analytic[index]} vs numeric {numeric}"
            )


@pytest.fixture(params=[1, 16], ids=["scalar", "packets"])
def lanes(request, device, monkeypatch):
    """Both backward kernels: one ray per work-item, and LANES rays in vector lanes."""
    monkeypatch.setattr(device, "packet_lanes", request.param)
    return request.param


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
@pytest.mark.parametrize("density_mean", [-3.0, 0.5, 4.0], ids=["thin", "medium", "dense"])
def test_kernel_backward_matches_reference(device, sh_degree, density_mean, lanes):
    rng = np.random.default_rng(100 + sh_degree)
    foam = random_foam(rng, n_points=150, sh_degree=sh_degree, density_mean=density_mean)
    origins, directions = mixed_rays(rng, 20, 20)
    grads, expected = kernel_and_reference_gradients(
        device, foam, origins, directions, (*cotangent(rng, len(origins)), None)
    )
    assert_gradients_match(grads, expected, 2e-3)


@pytest.mark.parametrize("sh_degree", [1, 3])
@pytest.mark.parametrize("density_mean", [-3.0, 0.5, 4.0], ids=["thin", "medium", "dense"])
def test_kernel_depth_sq_backward_matches_reference(device, sh_degree, density_mean, lanes):
    """The second moment's gradient (the distortion regularizer's path), alone. Looser
    than the test above: depth_sq ~ t^2 ~ 16 for rays from outside, and the kernel gets
    what lies behind a segment as (final - partial) float32 sums (measured worst
    4e-3, against 3e-4 for rays from inside)."""
    rng = np.random.default_rng(200 + sh_degree)
    foam = random_foam(rng, n_points=150, sh_degree=sh_degree, density_mean=density_mean)
    origins, directions = mixed_rays(rng, 20, 20)
    zero = np.zeros(len(origins))
    cotangents = (np.zeros((len(origins), 3)), zero, zero, rng.normal(size=len(origins)))
    grads, expected = kernel_and_reference_gradients(device, foam, origins, directions, cotangents)
    assert_gradients_match(grads[:2], expected[:2], 1e-2)
    # The second moment does not depend on colour: no SH gradient.
    assert np.abs(grads[2]).max() <= 1e-6 * np.abs(expected[1]).max()


@pytest.mark.parametrize("density_mean", [-3.0, 0.5, 4.0], ids=["thin", "medium", "dense"])
def test_contribution_matches_reference(device, density_mean):
    rng = np.random.default_rng(7)
    foam = random_foam(rng, n_points=150, sh_degree=1, density_mean=density_mean)
    origins, directions = mixed_rays(rng, 20, 20)
    traced = rf.trace(foam, origins, directions, transmittance_threshold=0.0, device=device)
    alpha = traced.output().alpha
    grads = traced.backward(*cotangent(rng, len(origins)))
    want = tet_render.point_contributions(
        foam.mesh.points, foam.density_raw, foam.mesh.tets, origins, directions
    )
    assert np.isfinite(grads.contribution).all() and (grads.contribution >= 0).all()
    # Barycentrics sum to one, so the weights the points receive add up to the alphas.
    np.testing.assert_allclose(grads.contribution.sum(), alpha.sum(), rtol=1e-4)
    np.testing.assert_allclose(grads.contribution, want, rtol=1e-3, atol=1e-5 * want.max())


def test_backward_is_deterministic_and_linear(device, rng):
    foam = random_foam(rng, n_points=200, sh_degree=1)
    origins, directions = mixed_rays(rng, 64, 64)
    grad_rgb, grad_alpha, grad_depth = cotangent(rng, len(origins))
    traced = rf.trace(foam, origins, directions, device=device)
    first = traced.backward(grad_rgb, grad_alpha, grad_depth)
    second = traced.backward(grad_rgb, grad_alpha, grad_depth)
    # Fixed-point accumulation: the same sums in any order, bit for bit.
    np.testing.assert_array_equal(first.points, second.points)
    np.testing.assert_array_equal(first.sh, second.sh)
    doubled = traced.backward(2 * grad_rgb, 2 * grad_alpha, 2 * grad_depth)
    np.testing.assert_allclose(doubled.density_raw, 2 * first.density_raw, rtol=1e-5, atol=1e-9)
    zero = traced.backward(np.zeros_like(grad_rgb))
    assert not zero.points.any() and not zero.sh.any()
    np.testing.assert_array_equal(zero.contribution, first.contribution)


@pytest.mark.parametrize("field", ["tet", "voronoi"])
def test_inline_and_library_atomics_give_the_same_sums(device, rng, field):
    """Device.build_defines may pick the compiler's inline atomics (CLANG_ATOMICS);
    the portable atom_add path must give the same fixed-point sums, bit for bit."""
    base = random_foam(rng, n_points=200, sh_degree=2)
    foam = rf.Foam(base.points, base.density_raw, base.sh, field=field)
    origins, directions = mixed_rays(rng, 64, 64)
    cotangents = cotangent(rng, len(origins))
    sums = []
    for flag in (0, 1):
        traced = rf.trace(foam, origins, directions, device=device)
        traced._defines = lambda flag=flag: {"SH_DEGREE": foam.sh_degree, "CLANG_ATOMICS": flag}
        sums.append(traced.backward(*cotangents))
    for name in ("points", "density_raw", "sh", "contribution"):
        np.testing.assert_array_equal(getattr(sums[0], name), getattr(sums[1], name))
    assert np.abs(sums[0].sh).max() > 0


def test_non_finite_cotangent_is_rejected(device, rng):
    foam = random_foam(rng, n_points=100)
    origins, directions = inside_rays(rng, 8)
    traced = rf.trace(foam, origins, directions, device=device)
    bad = np.ones((8, 3))
    bad[3, 1] = np.nan
    with pytest.raises(FloatingPointError, match="grad_rgb"):
        traced.backward(bad)
    with pytest.raises(ValueError, match="shape"):
        traced.backward(np.ones((7, 3)))


def test_near_cut_gradients(device, rng, lanes):
    """Rays cut at ``near`` inside a tet: the reference against finite differences, and
    the kernel (whose cut point interpolates the tet's entry and exit) against it."""
    foam = random_foam(rng, n_points=60, sh_degree=1, density_mean=0.5)
    points = foam.mesh.points.copy()
    density, sh, tets = (
        foam.density_raw.astype(np.float64),
        foam.sh.astype(np.float64),
        foam.mesh.tets,
    )
    origins, directions = mixed_rays(rng, 4, 4)
    near = 0.3
    cotangents = cotangent_with_depth_sq(rng, len(origins))
    grads, expected = kernel_and_reference_gradients(
        device, foam, origins, directions, cotangents, near
    )
    assert_gradients_match(grads, expected, 1e-2)

    def loss(p):
        return weighted_outputs(p, density, sh, tets, origins, directions, cotangents, near)

    h = 1e-6
    touched = np.nonzero(np.abs(expected[0]).max(axis=1) > 1e-6)[0]
    for i in rng.choice(touched, 6, replace=False):
        axis = int(rng.integers(3))
        plus, minus = points.copy(), points.copy()
        plus[i, axis] += h
        minus[i, axis] -= h
        numeric = (loss(plus) - loss(minus)) / (2 * h)
        assert abs(expected[0][i, axis] - numeric) <= 1e-6 + 1e-5 * abs(numeric)


@pytest.mark.parametrize("near", [0.0, 0.3])
def test_near_gradient_scale(device, rng, lanes, near):
    """Gradients scaled near the ray origins (near_gradient_distance, against floaters):
    the kernel against the reference's scaled sums; a distance below every segment's
    middle changes nothing, one that reaches the segments of the inside rays does."""
    foam = random_foam(rng, n_points=120, sh_degree=1, density_mean=0.5)
    origins, directions = mixed_rays(rng, 12, 12)
    cotangents = cotangent_with_depth_sq(rng, len(origins))
    traced = rf.trace(
        foam, origins, directions, background=BACKGROUND, transmittance_threshold=0.0,
        device=device, near=near,
    )  # fmt: skip
    rho = 1.5
    grads = traced.backward(*cotangents, near_gradient_distance=rho)
    expected = tet_gradients.render_gradients(
        foam.mesh.points, foam.density_raw, foam.sh, foam.mesh.tets, origins,
        directions, *cotangents[:3], BACKGROUND, cotangents[3], near, rho,
    )  # fmt: skip
    assert_gradients_match((grads.points, grads.density_raw, grads.sh), expected, 1e-2)

    exact = reference_gradients(foam, origins, directions, cotangents, near)
    tiny = tet_gradients.render_gradients(
        foam.mesh.points, foam.density_raw, foam.sh, foam.mesh.tets, origins,
        directions, *cotangents[:3], BACKGROUND, cotangents[3], near, 1e-9,
    )  # fmt: skip
    for a, b in zip(tiny, exact, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(expected[1], exact[1], rtol=1e-3, atol=0.0)
    # The outside rays start 3 units from the centre, at least 3 - sqrt(3) from any point.
    outside = slice(12, None)
    far = tet_gradients.render_gradients(
        foam.mesh.points, foam.density_raw, foam.sh, foam.mesh.tets,
        origins[outside], directions[outside], *(c[outside] for c in cotangents[:3]),
        BACKGROUND, cotangents[3][outside], near, 3.0 - np.sqrt(3.0),
    )  # fmt: skip
    exact_far = reference_gradients(
        foam, origins[outside], directions[outside], [c[outside] for c in cotangents], near
    )
    for a, b in zip(far, exact_far, strict=True):
        np.testing.assert_array_equal(a, b)


def test_non_finite_contributions_are_caught_in_packets(device, rng, monkeypatch):
    """A NaN cotangent makes every contribution of its ray non-finite: the backward
    refuses it, in the scalar kernel and in packets, whose table sums carry the NaN to
    the fixed-point add that counts it."""
    foam = random_foam(rng, n_points=300, sh_degree=1, density_mean=1.0)
    origins, directions = mixed_rays(rng, 37, 29)
    grad_colour = np.zeros((len(origins), 4), np.float32)
    grad_colour[:, :3] = rng.normal(size=(len(origins), 3))
    grad_colour[[3, 40], 1] = np.nan  # (rf.trace's backward refuses these on the host)
    flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
    colour_buf = cl.Buffer(device.context, flags, hostbuf=grad_colour)
    zero_buf = cl.Buffer(device.context, flags, hostbuf=np.zeros(len(origins), np.float32))
    messages = []
    for lanes in (1, 16):
        monkeypatch.setattr(device, "packet_lanes", lanes)
        traced = rf.trace(foam, origins, directions, device=device)
        with pytest.raises(FloatingPointError, match="non-finite") as caught:
            traced.backward_device(colour_buf, zero_buf, 1.0)
        messages.append(str(caught.value))
    counts = [int(message.split()[3]) for message in messages]  # "...produced N non-finite"
    assert 1 <= counts[1] <= counts[0], messages


@pytest.mark.parametrize("packet_lanes", [8, 16])
def test_tiled_window_backward_is_the_scalar_backward(device, rng, monkeypatch, packet_lanes):
    """A camera window walked in tiles of pixels (cl/tet_trace.cl packet_ray) sums the
    scalar backward's gradients (to float rounding), rows after the last whole band
    included."""
    from radfoam_cl.rendering import trace_camera

    foam = random_foam(rng, n_points=300, sh_degree=1, density_mean=1.0)
    for eye in ([0.1, -0.2, 0.05], [0.0, -3.0, 0.5]):
        camera = rf.Camera.pinhole(24, 16, 20.0, 20.0, 12.0, 8.0, rf.look_at(eye, [0, 0, 0]))
        cotangents = cotangent_with_depth_sq(rng, 23 * 13)
        sums = []
        for lanes in (1, packet_lanes):
            monkeypatch.setattr(device, "packet_lanes", lanes)
            traced = trace_camera(foam, camera, device=device, window=(1, 1, 23, 13))
            assert traced.tile_width == 23
            sums.append(traced.backward(*cotangents))
        for name in ("points", "density_raw", "sh", "contribution"):
            assert_packet_sums(getattr(sums[1], name), getattr(sums[0], name), name)
        assert np.abs(sums[0].points).max() > 0


# 16 lanes (the CPU default) at both ends of the SH degrees; 8 lanes at SH 1 only, the
# degree the tiled tests build them for: each (lanes, degree) is a program to compile,
# ~20 s on a cold kernel cache.
@pytest.mark.parametrize(("packet_lanes", "sh_degree"), [(16, 0), (16, 3), (8, 1)])
def test_packet_backward_is_the_scalar_backward(device, rng, monkeypatch, packet_lanes,
                                                sh_degree):  # fmt: skip
    """tet_trace_backward_packet computes each vertex's gradient from the scalar
    expressions in lanes and sums it in its table: the scalar kernel's sums to float
    rounding, for every quadrature tier, near cuts, thresholds, step caps, misses, and a
    ray count that is not a multiple of the lanes."""
    for density_mean in (-4.0, 1.0, 6.0):
        foam = random_foam(rng, n_points=300, sh_degree=sh_degree, density_mean=density_mean)
        origins, directions = mixed_rays(rng, 37, 29)
        origins = np.concatenate([origins, np.full((3, 3), 5.0)])
        directions = np.concatenate([directions, np.ones((3, 3))])
        cotangents = cotangent_with_depth_sq(rng, len(origins))
        for options in ({}, {"near": 0.3, "transmittance_threshold": 0.05}, {"max_steps": 7}):
            sums = []
            for lanes in (1, packet_lanes):
                monkeypatch.setattr(device, "packet_lanes", lanes)
                traced = rf.trace(foam, origins, directions, device=device, **options)
                sums.append(traced.backward(*cotangents))
            for name in ("points", "density_raw", "sh", "contribution"):
                assert_packet_sums(getattr(sums[1], name), getattr(sums[0], name), name)
            assert np.abs(sums[0].points).max() > 0
