"""How well a renderer that traces one ray per pixel can match each suite scene at best
(a benchmark, not a test).

The suite's images are box-filtered: each pixel is the mean over its square (64 random
samples). A model that traces one ray through the pixel centre, even a perfect copy of
the scene, sees a fine texture far away as whatever the centre ray hits. This script
renders validation views of each scene with Mitsuba at 4x the resolution (16 samples
per sub-pixel) and compares with the scene's own images:

- ``centre``: the mean of each pixel's 2x2 central sub-pixels (a footprint half the
  pixel's width, centred: kinder than a single centre ray, so an upper bound for it);
- ``box``: the mean of all 4x4 sub-pixels (the same filter as the images: what a
  renderer that integrates its pixels can reach; it differs from the images by their
  noise).

    python benchmarks/scenes/aliasing.py [--scenes checker360,text] [--views 4]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import render_scenes as rs  # noqa: E402

from radfoam_cl.camera import GL_TO_CV  # noqa: E402
from radfoam_cl.data.images import read_image  # noqa: E402

SUPER = 4  # sub-pixels per pixel side
SUB_SPP = 16


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10.0 * np.log10(np.mean((a - b) ** 2)))


def quantized(linear: np.ndarray) -> np.ndarray:
    return np.round(rs.to_srgb(linear) * 255.0) / 255.0


def scene_ceilings(name: str, folder: Path, n_views: int) -> dict:
    import mitsuba as mi

    definition = rs.scene_definitions()[name]
    scene = rs.mitsuba_scene(definition, 8)
    fine = dataclasses.replace(
        definition, width=SUPER * definition.width, height=SUPER * definition.height
    )
    meta = json.loads((folder / "blender" / "transforms_val.json").read_text())
    centre, box, rows = [], [], []
    h, w = definition.height, definition.width
    for k, frame in enumerate(meta["frames"][:n_views]):
        c2w = np.asarray(frame["transform_matrix"], dtype=np.float64) @ GL_TO_CV
        path = folder / "blender" / frame["file_path"]
        truth = read_image(path if path.suffix else path.with_suffix(".png"))[..., :3]
        image = mi.render(scene, sensor=rs.sensor_for(fine, c2w, SUB_SPP), seed=30_000 + k)
        blocks = np.asarray(image)[..., :3].reshape(h, SUPER, w, SUPER, 3)
        middle = slice(SUPER // 2 - 1, SUPER // 2 + 1)
        centre_image = quantized(blocks[:, middle, :, middle].mean(axis=(1, 3)))
        centre.append(psnr(centre_image, truth))
        box.append(psnr(quantized(blocks.mean(axis=(1, 3))), truth))
        top = int(0.4 * h)  # where a floor to the horizon lies in these views
        rows.append((psnr(centre_image[:top], truth[:top]), psnr(centre_image[top:], truth[top:])))
    return {
        "scene": name,
        "views": len(centre),
        "centre": float(np.mean(centre)),
        "box": float(np.mean(box)),
        "centre_top_rows": float(np.mean([r[0] for r in rows])),
        "centre_bottom_rows": float(np.mean([r[1] for r in rows])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default="", help="comma-separated (default: all)")
    parser.add_argument("--views", type=int, default=4, help="validation views per scene")
    args = parser.parse_args()
    folders = rs.ensure_scenes([s for s in args.scenes.split(",") if s])
    print("| scene | centre (half-pixel footprint) | box (pixel integral) | centre, top 40% rows "
          "| centre, the rest | views |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for name, folder in folders.items():
        start = time.perf_counter()
        r = scene_ceilings(name, folder, args.views)
        print(
            f"| {name} | {r['centre']:.2f} | {r['box']:.2f} | {r['centre_top_rows']:.2f} "
            f"| {r['centre_bottom_rows']:.2f} | {r['views']} |",
            flush=True,
        )
        print(f"{name}: {time.perf_counter() - start:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
