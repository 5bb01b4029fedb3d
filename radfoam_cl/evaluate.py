"""Rendering a split of a dataset with a trained foam, and its image metrics."""

from __future__ import annotations

import time

import numpy as np

from .data.dataset import Dataset
from .foam import Foam
from .loss import photometric_loss
from .rendering import render


def lpips_unavailable_reason(dataset: Dataset) -> str | None:
    """Why LPIPS cannot be computed on this dataset (None: it can)."""
    from . import perceptual

    try:
        perceptual.load_weights()
    except perceptual.LpipsUnavailable as error:
        return str(error)
    smallest = min(min(camera.height, camera.width) for camera in dataset.cameras)
    if smallest < perceptual.MIN_SIDE:
        return f"LPIPS needs images of at least {perceptual.MIN_SIDE} px a side"
    return None


def evaluate(
    foam: Foam, dataset: Dataset, device, progress=None, samples: int = 1, images_out=None
) -> dict:
    """PSNR, SSIM (3DGS definition: full map, zero padding), skimage's SSIM (5 px
    border cropped) and LPIPS (AlexNet, v0.1; None where the weights are not installed,
    with the reason in ``lpips_note``), per image and mean, rendering FPS, and the
    rendered alpha over all pixels (mean and share below 0.99: fog, for opaque images).
    ``samples``: rays per pixel side (rendering.render). ``images_out(index, rgb)``,
    if given, receives each render."""
    from skimage.metrics import structural_similarity

    from .perceptual import lpips

    lpips_note = lpips_unavailable_reason(dataset)
    per_image, seconds, alpha_sum, alpha_low, n_pixels = [], [], 0.0, 0, 0
    for i, (camera, target) in enumerate(zip(dataset.cameras, dataset.images, strict=True)):
        if i == 0:
            render(foam, camera, device=device, samples=samples)  # compile outside timing
        t0 = time.perf_counter()
        out = render(foam, camera, device=device, samples=samples)
        seconds.append(time.perf_counter() - t0)
        alpha_sum += float(out.alpha.sum(dtype=np.float64))
        alpha_low += int((out.alpha < 0.99).sum())
        n_pixels += out.alpha.size
        values, _ = photometric_loss(out.rgb, target, device=device)
        ssim_sk = structural_similarity(
            np.clip(out.rgb, 0, 1),
            target,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
            data_range=1.0,
            channel_axis=2,
        )
        per_image.append(
            {
                "name": dataset.image_names[i],
                "psnr": values.psnr,
                "ssim": values.ssim,
                "ssim_skimage": float(ssim_sk),
                "lpips": None if lpips_note else lpips(np.clip(out.rgb, 0, 1), target),
            }
        )
        if images_out:
            images_out(i, out.rgb)
        if progress:
            progress(i + 1, len(dataset))
    return {
        "psnr": float(np.mean([p["psnr"] for p in per_image])),
        "ssim": float(np.mean([p["ssim"] for p in per_image])),
        "ssim_skimage": float(np.mean([p["ssim_skimage"] for p in per_image])),
        "lpips": None if lpips_note else float(np.mean([p["lpips"] for p in per_image])),
        "lpips_note": lpips_note,
        "fps": float(len(seconds) / np.sum(seconds)),
        "alpha_mean": alpha_sum / max(n_pixels, 1),
        "alpha_below_099": alpha_low / max(n_pixels, 1),
        "n_images": len(per_image),
        "device": device.name,
        "per_image": per_image,
    }
