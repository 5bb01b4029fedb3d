"""Time per training iteration, split into forward, loss, backward, Adam and mesh
rebuild (a benchmark, not a test).

Trains on the built-in scene rendered at --size (default 256x256, whole images as
crops) with --points initial points (default: 30k and 100k), a few warm-up iterations
first. Each stage is timed with the queue drained around it, so stages do not overlap.

    python benchmarks/bench_train.py [--points 30000 100000] [--size 256] [--iterations 10]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from radfoam_cl import get_device
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.data.synthetic import SceneSpec, write_scene
from radfoam_cl.train import TrainConfig, Trainer


def timed(device, fn):
    device.queue.finish()
    t0 = time.perf_counter()
    result = fn()
    device.queue.finish()
    return result, time.perf_counter() - t0


def instrumented_step(trainer: Trainer) -> dict:
    """Trainer.step(), stage by stage."""
    state, device = trainer.state, trainer.device
    index = int(state.rng.integers(len(trainer.dataset)))
    camera = trainer.dataset.cameras[index]
    x0, y0, w, h = trainer._window(camera)
    times = {}

    traced, times["forward"] = timed(device, lambda: trainer.trace_window(camera, (x0, y0, w, h)))
    grad, times["loss"] = timed(
        device,
        lambda: trainer.loss.compute(
            traced.colour_buf, trainer.targets[index], w, h, camera.width, (x0, y0)
        ),
    )

    def backward():
        traced.backward_device(
            grad,
            trainer.zero_depth,
            float(w * h),
            check=False,
            grad_depth_sq_buf=trainer.zero_depth,
        )
        trainer.stats.accumulate(state.foam)  # densification statistics, as in step()

    _, times["backward"] = timed(device, backward)
    rates = {name: s(state.iteration) for name, s in trainer.schedules.items()}
    _, times["adam"] = timed(device, lambda: state.adam.step(trainer._param_groups(), rates))
    state.iteration += 1
    steps = traced.output().steps
    times["tet_steps"] = float(steps.sum())
    return times


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, nargs="+", default=[30_000, 100_000])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--sh-degree", type=int, default=1)
    args = parser.parse_args()
    device = get_device()
    print(f"device: {device.name}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "scene"
        write_scene(root, SceneSpec(n_train=4, n_test=1, width=args.size, height=args.size))
        dataset = load_dataset(root, "train")
        for n_points in args.points:
            config = TrainConfig(
                iterations=10_000, init_points=n_points, crop_size=0, sh_degree=args.sh_degree
            )
            trainer = Trainer(config, dataset, device)
            for _ in range(2):
                instrumented_step(trainer)  # JIT, buffers
            rows = [instrumented_step(trainer) for _ in range(args.iterations)]
            _, rebuild = timed(device, trainer.rebuild_mesh)
            mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
            total = sum(mean[k] for k in ("forward", "loss", "backward", "adam"))
            print(
                f"{n_points} points ({trainer.state.foam.n_points} with shell), "
                f"{args.size}x{args.size}, SH {args.sh_degree}: "
                f"{total * 1e3:.0f} ms/iteration = "
                + ", ".join(
                    f"{k} {mean[k] * 1e3:.0f} ms" for k in ("forward", "loss", "backward", "adam")
                )
                + f"; mesh rebuild {rebuild * 1e3:.0f} ms; "
                f"{mean['tet_steps'] / mean['forward'] / 1e6:.1f} M tet-steps/s forward, "
                f"{mean['tet_steps'] / mean['backward'] / 1e6:.1f} M backward"
            )


if __name__ == "__main__":
    main()
