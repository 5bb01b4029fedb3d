"""Ablation on the built-in scene at a fixed iteration budget (a benchmark, not a test).

Trains (a) the full model, (b) without adaptive density control, (c) with SH degree 0,
(d) with twice the initial points (no densification), each from the same seed, and
prints one table of test PSNR, SSIM, rendering FPS, final point count and training time.

    python benchmarks/ablation.py [--iterations 4000] [--views 150] [--size 64]
        [--only full no_densify] [--set init_points=8000 target_points=16000]

``--set`` changes the base config (values are JSON) before the variants derive from it:
this is how the tuning runs recorded in benchmarks/README.md were made.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from options import set_overrides

from radfoam_cl import get_device
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.data.synthetic import SceneSpec, write_scene
from radfoam_cl.evaluate import evaluate
from radfoam_cl.train import TrainConfig, Trainer


def variants(base: TrainConfig) -> dict[str, TrainConfig]:
    return {
        "full": base,
        "no_densify": dataclasses.replace(base, densify=False),
        "sh0": dataclasses.replace(base, sh_degree=0),
        "2x_init_points": dataclasses.replace(
            base, densify=False, init_points=2 * base.init_points
        ),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=4000)
    parser.add_argument("--views", type=int, default=150)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--only", nargs="+", help="run only these variants")
    parser.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=JSON")
    args = parser.parse_args()
    device = get_device()
    print(f"device: {device.name}")
    overrides = set_overrides(args.set)
    base = TrainConfig(**{"iterations": args.iterations, "seed": 0, **overrides})
    runs = variants(base)
    if args.only:
        runs = {name: runs[name] for name in args.only}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "scene"
        write_scene(
            root, SceneSpec(n_train=args.views, n_test=8, width=args.size, height=args.size)
        )
        train = load_dataset(root, "train")
        test = load_dataset(root, "test", normalization=train.normalization)
        for name, config in runs.items():
            t0 = time.perf_counter()
            state = Trainer(config, train, device).train(progress=True)
            seconds = time.perf_counter() - t0
            result = evaluate(state.foam, test, device)
            rows.append((name, result, state.foam.n_points, seconds))
            print(f"{name}: test PSNR {result['psnr']:.2f} dB, {state.foam.n_points} points")
    print(
        f"\n{args.iterations} iterations, built-in scene {args.size}x{args.size}, "
        f"{args.views} training views, 8 test views; base config changes: {overrides or 'none'}"
    )
    print("| variant | test PSNR | SSIM | FPS | points | train time |")
    print("|---|---|---|---|---|---|")
    for name, result, points, seconds in rows:
        print(
            f"| {name} | {result['psnr']:.2f} | {result['ssim']:.4f} | {result['fps']:.1f} "
            f"| {points} | {seconds:.0f} s |"
        )


if __name__ == "__main__":
    main()
