"""Float64 reference of the photometric loss (L1 + D-SSIM, 3DGS definition), tests only."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import convolve1d

C1, C2 = 0.01**2, 0.03**2


def gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    x = np.arange(size) - size // 2
    w = np.exp(-(x**2) / (2 * sigma**2))
    return w / w.sum()


def blur(image: np.ndarray) -> np.ndarray:
    """Separable Gaussian on the first two axes, zero padding."""
    w = gaussian_window()
    out = convolve1d(image, w, axis=0, mode="constant", cval=0.0)
    return convolve1d(out, w, axis=1, mode="constant", cval=0.0)


def ssim_map(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x**2
    var_y = blur(y * y) - mu_y**2
    cov = blur(x * y) - mu_x * mu_y
    return ((2 * mu_x * mu_y + C1) * (2 * cov + C2)) / (
        (mu_x**2 + mu_y**2 + C1) * (var_x + var_y + C2)
    )


def data_term(x, y, photometric: str):
    d = x - y
    if photometric == "smooth_l1":  # Huber, beta 1 (torch.nn.SmoothL1Loss)
        return np.where(np.abs(d) < 1, 0.5 * d * d, np.abs(d) - 0.5).mean()
    return np.abs(d).mean()


def loss(x: np.ndarray, y: np.ndarray, ssim_weight: float = 0.2, photometric="l1") -> float:
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    return (1 - ssim_weight) * data_term(x, y, photometric) + ssim_weight * (
        1 - ssim_map(x, y).mean()
    )


def loss_gradient(
    x: np.ndarray, y: np.ndarray, ssim_weight: float = 0.2, photometric="l1"
) -> np.ndarray:
    """dL/dx by the chain rule through each blur (DESIGN.md section 6)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    n = x.size
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x**2
    var_y = blur(y * y) - mu_y**2
    cov = blur(x * y) - mu_x * mu_y
    a1, a2 = 2 * mu_x * mu_y + C1, 2 * cov + C2
    b1, b2 = mu_x**2 + mu_y**2 + C1, var_x + var_y + C2
    s = a1 * a2 / (b1 * b2)
    ds_dmu = s * (2 * mu_y / a1 - 2 * mu_x / b1)
    ds_dvar = -s / b2
    ds_dcov = 2 * s / a2
    # mu_x = G x; var_x = G x^2 - mu_x^2; cov = G xy - mu_x mu_y; G is symmetric.
    grad_ssim = (
        blur(ds_dmu - 2 * ds_dvar * mu_x - ds_dcov * mu_y)
        + 2 * x * blur(ds_dvar)
        + y * blur(ds_dcov)
    ) / n
    d = x - y
    data = np.where(np.abs(d) < 1, d, np.sign(d)) if photometric == "smooth_l1" else np.sign(d)
    return (1 - ssim_weight) * data / n - ssim_weight * grad_ssim


def distortion(alpha, depth, depth_sq, eps_sq):
    """Per ray R = (alpha E2 - E1^2) / (E1^2 + eps^2) (cl/loss.cl distortion_gradient)."""
    alpha, e1, e2 = (np.asarray(v, np.float64) for v in (alpha, depth, depth_sq))
    return (alpha * e2 - e1 * e1) / (e1 * e1 + eps_sq)


def distortion_gradient(alpha, depth, depth_sq, eps_sq):
    """dR/dalpha, dR/dE1, dR/dE2 per ray, by hand."""
    alpha, e1, e2 = (np.asarray(v, np.float64) for v in (alpha, depth, depth_sq))
    d = e1 * e1 + eps_sq
    n = alpha * e2 - e1 * e1
    return e2 / d, (-2 * e1 * d - 2 * e1 * n) / d**2, alpha / d
