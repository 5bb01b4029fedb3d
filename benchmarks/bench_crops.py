"""Forward and backward kernel times of training crops on a trained foam (a benchmark,
not a test): the rays a training step traces, through the foam a run ends with.

    python benchmarks/bench_crops.py RUN/checkpoint.h5 DATA [--crops 40] [--size 64]

The crops are random windows of random training views (seeded), traced with
trace_camera as the trainer traces them (4x4 pixel tiles per packet on CPU devices);
each crop's backward gets a random colour cotangent. Prints the mean forward and
backward kernel time per crop, their ratio (issue 10's target: backward <= 2x), steps
per ray and tet-steps/s, the best of ``--repeats`` passes over the same crops.
``RADFOAM_CL_LANES=1`` times the scalar kernels.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import radfoam_cl as rf
from radfoam_cl.checkpoint import load_foam
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.rendering import pass_seconds, trace_camera


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("data", type=Path, help="the dataset the checkpoint was trained on")
    parser.add_argument("--crops", type=int, default=40)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args()


def main():
    args = parse_args()
    foam, _ = load_foam(args.checkpoint)
    dataset = load_dataset(args.data, "train")
    device = rf.get_device()
    device.profiling = True  # kernel event times
    rng = np.random.default_rng(args.seed)
    crops = []
    for _ in range(args.crops):
        camera = dataset.cameras[int(rng.integers(len(dataset)))]
        x = int(rng.integers(0, camera.width - args.size + 1))
        y = int(rng.integers(0, camera.height - args.size + 1))
        cotangent = rng.normal(0.0, 1e-3, (args.size * args.size, 3))
        crops.append((camera, (x, y, args.size, args.size), cotangent))
    best = None
    for _ in range(args.repeats):
        forward = backward = 0.0
        steps = 0
        for camera, window, cotangent in crops:
            traced = trace_camera(foam, camera, (0.5, 0.5, 0.5), device=device, window=window)
            traced.backward(cotangent)
            forward += pass_seconds(traced.kernel_seconds, "forward")
            backward += pass_seconds(traced.kernel_seconds, "backward")
            steps += int(traced.output().steps.sum())
        if best is None or forward + backward < sum(best[:2]):
            best = (forward, backward, steps)
    forward, backward, steps = best
    rays = args.crops * args.size * args.size
    print(f"device: {device.name} (packet lanes {device.packet_lanes})")
    print(
        f"{foam.n_points} points, {args.crops} crops of {args.size}^2: forward "
        f"{forward * 1e3 / args.crops:.2f} ms, backward {backward * 1e3 / args.crops:.2f} ms "
        f"per crop = {backward / forward:.2f}x; {steps / rays:.1f} steps/ray, "
        f"{steps / forward / 1e6:.1f} M tet-steps/s forward"
    )


if __name__ == "__main__":
    main()
