"""Voronoi field kernels (cl/voronoi_trace.cl) vs the float64 brute-force reference:
forward for SH 0-3 from inside and outside the points, gradients (positions, density,
SH, through rgb, alpha, depth and its second moment) vs central differences."""

import numpy as np
import pytest
from conftest import assert_finite, inside_rays, outside_rays

import radfoam_cl as rf
from radfoam_cl.reference import voronoi_render as ref

BACKGROUND = (0.2, 0.3, 0.4)


def voronoi_foam(rng, n_points=200, sh_degree=1, density_mean=0.0):
    points = rng.uniform(-1.0, 1.0, (n_points, 3))
    density_raw = rng.normal(density_mean, 1.5, n_points)
    sh = rng.normal(0.0, 0.3, (n_points, (sh_degree + 1) ** 2, 3))
    return rf.Foam(points, density_raw, sh, field="voronoi")


def unit(directions):
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)


def compare(foam, origins, directions, device, threshold=0.0, near=0.0):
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
    want = ref.render_rays(
        foam.mesh.points,
        foam.density_raw,
        foam.sh,
        origins,
        unit(directions),
        BACKGROUND,
        threshold,
        near,
    )
    for got, expected in zip((out.rgb, out.alpha, out.depth, out.depth_sq), want, strict=True):
        np.testing.assert_allclose(got, expected, atol=1e-4, rtol=1e-3)
    return out


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
@pytest.mark.parametrize("density_mean", [-4.0, 0.0, 4.0], ids=["thin", "medium", "dense"])
def test_forward_matches_reference(device, rng, sh_degree, density_mean):
    foam = voronoi_foam(rng, sh_degree=sh_degree, density_mean=density_mean)
    for origins, directions in (inside_rays(rng, 40), outside_rays(rng, 40)):
        out = compare(foam, origins, directions, device)
        assert (out.steps > 0).all()


def test_default_threshold_and_near_distance(device, rng):
    foam = voronoi_foam(rng, density_mean=2.0)
    origins, directions = inside_rays(rng, 40)
    stopped = compare(foam, origins, directions, device, threshold=1e-2)
    full = compare(foam, origins, directions, device)
    assert stopped.steps.sum() < full.steps.sum()
    compare(foam, origins, directions, device, near=0.3)


def test_rays_leaving_through_unbounded_cells_see_the_background(device, rng):
    """Rays from outside pointing away from the points: a ray whose cell has no plane
    ahead (unbounded) integrates nothing; others still cross unbounded hull cells."""
    foam = voronoi_foam(rng)
    origins = unit(rng.normal(size=(60, 3))) * 3.0
    out = compare(foam, origins, origins, device)
    escaped = out.steps == 0
    assert escaped.any()
    np.testing.assert_array_equal(out.alpha[escaped], 0.0)
    np.testing.assert_allclose(out.rgb[escaped], np.tile(BACKGROUND, (escaped.sum(), 1)), atol=1e-7)


@pytest.mark.parametrize("near", [0.0, 0.25])
def test_gradients_match_finite_differences_of_the_reference(device, rng, near):
    foam = voronoi_foam(rng, n_points=30, density_mean=0.5)
    origins, directions = inside_rays(rng, 12, extent=0.6)
    directions = unit(directions)
    weights = (
        rng.normal(size=(12, 3)),
        rng.normal(size=12),
        0.1 * rng.normal(size=12),
        0.01 * rng.normal(size=12),
    )
    traced = rf.trace(
        foam, origins, directions, transmittance_threshold=0.0, device=device, near=near
    )
    grads = traced.backward(*weights)
    assert_finite(grads.points, grads.density_raw, grads.sh)
    want = ref.render_gradients(
        foam.mesh.points,
        foam.density_raw.astype(np.float64),
        foam.sh.astype(np.float64),
        origins,
        directions,
        weights,
        near,
    )
    for got, expected in zip((grads.points, grads.density_raw, grads.sh), want, strict=True):
        np.testing.assert_allclose(got, expected, atol=2e-4 * np.abs(expected).max())
    # Every ray's compositing weight reaches the cells it crossed: their sum is alpha.
    alpha = traced.output().alpha
    assert grads.contribution.sum() == pytest.approx(alpha.sum(), rel=1e-4)
    again = rf.trace(
        foam, origins, directions, transmittance_threshold=0.0, device=device, near=near
    )
    np.testing.assert_array_equal(again.backward(*weights).points, grads.points)


def test_near_gradient_scale(device, rng):
    """near_gradient_distance rho on one ray: each crossed cell's SH gradient (its own
    segment's colour gradient alone) is the exact one times min(1, (t_mid / rho)^2)."""
    foam = voronoi_foam(rng, n_points=40, density_mean=-1.0)
    origin, direction = np.array([[-0.9, 0.05, 0.02]]), unit(np.array([[1.0, 0.1, -0.05]]))
    weights = (rng.normal(size=(1, 3)), np.zeros(1), np.zeros(1), np.zeros(1))
    traced = rf.trace(foam, origin, direction, transmittance_threshold=0.0, device=device)
    exact = traced.backward(*weights).sh
    rho = 1.2
    scaled = traced.backward(*weights, near_gradient_distance=rho).sh
    segments = ref.cell_segments(foam.mesh.points, origin[0], direction[0])
    assert len(segments) >= 4 and len({c for c, _, _ in segments}) == len(segments)
    for cell, t_in, t_out in segments:
        factor = min(1.0, (0.5 * (t_in + t_out) / rho) ** 2)
        np.testing.assert_allclose(
            scaled[cell], factor * exact[cell], rtol=1e-5, atol=1e-6 * np.abs(exact).max()
        )
    assert any(0.5 * (t_in + t_out) < 0.5 * rho for _, t_in, t_out in segments)
