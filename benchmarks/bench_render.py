"""Forward-render throughput on a random foam (a benchmark, not a test).

100k points uniform in the unit cube, random raw density N(mean, 1) and SH of the
given degree; one 256x256 pinhole camera inside the foam, one outside it. Prints the
device, rays/s, tet-steps/s (from out.steps) and kernel vs whole-call time.

    python benchmarks/bench_render.py [--points 100000] [--size 256] [--sh-degree 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import radfoam_cl as rf


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--sh-degree", type=int, default=3, choices=[0, 1, 2, 3])
    parser.add_argument("--density-mean", type=float, default=-2.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args()


def main():
    args = parse_args()
    device = rf.get_device()
    device.profiling = True  # the table reports kernel event times
    rng = np.random.default_rng(args.seed)
    points = rng.uniform(0.0, 1.0, (args.points, 3))
    density = rng.normal(args.density_mean, 1.0, args.points)
    sh = rng.normal(0.0, 0.2, (args.points, (args.sh_degree + 1) ** 2, 3))
    t0 = time.perf_counter()
    foam = rf.Foam(points, density, sh)
    print(f"device: {device.name}")
    print(f"foam: {foam} (mesh built in {time.perf_counter() - t0:.1f} s)")
    focal = 0.5 * args.size / np.tan(np.radians(30.0))
    cameras = {
        "inside": rf.look_at([0.5, 0.5, 0.5], [1.0, 0.8, 0.6]),
        "outside": rf.look_at([0.5, -1.2, 0.7], [0.5, 0.5, 0.5]),
    }
    for name, c2w in cameras.items():
        camera = rf.Camera.pinhole(
            args.size, args.size, focal, focal, args.size / 2, args.size / 2, c2w
        )
        rf.render(foam, camera, device=device)  # JIT and buffer upload
        best = None
        for _ in range(args.repeats):
            out = rf.render(foam, camera, device=device)
            if best is None or out.total_seconds < best.total_seconds:
                best = out
        steps = int(best.steps.sum())
        kernel = sum(best.kernel_seconds.values())
        trace = best.kernel_seconds["trace"]
        rays = camera.n_pixels
        print(
            f"[{name:7s}] {rays / best.total_seconds / 1e6:6.3f} M rays/s  "
            f"{steps / best.total_seconds / 1e6:6.2f} M tet-steps/s (whole call)  "
            f"{steps / trace / 1e6:6.2f} M tet-steps/s (trace kernel)  "
            f"{steps / rays:6.1f} steps/ray  alpha {best.alpha.mean():.3f}"
        )
        parts = "  ".join(f"{k} {v * 1e3:.1f}" for k, v in best.kernel_seconds.items())
        print(
            f"          whole call {best.total_seconds * 1e3:.1f} ms, kernels "
            f"{kernel * 1e3:.1f} ms ({parts} ms)"
        )


if __name__ == "__main__":
    main()
