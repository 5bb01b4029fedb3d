"""Photometric loss on the device (cl/loss.cl): L = (1 - lambda) L1 + lambda (1 - SSIM).

SSIM is the 3DGS definition (11-tap Gaussian, sigma 1.5, zero padding, mean over the
full map and all channels); see DESIGN.md section 6 for how it differs from skimage's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .device import Device, get_device

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5


def gaussian_weights() -> np.ndarray:
    offsets = np.arange(SSIM_WINDOW) - SSIM_WINDOW // 2
    weights = np.exp(-(offsets**2) / (2 * SSIM_SIGMA**2))
    return (weights / weights.sum()).astype(np.float32)


@dataclass
class LossValues:
    loss: float
    l1: float  # mean |x - y| over pixels and channels
    ssim: float  # 3DGS SSIM
    mse: float

    @property
    def psnr(self) -> float:
        return float(-10.0 * np.log10(max(self.mse, 1e-12)))


# The data terms PhotometricLoss offers (cl/loss.cl loss_gradient).
PHOTOMETRIC_TERMS = ("l1", "smooth_l1")


class PhotometricLoss:
    """Device buffers and launches of the loss for crops of one size (reallocated when
    the size changes). ``compute`` leaves the gradient on the device; ``values`` reads
    the few partial sums back."""

    def __init__(
        self, device: Device | None = None, ssim_weight: float = 0.2, photometric: str = "l1"
    ):
        """``photometric``: the data term, "l1" (|x - y|) or "smooth_l1" (the official
        Radiant Foam code's SmoothL1, Huber with beta 1: (x - y)^2 / 2 on colours)."""
        import pyopencl as cl

        if not 0.0 <= ssim_weight <= 1.0:
            raise ValueError("ssim_weight must be in [0, 1]")
        self.device = device or get_device()
        self.ssim_weight = float(ssim_weight)
        if photometric not in PHOTOMETRIC_TERMS:
            raise ValueError(
                f"photometric must be one of {', '.join(PHOTOMETRIC_TERMS)}, got {photometric!r}"
            )
        self.photometric = photometric
        self._size = None
        self.weights = cl.Buffer(
            self.device.context,
            cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
            hostbuf=gaussian_weights(),
        )

    def _allocate(self, width: int, height: int):
        import pyopencl as cl

        if self._size == (width, height):
            return
        ctx, rw, n = self.device.context, cl.mem_flags.READ_WRITE, width * height
        self.moments = cl.Buffer(ctx, rw, size=4 * 15 * n)
        self.scratch = cl.Buffer(ctx, rw, size=4 * 15 * n)
        self.gradient_planes = cl.Buffer(ctx, rw, size=4 * 9 * n)
        self.pixel_terms = cl.Buffer(ctx, rw, size=16 * n)
        self.grad_colour = cl.Buffer(ctx, rw, size=16 * n)
        # The tree reduction of partial_sums needs a power-of-two work-group size.
        sums = self.device.kernel("loss", "partial_sums")
        self.sums_local = 1 << (self.device.local_size(sums).bit_length() - 1)
        self.n_groups = -(-n // self.sums_local)
        self.partials = cl.Buffer(ctx, rw, size=16 * self.n_groups)
        self._size = (width, height)

    def _blur(self, planes, n_planes: int, width: int, height: int, block_height: int):
        """Separable blur of ``planes`` in place (through the scratch buffer)."""
        kernel = self.device.kernel("loss", "gaussian_blur")
        args = (np.int32(width), np.int32(height), np.int32(block_height), np.int32(n_planes))
        # One work-item per row, then per column, of every plane.
        self.device.launch(kernel, height * n_planes, *args, np.int32(1), self.weights, planes,
                           self.scratch)  # fmt: skip
        self.device.launch(kernel, width * n_planes, *args, np.int32(0), self.weights,
                           self.scratch, planes)  # fmt: skip

    def compute(
        self,
        pred_buf,
        target_buf,
        width: int,
        height: int,
        target_width: int,
        offset=(0, 0),
        block_height: int | None = None,
    ):
        """Loss of the h x w prediction ``pred_buf`` (float4 [h*w]) against the window at
        ``offset`` (x, y) of ``target_buf`` (float4 [H*W], row length target_width).
        ``block_height``: the rows are independent images of this many rows each (the
        default: one image), SSIM the mean of theirs (patches of several views).
        Returns the gradient buffer (float4 [h*w]: dL/drgb, 0)."""
        block_height = height if block_height is None else int(block_height)
        if block_height < 1 or height % block_height:
            raise ValueError(f"block_height {block_height} must divide the height {height}")
        self._allocate(width, height)
        dev = self.device
        n = width * height
        geometry = (
            np.int32(width),
            np.int32(height),
            np.int32(target_width),
            np.array(offset, dtype=np.int32),
        )
        dev.launch(
            dev.kernel("loss", "ssim_moments"), n, *geometry, pred_buf, target_buf, self.moments
        )
        self._blur(self.moments, 15, width, height, block_height)
        dev.launch(
            dev.kernel("loss", "ssim_terms"),
            n,
            *geometry,
            pred_buf,
            target_buf,
            self.moments,
            self.gradient_planes,
            self.pixel_terms,
        )
        self._blur(self.gradient_planes, 9, width, height, block_height)
        dev.launch(
            dev.kernel("loss", "loss_gradient"),
            n,
            *geometry,
            np.float32(self.ssim_weight),
            np.int32(self.photometric == "smooth_l1"),
            pred_buf,
            target_buf,
            self.gradient_planes,
            self.grad_colour,
        )
        return self.grad_colour

    def values(self) -> LossValues:
        import pyopencl as cl

        width, height = self._size
        n = width * height
        dev = self.device
        dev.launch(
            dev.kernel("loss", "partial_sums"),
            n,
            np.int32(n),
            self.pixel_terms,
            cl.LocalMemory(16 * self.sums_local),
            self.partials,
            local_size=self.sums_local,
        )
        partials = np.empty((self.n_groups, 4), dtype=np.float32)
        cl.enqueue_copy(dev.queue, partials, self.partials)
        l1, ssim, sse, huber = partials.astype(np.float64).sum(axis=0) / (3.0 * n)
        data = huber if self.photometric == "smooth_l1" else l1
        loss = (1.0 - self.ssim_weight) * data + self.ssim_weight * (1.0 - ssim)
        return LossValues(float(loss), float(l1), float(ssim), float(sse))


class PixelSamples:
    """Several rays per pixel (cl/loss.cl mean_of_samples / spread_to_samples): the
    mean colour of a pixel's samples for the loss, and the loss gradient spread back to
    them. Buffers are kept per size."""

    def __init__(self, device: Device):
        self.device = device
        self._size = None

    def _allocate(self, n: int, n_samples: int):
        import pyopencl as cl

        if self._size == (n, n_samples):
            return
        ctx, rw = self.device.context, cl.mem_flags.READ_WRITE
        self.mean = cl.Buffer(ctx, rw, size=16 * n)
        self.grad_samples = cl.Buffer(ctx, rw, size=16 * n * n_samples)
        self._size = (n, n_samples)

    def mean_colour(self, colour_buf, n: int, n_samples: int):
        """float4 [n] mean of the n_samples consecutive blocks of n colours."""
        self._allocate(n, n_samples)
        dev = self.device
        kernel = dev.kernel("loss", "mean_of_samples")
        dev.launch(kernel, n, np.int32(n), np.int32(n_samples), colour_buf, self.mean)
        return self.mean

    def spread(self, grad_mean_buf, n: int, n_samples: int):
        """float4 [n_samples * n]: each sample's share of the gradient of its mean."""
        self._allocate(n, n_samples)
        dev = self.device
        kernel = dev.kernel("loss", "spread_to_samples")
        dev.launch(kernel, n, np.int32(n), np.int32(n_samples), grad_mean_buf, self.grad_samples)
        return self.grad_samples


class _RayRegularizer:
    """Per-ray device buffers of a regularizer, allocated once per ray count, and the
    mean of its per-ray ``value`` buffer."""

    def __init__(self, device: Device):
        self.device = device
        self._n = 0

    def _allocate(self, n: int, **bytes_per_ray: int) -> None:
        """Buffers ``value`` (one float per ray) and each name in ``bytes_per_ray``."""
        import pyopencl as cl

        if n == self._n:
            return
        ctx, rw = self.device.context, cl.mem_flags.READ_WRITE
        for name, size in {"value": 4, **bytes_per_ray}.items():
            setattr(self, name, cl.Buffer(ctx, rw, size=size * n))
        self._n = n

    def mean_value(self) -> float:
        """The regularizer (before its weight) averaged over the last call's rays."""
        import pyopencl as cl

        values = np.empty(self._n, dtype=np.float32)
        cl.enqueue_copy(self.device.queue, values, self.value)
        return float(values.mean()) if self._n else 0.0


class DistortionLoss(_RayRegularizer):
    """The distortion regularizer (cl/loss.cl ``distortion_gradient``): per ray, the
    spread of the compositing weights along it relative to their mean depth. ``add``
    puts ``weight`` x its mean gradient over the rays into the photometric gradient's
    dL/dalpha and returns the depth and depth_sq gradient buffers for the backward."""

    def __init__(self, device: Device, eps: float = 0.05):
        super().__init__(device)
        self.eps_sq = float(eps) ** 2

    def add(self, traced, grad_colour_buf, weight: float):
        n = traced.n_rays
        self._allocate(n, grad_depth=4, grad_depth_sq=4)
        self.device.launch(
            self.device.kernel("loss", "distortion_gradient"),
            n,
            np.int32(n),
            traced.colour_buf,
            traced.depth_buf,
            traced.depth_sq_buf,
            np.float32(weight / n),
            np.float32(self.eps_sq),
            grad_colour_buf,
            self.grad_depth,
            self.grad_depth_sq,
            self.value,
        )
        return self.grad_depth, self.grad_depth_sq


class QuantileLoss(_RayRegularizer):
    """The depth-quantile regularizer (cl/loss.cl ``quantile_gradient``; the official
    Radiant Foam code's): per ray |D(q0) - D(q1)| for two transmittance levels drawn
    per ray and step (``levels``, on the device from a hash of the seed). ``gradient``
    returns weight x its mean gradient over the rays, for the backward pass (unreached
    rays count 0 in ``mean_value``)."""

    def levels(self, n: int, seed: int):
        """A device buffer of n float2 transmittance levels (descending) for ``seed``."""
        self._allocate(n, levels_buf=8, grad=8)
        self.device.launch(
            self.device.kernel("loss", "draw_quantile_levels"),
            n,
            np.int32(n),
            np.uint32(seed & 0xFFFFFFFF),
            self.levels_buf,
        )
        return self.levels_buf

    def gradient(self, traced, weight: float):
        n = traced.n_rays
        self.device.launch(
            self.device.kernel("loss", "quantile_gradient"),
            n,
            np.int32(n),
            traced.quantiles_buf,
            np.float32(weight / n),
            self.grad,
            self.value,
        )
        return self.grad


def photometric_loss(
    pred: np.ndarray,
    target: np.ndarray,
    ssim_weight: float = 0.2,
    device: Device | None = None,
    block_height: int | None = None,
    photometric: str = "l1",
) -> tuple[LossValues, np.ndarray]:
    """Host convenience (tests, evaluation): loss values and dL/dpred for (H, W, 3);
    ``block_height`` as in PhotometricLoss.compute."""
    import pyopencl as cl

    pred = np.asarray(pred, dtype=np.float32)
    target = np.asarray(target, dtype=np.float32)
    if pred.shape != target.shape or pred.ndim != 3 or pred.shape[2] != 3:
        raise ValueError(
            f"pred and target must both be (H, W, 3), got {pred.shape}, {target.shape}"
        )
    height, width, _ = pred.shape
    loss = PhotometricLoss(device, ssim_weight, photometric)
    ctx, ro = loss.device.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR

    def upload(image):
        padded = np.zeros((height * width, 4), dtype=np.float32)
        padded[:, :3] = image.reshape(-1, 3)
        return cl.Buffer(ctx, ro, hostbuf=padded)

    grad_buf = loss.compute(
        upload(pred), upload(target), width, height, width, block_height=block_height
    )
    grad = np.empty((height * width, 4), dtype=np.float32)
    cl.enqueue_copy(loss.device.queue, grad, grad_buf)
    return loss.values(), grad[:, :3].reshape(height, width, 3)
