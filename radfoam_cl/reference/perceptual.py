"""Float64 reference of LPIPS (AlexNet, v0.1 heads), written for clarity: each
convolution is a sum over its kernel offsets of shifted images times the offset's
channel matrix, each max-pool a maximum over the nine offsets of its window.
radfoam_cl/perceptual.py (float32, sliding windows and one matrix product per layer) is
tested against it."""

from __future__ import annotations

import numpy as np

from ..perceptual import CONV_GEOMETRY, NORMALIZE_EPS, POOL_AFTER, SCALE, SHIFT, load_weights


def conv2d(x: np.ndarray, kernel: np.ndarray, bias: np.ndarray, stride: int, pad: int):
    """Cross-correlation of x [H, W, in] with kernel [kh, kw, in, out], zero padding."""
    kh, kw, _, c_out = kernel.shape
    padded = np.pad(x, ((pad, pad), (pad, pad), (0, 0)))
    out_h = (padded.shape[0] - kh) // stride + 1
    out_w = (padded.shape[1] - kw) // stride + 1
    out = np.zeros((out_h, out_w, c_out)) + bias
    for i in range(kh):
        for j in range(kw):
            rows = padded[i : i + stride * (out_h - 1) + 1 : stride]
            window = rows[:, j : j + stride * (out_w - 1) + 1 : stride]
            out += window @ kernel[i, j]
    return out


def max_pool_3x3_stride_2(x: np.ndarray) -> np.ndarray:
    out_h, out_w = (x.shape[0] - 3) // 2 + 1, (x.shape[1] - 3) // 2 + 1
    out = np.full((out_h, out_w, x.shape[2]), -np.inf)
    for i in range(3):
        for j in range(3):
            out = np.maximum(out, x[i : i + 2 * out_h - 1 : 2, j : j + 2 * out_w - 1 : 2])
    return out


def alexnet_relu_outputs(image: np.ndarray) -> list[np.ndarray]:
    weights = load_weights()
    x = (np.asarray(image, np.float64) * 2.0 - 1.0 - SHIFT) / SCALE
    outputs = []
    for layer, (stride, pad) in enumerate(CONV_GEOMETRY):
        kernel = weights.kernels[layer].astype(np.float64)
        bias = weights.biases[layer].astype(np.float64)
        x = np.maximum(conv2d(x, kernel, bias, stride, pad), 0.0)
        outputs.append(x)
        if POOL_AFTER[layer]:
            x = max_pool_3x3_stride_2(x)
    return outputs


def lpips(image_a: np.ndarray, image_b: np.ndarray) -> float:
    heads = load_weights().heads
    total = 0.0
    for layer, (fa, fb) in enumerate(
        zip(alexnet_relu_outputs(image_a), alexnet_relu_outputs(image_b), strict=True)
    ):
        unit_a = fa / (np.linalg.norm(fa, axis=-1, keepdims=True) + NORMALIZE_EPS)
        unit_b = fb / (np.linalg.norm(fb, axis=-1, keepdims=True) + NORMALIZE_EPS)
        weighted = ((unit_a - unit_b) ** 2 * heads[layer].astype(np.float64)).sum(axis=-1)
        total += weighted.mean()
    return float(total)
