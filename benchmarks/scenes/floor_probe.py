"""Where a trained foam fails on a suite scene with a floor at z = 0 (checker360,
glassmirror, text): per band of true floor distance, the PSNR of the pixels whose ray
meets the floor there (behind an object, too), the rendered depth over the floor's
distance and the steps per ray; then the foam's points per band of distance from the
scene's axis, and how many lie within 0.3 of the floor (a diagnostic, not a test).
With ``--weights N`` (checker360 and glassmirror), also where the compositing weight
of N random rays per view that meet the floor 12-20 units away, and no object first,
falls: by distance from the axis and height above the floor (the float64 reference's
segments; about a minute for 25 rays in each of 8 views).

    python benchmarks/scenes/floor_probe.py benchmarks/out/fidelity/TAG_logs/checker360_blender.h5 \
        [--scene checker360] [--split val] [--views 0,1,2,3] [--weights 25]
"""

from __future__ import annotations

import argparse
from itertools import pairwise
from pathlib import Path

import numpy as np

from radfoam_cl import get_device
from radfoam_cl.checkpoint import load_foam
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.rendering import render

HERE = Path(__file__).resolve().parent
BANDS = [(0, 5), (5, 8), (8, 12), (12, 20), (20, 40), (40, np.inf)]
# Bounding spheres (centre, radius) of the objects on the floor (render_scenes.py): a
# ray that meets one is left out of --weights.
OBJECTS = {
    "checker360": [
        ((1.2, -0.6, 0.5), 0.87), ((-1.0, -0.9, 0.6), 0.6), ((-0.3, 1.2, 0.45), 0.45),
        ((1.1, 1.0, 0.55), 0.55),
    ],
}  # fmt: skip
OBJECTS["glassmirror"] = OBJECTS["checker360"]
WEIGHT_RADII = [0, 2.5, 5, 7.5, 10, 12.5, 15, np.inf]
WEIGHT_HEIGHTS = [0, 0.1, 0.25, 0.5, 1, 2, 4, np.inf]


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


def clear_of(objects, origins, directions) -> np.ndarray:
    """(R,) bool: which rays (world frame) miss every bounding sphere ahead of them."""
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    clear = np.ones(len(origins), dtype=bool)
    for centre, radius in objects:
        offset = origins - np.array(centre)
        along = (offset * directions).sum(axis=1)
        gap = along**2 - ((offset**2).sum(axis=1) - radius**2)
        clear &= ~((gap > 0) & (along < 0))
    return clear


def weight_table(foam, normalization, dataset, views, objects, per_view, seed=0) -> np.ndarray:
    """(radius band, height band + 1) shares of the compositing weight of rays that meet
    the floor 12-20 units away (the last column: below the floor)."""
    from radfoam_cl.reference.depth_quantiles import tet_pieces

    rng = np.random.default_rng(seed)
    points = foam.points.astype(np.float64)
    table = np.zeros((len(WEIGHT_RADII) - 1, len(WEIGHT_HEIGHTS)))
    for index in views:
        origins, directions = dataset.cameras[index].rays()
        world = normalization.undo_points(origins)
        down = directions[:, 2] < 0
        floor = np.where(down, -world[:, 2] / np.where(down, directions[:, 2], -1), np.inf)
        chosen = np.nonzero((floor > 12) & (floor < 20) & clear_of(objects, world, directions))[0]
        for ray in rng.choice(chosen, min(per_view, len(chosen)), replace=False):
            o, d = origins[ray], directions[ray]
            pieces = tet_pieces(points, foam.density_raw, foam.mesh.tets, o, d)
            transmittance = 1.0
            for t_in, t_out, sigma_in, sigma_out in pieces:
                tau = 0.5 * (sigma_in + sigma_out) * (t_out - t_in)
                weight = transmittance * -np.expm1(-tau)
                transmittance *= np.exp(-tau)
                mid = normalization.undo_points(o + 0.5 * (t_in + t_out) * d)
                r = np.searchsorted(WEIGHT_RADII, np.linalg.norm(mid[:2]), side="right") - 1
                h = len(WEIGHT_HEIGHTS) - 1
                if mid[2] >= 0:
                    h = np.searchsorted(WEIGHT_HEIGHTS, mid[2], side="right") - 1
                table[min(r, len(table) - 1), h] += weight
                if transmittance < 1e-3:
                    break
    return table / max(table.sum(), 1e-12)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--scene", default="checker360")
    parser.add_argument("--split", default="val")
    parser.add_argument("--views", default="0,1,2,3")
    parser.add_argument("--weights", type=int, default=0, help="rays per view for the weights")
    args = parser.parse_args()
    if args.weights and args.scene not in OBJECTS:
        parser.error(f"--weights knows the objects of {', '.join(OBJECTS)} only")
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
    if args.weights:
        table = weight_table(foam, normalization, dataset, views, OBJECTS[args.scene], args.weights)
        heights = [f"{a}-{b}" for a, b in pairwise(WEIGHT_HEIGHTS)]
        print("\nweight of the rays that meet the floor 12-20 units away, by where it falls")
        print("| from the axis \\ above the floor | " + " | ".join(heights) + " | below |")
        print("|---" * (len(heights) + 2) + "|")
        for k, (a, b) in enumerate(pairwise(WEIGHT_RADII)):
            print(f"| {a}-{b} | " + " | ".join(f"{100 * w:.1f}%" for w in table[k]) + " |")


if __name__ == "__main__":
    main()
