"""Training presets: how long to train and how many points to grow, derived from the
dataset rather than fixed, so a 200x200 scene of 80 views and a Mip-NeRF 360 scene at
1/4 resolution both get a budget that fits them.

Two quantities set the budget:
- iterations = epochs x (training pixels / pixels per crop), at least ``min_iterations``
  (each iteration traces one crop: rays traced ~ epochs x training pixels);
- target_points = training pixels / ``pixels_per_point``, within [2,000, 1,000,000]
  (the foam's resolution follows the images'), starting from a quarter of it.
Everything else (learning-rate and densification schedules, the coarse-to-fine phase at
reduced resolution) is a fraction of the run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .train import TrainConfig


@dataclass(frozen=True)
class Preset:
    epochs: float
    min_iterations: int
    max_iterations: int
    pixels_per_point: float


# Points and iterations grow together: on checker360 (benchmarks/README.md) 40k points
# in 2,344 iterations scored 17.6 dB where 12.6k points in 4,000 scored 18.9 dB: each
# point needs enough steps in which it is seen. The default's epochs spend the time a
# 200x200, 80-view scene may take on a 2-core CPU (issue 9: 30 minutes): 8 until
# session 6, 16 since (32 in sessions 9-10). On a 2-core Zen 5, 16 -> 32 epochs gave
# checker360's validation views +0.5 dB (9.3 -> 16.6 min) but the three test sets
# +0.35 / -0.22 / -0.45 dB; on the 2-core Xeon issue 9's budget was set on, 16 epochs
# train checker360 in 26 min and 32 take over 45 (session 11).
# The quick preset grew 200 -> 100 pixels per point in session 14: twice the points gave
# checker360, text, glossy and forward +1.0, +0.9, +0.9 and +1.2 dB on their validation
# views for 1.2-1.6x the time (glassmirror -0.3, noise), and 1.6x the iterations
# instead gave checker360 only +0.6 dB; at the default preset's budget the same trade
# lost 0.6-0.8 dB.
# 50 pixels per point at the default preset (session 24, stereo initial points) scored
# checker360, glossy and text's validation views +0.36, +0.08 and +0.49 dB, but their
# and glassmirror's test views -0.02, -0.21, +0.20 and -0.65, forward's +0.45 (LPIPS
# better on four of five, -0.022 on average) for 1.3-1.6x the time: not adopted.
# Twice the epochs gave checker360's validation views +0.30 dB for 1.8x the time, four
# times the points +0.21 for 2.3x.
# The high preset, first measured in session 18 on checker360 (2-core Zen 3): 22.8 dB on
# test views in 42.7 min, no better than the default's. Its foam fits the training
# views 1.9 dB better and the validation views 2.25 dB worse: floaters in front of the
# cameras, not the ray budget, limit it there (benchmarks/README.md).
PRESETS = {
    "quick": Preset(epochs=3.0, min_iterations=1000, max_iterations=10_000, pixels_per_point=100),
    "default": Preset(
        epochs=16.0, min_iterations=3000, max_iterations=30_000, pixels_per_point=100
    ),
    "high": Preset(epochs=48.0, min_iterations=6000, max_iterations=100_000, pixels_per_point=40),
}


def training_pixels(dataset) -> int:
    return int(sum(camera.n_pixels for camera in dataset.cameras))


def preset_values(dataset, preset: str, crop_size: int) -> dict:
    """The TrainConfig fields a preset sets for this dataset."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    spec = PRESETS[preset]
    pixels = training_pixels(dataset)
    largest = max(camera.n_pixels for camera in dataset.cameras)
    crop = largest if crop_size == 0 else min(crop_size * crop_size, largest)
    iterations = int(
        np.clip(round(spec.epochs * pixels / crop), spec.min_iterations, spec.max_iterations)
    )
    target = int(np.clip(round(pixels / spec.pixels_per_point), 2000, 1_000_000))
    return {
        "iterations": iterations,
        "target_points": target,
        "init_points": max(1000, target // 4),
    }


def config_for_dataset(dataset, preset: str = "default", overrides: dict | None = None):
    """TrainConfig for ``dataset``: the preset's derived values, then ``overrides``
    (e.g. a --config file and command-line options) on top."""
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    crop_size = overrides.get("crop_size", TrainConfig.crop_size)
    values = preset_values(dataset, preset, crop_size)
    values.update(overrides)
    return TrainConfig.from_dict(values)
