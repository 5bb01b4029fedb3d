"""Photometric loss (L1 + D-SSIM, 3DGS definition) and PSNR on the device vs float64."""

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from radfoam_cl.loss import photometric_loss
from radfoam_cl.reference import loss as ref


def images(rng, height=23, width=31):
    target = rng.uniform(0, 1, (height, width, 3))
    pred = np.clip(target + rng.normal(0, 0.15, target.shape), 0, 1)
    return pred, target


@pytest.mark.parametrize("photometric", ["l1", "smooth_l1"])
def test_reference_gradient_matches_finite_differences(rng, photometric):
    pred, target = images(rng, 12, 14)
    grad = ref.loss_gradient(pred, target, photometric=photometric)
    h = 1e-6
    for _ in range(12):
        index = tuple(int(rng.integers(s)) for s in pred.shape)
        plus, minus = pred.copy(), pred.copy()
        plus[index] += h
        minus[index] -= h
        numeric = (
            ref.loss(plus, target, photometric=photometric)
            - ref.loss(minus, target, photometric=photometric)
        ) / (2 * h)
        assert abs(grad[index] - numeric) <= 1e-9 + 1e-5 * abs(numeric)


@pytest.mark.parametrize("photometric", ["l1", "smooth_l1"])
@pytest.mark.parametrize("ssim_weight", [0.0, 0.2, 1.0])
def test_kernel_matches_reference(device, rng, ssim_weight, photometric):
    pred, target = images(rng)
    values, grad = photometric_loss(
        pred, target, ssim_weight, device=device, photometric=photometric
    )
    assert np.isfinite(grad).all()
    want_loss = ref.loss(pred, target, ssim_weight, photometric)
    assert values.loss == pytest.approx(want_loss, abs=1e-5)
    assert values.ssim == pytest.approx(ref.ssim_map(pred, target).mean(), abs=1e-5)
    assert values.l1 == pytest.approx(np.abs(pred - target).mean(), abs=1e-6)
    mse = ((pred - target) ** 2).mean()
    assert values.psnr == pytest.approx(-10 * np.log10(mse), abs=1e-3)
    want = ref.loss_gradient(pred, target, ssim_weight, photometric)
    np.testing.assert_allclose(grad, want, atol=1e-5 * np.abs(want).max())


def test_smooth_l1_is_half_the_squared_error_on_colours(device, rng):
    """Colours differ by less than 1, so the official SmoothL1 is (x - y)^2 / 2."""
    pred, target = images(rng)
    values, _ = photometric_loss(pred, target, 0.0, device=device, photometric="smooth_l1")
    assert values.loss == pytest.approx(0.5 * ((pred - target) ** 2).mean(), rel=1e-5)
    with pytest.raises(ValueError, match="photometric must be one of"):
        photometric_loss(pred, target, device=device, photometric="l2")


def test_stacked_patches_are_independent_images(device, rng):
    """Patches of several views stacked in rows: the loss is the mean of the patches'
    losses (SSIM padded at every patch's edge), the gradient each patch's over their count."""
    patches = [images(rng, 9, 13) for _ in range(3)]
    pred = np.concatenate([p for p, _ in patches])
    target = np.concatenate([t for _, t in patches])
    values, grad = photometric_loss(pred, target, 0.2, device=device, block_height=9)
    want_loss = np.mean([ref.loss(p, t, 0.2) for p, t in patches])
    assert values.loss == pytest.approx(want_loss, abs=1e-5)
    want = np.concatenate([ref.loss_gradient(p, t, 0.2) for p, t in patches]) / len(patches)
    np.testing.assert_allclose(grad, want, atol=1e-5 * np.abs(want).max())
    whole, _ = photometric_loss(pred, target, 0.2, device=device)
    assert abs(whole.loss - values.loss) > 1e-4  # the blocks do change the SSIM
    with pytest.raises(ValueError, match="block_height"):
        photometric_loss(pred, target, device=device, block_height=10)


def test_identical_images_give_perfect_ssim(device, rng):
    _, target = images(rng)
    values, grad = photometric_loss(target, target, device=device)
    assert values.ssim == pytest.approx(1.0, abs=1e-5) and values.l1 == 0.0
    assert np.abs(grad).max() < 1e-6


def test_ssim_agrees_with_skimage_away_from_the_border(rng):
    """skimage with these options is the same map; it only averages after cropping."""
    pred, target = images(rng, 40, 40)
    ours = ref.ssim_map(pred, target)
    _, theirs = structural_similarity(
        pred,
        target,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1.0,
        channel_axis=2,
        full=True,
    )
    np.testing.assert_allclose(ours[5:-5, 5:-5], theirs[5:-5, 5:-5], atol=1e-6)


def test_bad_shapes_rejected(device):
    with pytest.raises(ValueError, match="H, W, 3"):
        photometric_loss(np.zeros((4, 4, 3)), np.zeros((4, 5, 3)), device=device)


def test_distortion_reference_gradient_matches_finite_differences(rng):
    alpha, depth = rng.uniform(0.1, 1.0, 20), rng.uniform(0.0, 3.0, 20)
    depth_sq = depth**2 / alpha + rng.uniform(0.0, 1.0, 20)  # alpha E2 >= E1^2
    analytic = ref.distortion_gradient(alpha, depth, depth_sq, 0.05**2)
    h = 1e-6
    for k, values in enumerate((alpha, depth, depth_sq)):
        args_plus = [v + h if v is values else v for v in (alpha, depth, depth_sq)]
        args_minus = [v - h if v is values else v for v in (alpha, depth, depth_sq)]
        numeric = (ref.distortion(*args_plus, 0.05**2) - ref.distortion(*args_minus, 0.05**2)) / (
            2 * h
        )
        np.testing.assert_allclose(analytic[k], numeric, rtol=1e-5, atol=1e-6)


def test_distortion_kernel_matches_reference(device, rng):
    """The kernel on a real trace: its value and gradients against the reference from
    the trace's own alpha, depth and depth_sq."""
    import pyopencl as cl
    from conftest import inside_rays, random_foam

    import radfoam_cl as rf
    from radfoam_cl.loss import DistortionLoss

    foam = random_foam(rng, n_points=150, sh_degree=1, density_mean=0.5)
    origins, directions = inside_rays(rng, 30)
    traced = rf.trace(foam, origins, directions, device=device)
    out = traced.output()
    n = len(origins)
    start = np.zeros((n, 4), np.float32)
    start[:, 3] = rng.normal(size=n)  # the photometric dL/dalpha it adds to
    grad_colour = cl.Buffer(
        device.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=start
    )
    distortion = DistortionLoss(device, eps=0.05)
    depth_buf, depth_sq_buf = distortion.add(traced, grad_colour, weight=0.5)
    got = {name: np.empty(n, np.float32) for name in ("depth", "depth_sq")}
    cl.enqueue_copy(device.queue, got["depth"], depth_buf)
    cl.enqueue_copy(device.queue, got["depth_sq"], depth_sq_buf)
    colour = np.empty((n, 4), np.float32)
    cl.enqueue_copy(device.queue, colour, grad_colour)
    g_alpha, g_depth, g_depth_sq = ref.distortion_gradient(
        out.alpha, out.depth, out.depth_sq, 0.05**2
    )
    value = ref.distortion(out.alpha, out.depth, out.depth_sq, 0.05**2)
    assert np.all(value > -1e-3), "the spread is a sum of squares (up to rounding)"
    np.testing.assert_allclose(distortion.mean_value(), value.mean(), rtol=1e-4)
    np.testing.assert_allclose(got["depth"], 0.5 / n * g_depth, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(got["depth_sq"], 0.5 / n * g_depth_sq, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(colour[:, 3], start[:, 3] + 0.5 / n * g_alpha, rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(colour[:, :3], start[:, :3])
