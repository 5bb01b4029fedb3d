"""Pictures of a run: per image ground truth | render | error map side by side, and the
training curves (loss, PSNR and point count against iteration) from log.jsonl."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .files import atomic_path

# Mean absolute error per pixel that saturates the error map (the colour bar's top).
ERROR_MAP_FULL_SCALE = 0.25
# Grey gap between the three panels, in pixels.
GAP = 4


def error_map(target: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Mean absolute error over the channels, in magma from black (0) to yellow
    (ERROR_MAP_FULL_SCALE or more)."""
    from matplotlib import colormaps

    error = np.abs(np.clip(rgb, 0, 1) - target).mean(axis=2) / ERROR_MAP_FULL_SCALE
    return colormaps["magma"](np.clip(error, 0, 1))[..., :3]


def comparison_image(target: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """[H, 3W + 2 GAP, 3] in [0, 1]: ground truth | render | error map."""
    gap = np.full((target.shape[0], GAP, 3), 0.5)
    return np.concatenate([target, gap, np.clip(rgb, 0, 1), gap, error_map(target, rgb)], axis=1)


def read_log(path: Path) -> list[dict]:
    """log.jsonl's records; a torn last line (a run killed while writing) is skipped."""
    records = []
    for line in Path(path).read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def write_curves(log_path: Path, out_path: Path) -> Path | None:
    """Loss, training-crop PSNR and point count against iteration, as a PNG (written
    to a temporary name first). None when the log has no records yet."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [r for r in read_log(log_path) if "iteration" in r]
    if not records:
        return None
    iterations = [r["iteration"] for r in records]
    panels = (("loss", "loss", True), ("psnr", "training-crop PSNR (dB)", False),
              ("points", "points", False))  # fmt: skip
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)
    for ax, (key, label, log_scale) in zip(axes, panels, strict=True):
        values = [r.get(key, np.nan) for r in records]
        ax.plot(iterations, values, linewidth=1)
        ax.set_xlabel("iteration")
        ax.set_ylabel(label)
        if log_scale and all(v > 0 for v in values if np.isfinite(v)):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    figure.suptitle(Path(log_path).parent.name)
    out_path = Path(out_path)
    try:
        with atomic_path(out_path) as tmp:
            figure.savefig(tmp, dpi=100, format="png")
    finally:
        plt.close(figure)
    return out_path
