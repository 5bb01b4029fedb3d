"""Time per training iteration, split into forward, loss, backward, Adam and mesh
rebuild (a benchmark, not a test).

Trains on the built-in scene rendered at --size (default 256x256, whole images as
crops) with --points initial points (default: 30k and 100k), a few warm-up iterations
first. Each stage is timed with the queue drained around it, so stages do not overlap.

    python benchmarks/bench_train.py [--points 30000 100000] [--size 256] [--iterations 10]

With ``--scene DATA``: an end-to-end run instead, Trainer.train on that dataset with a
preset's configuration (``--set KEY=JSON`` on top) up to ``--until`` (a fraction of the
preset's iterations, so the coarse-to-fine and densification schedules are the real
ones): training rays per second over the whole wall time, and the share of it spent
in mesh rebuilds and densification on the host.

    python benchmarks/bench_train.py --scene benchmarks/scenes/cache/checker360 --preset default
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


def end_to_end(args, device) -> None:
    """Trainer.train with its own schedules; rays and host mesh time are counted by
    wrapping the trainer's methods (so the script also runs on older versions of the
    trainer, for side-by-side ratios)."""
    import json

    from radfoam_cl.presets import config_for_dataset

    dataset = load_dataset(args.scene, "train")
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    config = config_for_dataset(dataset, args.preset, overrides)
    until = max(1, round(args.until * config.iterations))
    trainer = Trainer(config, dataset, device)
    counts = {"rays": 0, "mesh_seconds": 0.0, "rebuilds": 0}

    def counting(method):
        def wrapped(*a, **k):
            traced = method(*a, **k)
            counts["rays"] += traced.n_rays
            return traced

        return wrapped

    def timing(method):
        def wrapped(*a, **k):
            start = time.perf_counter()
            result = method(*a, **k)
            counts["mesh_seconds"] += time.perf_counter() - start
            counts["rebuilds"] += 1
            return result

        return wrapped

    trainer.trace_window = counting(trainer.trace_window)
    if hasattr(trainer, "_trace_patches"):
        patches = trainer._trace_patches

        def counted_patches(*a, **k):
            result = patches(*a, **k)
            counts["rays"] += result[0].n_rays
            return result

        trainer._trace_patches = counted_patches
    trainer.rebuild_mesh = timing(trainer.rebuild_mesh)
    trainer.densify = timing(trainer.densify)
    start = time.perf_counter()
    trainer.train(until=until, progress=False)
    wall = time.perf_counter() - start
    print(
        f"{args.scene.name}, preset {args.preset} {' '.join(args.set)}: {until} of "
        f"{config.iterations} iterations in {wall:.1f} s, {trainer.state.foam.n_points} points; "
        f"{counts['rays'] / wall / 1e3:.1f} k training rays/s; mesh rebuilds and "
        f"densification {counts['mesh_seconds']:.1f} s "
        f"({100 * counts['mesh_seconds'] / wall:.1f}%, {counts['rebuilds']} of them)"
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, help="dataset folder: end-to-end run")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--until", type=float, default=1.0, help="fraction of the iterations")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON")
    parser.add_argument("--points", type=int, nargs="+", default=[30_000, 100_000])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--sh-degree", type=int, default=1)
    args = parser.parse_args()
    device = get_device()
    print(f"device: {device.name}")
    if args.scene is not None:
        end_to_end(args, device)
        return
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
