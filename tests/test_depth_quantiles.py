"""Depth quantiles (cl/depth_quantiles.h) and the depth-quantile regularizer: the
kernels' D(q) against the float64 reference (root search on the reference fields'
density pieces) for both fields, inside and outside rays, with and without a near cut;
their VJP against central differences of the reference; the levels and loss kernels;
a training run with the regularizer on."""

import numpy as np
import pytest
from conftest import assert_packet_sums, inside_rays, outside_rays, random_foam, tiny_config

import radfoam_cl as rf
from radfoam_cl.reference import depth_quantiles as ref


def field_foam(rng, field, n_points, density_mean=0.5):
    base = random_foam(rng, n_points, sh_degree=1, density_mean=density_mean)
    return rf.Foam(base.points, base.density_raw, base.sh, field=field)


def rays(rng, n_inside, n_outside, extent=0.7):
    o_in, d_in = inside_rays(rng, n_inside, extent)
    o_out, d_out = outside_rays(rng, n_outside)
    directions = np.concatenate([d_in, d_out])
    return np.concatenate([o_in, o_out]), directions / np.linalg.norm(directions, axis=1)[:, None]


def random_levels(rng, n):
    return np.sort(rng.uniform(0.05, 0.95, (n, 2)), axis=1)[:, ::-1].copy()


def pieces_function(foam, near):
    """pieces_of(params, origin, direction) for the reference, params = [points, density]."""
    if foam.field == "tet":
        tets = foam.mesh.tets
        return lambda p, o, d: ref.tet_pieces(p[0], p[1], tets, o, d, near)
    return lambda p, o, d: ref.voronoi_pieces(p[0], p[1], o, d, near)


def reference_depths(foam, origins, directions, levels, near):
    pieces_of = pieces_function(foam, near)
    params = [foam.mesh.points, foam.density_raw.astype(np.float64)]
    return np.array(
        [
            ref.quantile_depths(pieces_of(params, o, d), q)
            for o, d, q in zip(origins, directions, levels, strict=True)
        ]
    )


@pytest.mark.parametrize("field", ["tet", "voronoi"])
@pytest.mark.parametrize("near", [0.0, 0.3])
def test_quantile_depths_match_reference(device, rng, field, near):
    foam = field_foam(rng, field, 150)
    origins, directions = rays(rng, 25, 25)
    levels = random_levels(rng, 50)
    traced = rf.trace(
        foam, origins, directions, transmittance_threshold=0.0, device=device, near=near,
        depth_quantiles=levels,
    )  # fmt: skip
    got = traced.output().quantile_depth
    want = reference_depths(foam, origins, directions, levels, near)
    reached = np.isfinite(want)
    assert 0.3 < reached.mean() < 1.0  # both kinds of rays are tested
    np.testing.assert_array_equal(np.isfinite(got), reached)
    np.testing.assert_allclose(got[reached], want[reached], atol=2e-5)
    both = reached.all(axis=1)
    assert (got[both, 0] <= got[both, 1]).all()  # levels descending: D0 first
    assert (got[reached] >= near).all()


@pytest.mark.parametrize("field", ["tet", "voronoi"])
def test_quantiles_change_nothing_else(device, rng, field):
    """The same rgb, alpha, depth and (with a zero quantile cotangent) gradients. With
    quantiles the tet field traces one ray per work-item; without, on a CPU, in packets,
    whose gradients equal the scalar kernel's to float rounding (test_gradients.py)."""
    foam = field_foam(rng, field, 120)
    origins, directions = rays(rng, 20, 20)
    cotangent = (rng.normal(size=(40, 3)), rng.normal(size=40), rng.normal(size=40))
    plain = rf.trace(foam, origins, directions, device=device)
    with_q = rf.trace(
        foam, origins, directions, device=device, depth_quantiles=random_levels(rng, 40)
    )
    a, b = plain.output(), with_q.output()
    for name in ("rgb", "alpha", "depth", "depth_sq", "steps"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.quantile_depth is None and b.quantile_depth.shape == (40, 2)
    ga = plain.backward(*cotangent)
    gb = with_q.backward(*cotangent, grad_quantile_depth=np.zeros((40, 2)))
    packets = field == "tet" and device.packet_lanes > 1
    for name in ("points", "density_raw", "sh"):
        got, want = getattr(ga, name), getattr(gb, name)
        if packets:
            assert_packet_sums(got, want, name)
        else:
            np.testing.assert_array_equal(got, want, err_msg=name)


@pytest.mark.parametrize(
    ("field", "near"), [("tet", 0.0), ("tet", 0.25), ("voronoi", 0.0), ("voronoi", 0.25)]
)
def test_quantile_gradients_match_finite_differences(device, rng, field, near):
    foam = field_foam(rng, field, 24)
    origins, directions = rays(rng, 5, 5, extent=0.6)
    levels = random_levels(rng, 10)
    weights = rng.normal(size=(10, 2))
    traced = rf.trace(
        foam, origins, directions, transmittance_threshold=0.0, device=device, near=near,
        depth_quantiles=levels,
    )  # fmt: skip
    grads = traced.backward(np.zeros((10, 3)), grad_quantile_depth=weights)
    assert np.isfinite(traced.output().quantile_depth).mean() > 0.5
    params = [foam.mesh.points.copy(), foam.density_raw.astype(np.float64)]
    want = ref.quantile_gradients(
        pieces_function(foam, near), params, list(zip(origins, directions, strict=True)),
        levels, weights,
    )  # fmt: skip
    got_all = (grads.points, grads.density_raw)
    for name, got, expected in zip(("points", "density_raw"), got_all, want, strict=True):
        assert np.isfinite(got).all()
        np.testing.assert_allclose(got, expected, atol=1e-4 * np.abs(expected).max(), err_msg=name)
    assert not grads.sh.any()  # D does not depend on colour


def test_quantile_cotangent_needs_quantile_rays(device, rng):
    foam = field_foam(rng, "tet", 60)
    origins, directions = rays(rng, 4, 0)
    traced = rf.trace(foam, origins, directions, device=device)
    with pytest.raises(ValueError, match="depth_quantiles"):
        traced.backward(np.zeros((4, 3)), grad_quantile_depth=np.zeros((4, 2)))
    for bad in (np.full((4, 2), 1.0), np.zeros((4, 2)), np.full((3, 2), 0.5)):
        with pytest.raises(ValueError, match="depth_quantiles"):
            rf.trace(foam, origins, directions, device=device, depth_quantiles=bad)


def test_levels_are_uniform_descending_and_seeded(device):
    from radfoam_cl.loss import QuantileLoss

    loss = QuantileLoss(device)
    n = 20000
    import pyopencl as cl

    def draw(seed):
        out = np.empty((n, 2), np.float32)
        cl.enqueue_copy(device.queue, out, loss.levels(n, seed))
        return out

    first = draw(7)
    np.testing.assert_array_equal(first, draw(7))
    assert not np.array_equal(first, draw(8))
    assert ((first > 0) & (first < 1)).all() and (first[:, 0] >= first[:, 1]).all()
    # max and min of two uniforms: means 2/3 and 1/3.
    np.testing.assert_allclose(first.mean(axis=0), [2 / 3, 1 / 3], atol=0.01)


def test_quantile_loss_gradient_matches_numpy(device, rng):
    import pyopencl as cl

    from radfoam_cl.loss import QuantileLoss

    n = 64
    foam = field_foam(rng, "voronoi", 100)
    origins, directions = rays(rng, 32, 32)
    loss = QuantileLoss(device)
    traced = rf.trace(foam, origins, directions, device=device, depth_quantiles=loss.levels(n, 3))
    grad_buf = loss.gradient(traced, 0.5)
    grad = np.empty((n, 2), np.float32)
    cl.enqueue_copy(device.queue, grad, grad_buf)
    depths = traced.output().quantile_depth
    reached = np.isfinite(depths).all(axis=1)
    assert 0 < reached.sum() < n
    sign = np.sign(depths[:, 1] - depths[:, 0])
    want = np.where(reached[:, None], 0.5 / n * np.stack([-sign, sign], axis=1), 0.0)
    np.testing.assert_allclose(grad, want, rtol=1e-6)
    gap = np.abs(depths[:, 1] - depths[:, 0])
    assert loss.mean_value() == pytest.approx(np.where(reached, gap, 0).mean(), rel=1e-5)


@pytest.mark.parametrize("field", ["tet", "voronoi"])
def test_training_with_the_quantile_regularizer(device, tiny_scene, field):
    from radfoam_cl.data.dataset import load_dataset
    from radfoam_cl.train import Trainer

    dataset = load_dataset(tiny_scene, "train")
    config = tiny_config(iterations=30, quantile_weight=0.05, field=field)
    runs = [Trainer(config, dataset, device).train(progress=False) for _ in range(2)]
    gaps = [record["quantile_gap"] for record in runs[0].log]
    assert all(np.isfinite(gaps)) and max(gaps) > 0
    np.testing.assert_array_equal(runs[0].foam.points, runs[1].foam.points)  # seeded levels
    plain = Trainer(tiny_config(iterations=30, field=field), dataset, device).train(progress=False)
    assert not np.array_equal(plain.foam.density_raw, runs[0].foam.density_raw)
