"""Where a trained foam fails on a suite scene with a floor at z = 0 (checker360,
glassmirror, text): per band of true floor distance, the PSNR of the pixels whose ray
meets the floor there (behind an object, too), the rendered depth over the floor's
distance and the steps per ray; then the foam's points per band of distance from the
scene's axis, and how many lie within 0.3 of the floor (a diagnostic, not a test).

    python benchmarks/scenes/floor_probe.py benchmarks/out/fidelity/TAG_logs/checker360_blender.h5 \
        [--scene checker360] [--split val] [--views 0,1,2,3]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from radfoam_cl import get_device
from radfoam_cl.checkpoint import load_foam
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.rendering import render

HERE = Path(__file__).resolve().parent
BANDS = [(0, 5), (5, 8), (8, 12), (12, 20), (20, 40), (40, np.inf)]


def pixel_rows(foam, normalization, dataset, views, device):
    """Per band: [squared errors], [depth / true floor distance], [steps]."""
    rows = {band: ([], [], []) for band in BANDS}
    for index in views:
        camera, target = dataset.cameras[index], dataset.images[index]
        out = render(foam, camera, device=device)
        origins, directions = camera.rays()
        world_origins = normalization.undo_points(origins)
        down = directions[:, 2] < 0  # the similarity keeps directions
        floor = np.where(down, -world_origins[:, 2] / np.where(down, directions[:, 2], -1), np.inf)
        depth = out.depth.reshape(-1) / normalization.scale
        error = ((np.clip(out.rgb, 0, 1) - target) ** 2).mean(axis=2).reshape(-1)
        for lo, hi in BANDS:
            m = down & (floor >= lo) & (floor < hi)
            rows[(lo, hi)][0].append(error[m])
            rows[(lo, hi)][1].append(depth[m] / floor[m])
            rows[(lo, hi)][2].append(out.steps.reshape(-1)[m])
    return {band: [np.concatenate(v) for v in values] for band, values in rows.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--scene", default="checker360")
    parser.add_argument("--split", default="val")
    parser.add_argument("--views", default="0,1,2,3")
    args = parser.parse_args()
    device = get_device()
    foam, meta = load_foam(args.checkpoint)
    normalization = meta["normalization"]
    data = HERE / "cache" / args.scene / "blender"
    dataset = load_dataset(data, args.split, normalization=normalization)
    views = [int(v) for v in args.views.split(",")]
    print(f"{args.checkpoint}: {foam.n_points} points; {args.split} views {views}")
    print("| floor distance | pixels | PSNR | depth / floor distance (p10, median, p90) | steps |")
    print("|---|---|---|---|---|")
    for (lo, hi), (error, ratio, steps) in pixel_rows(
        foam, normalization, dataset, views, device
    ).items():
        if len(error) == 0:
            continue
        p10, p50, p90 = np.percentile(ratio, [10, 50, 90])
        print(
            f"| {lo}-{hi} | {len(error)} | {-10 * np.log10(error.mean()):.1f} "
            f"| {p10:.2f}, {p50:.2f}, {p90:.2f} | {steps.mean():.0f} |"
        )
    inner = foam.n_points - int(meta["n_shell"])
    points = normalization.undo_points(foam.points[:inner].astype(np.float64))
    radius, height = np.linalg.norm(points[:, :2], axis=1), points[:, 2]
    print("\n| distance from the axis | points | within 0.3 of the floor | per unit² of floor |")
    print("|---|---|---|---|")
    for lo, hi in BANDS[:-1]:
        m = (radius >= lo) & (radius < hi)
        near = m & (np.abs(height) < 0.3)
        area = np.pi * (hi**2 - lo**2)
        print(f"| {lo}-{hi} | {m.sum()} | {near.sum()} | {near.sum() / area:.2f} |")


if __name__ == "__main__":
    main()
