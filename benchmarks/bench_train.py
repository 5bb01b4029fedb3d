"""Time per training iteration, split into forward, loss, backward, Adam and mesh
rebuild (a benchmark, not a test).

Trains on the built-in scene rendered at --size (default 256x256, whole images as
crops) with --points initial points (default: 30k and 100k), a few warm-up iterations
first. Each stage is timed with the queue drained around it, so stages do not overlap.

    python benchmarks/bench_train.py [--points 30000 100000] [--size 256] [--iterations 10]

With ``--scene DATA``: an end-to-end run instead, Trainer.train on that dataset with a
preset's configuration (``--set KEY=JSON`` on top) up to ``--until`` (a fraction of the
preset's iterations, so the coarse-to-fine and densification schedules are the real
ones): training rays per second over the whole wall time, the share of it spent
in mesh rebuilds and densification on the host, and the CPU time of the scheduled
triangulations' thread (on a CPU device it runs on the kernels' cores).

    python benchmarks/bench_train.py --scene benchmarks/scenes/cache/checker360 --preset default

With ``--resume RUN.h5`` (and ``--scene`` the dataset it was trained on): ``--steps``
more iterations from that checkpoint, its config with ``--set`` on top, ``--repeats``
times (each from the checkpoint again): the late, full-resolution phase of a run on
its own foam, e.g. ``--set rebuild_lag=0`` against the default in one sitting.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from options import set_overrides

from radfoam_cl import get_device
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.data.synthetic import SceneSpec, write_scene
from radfoam_cl.train import StageTimes, TrainConfig, Trainer


def timed(device, fn):
    device.queue.finish()
    t0 = time.perf_counter()
    result = fn()
    device.queue.finish()
    return result, time.perf_counter() - t0


def end_to_end(args, device) -> None:
    """Trainer.train with its own schedules, timed through the trainer's profiling
    hook (StageTimes without draining: only the host's mesh work waits, as always)."""

    from radfoam_cl.presets import config_for_dataset

    dataset = load_dataset(args.scene, "train")
    overrides = set_overrides(args.set)
    config = config_for_dataset(dataset, args.preset, overrides)
    until = max(1, round(args.until * config.iterations))
    profile = StageTimes(device, drain=args.stages)
    trainer = Trainer(config, dataset, device, profiler=profile)
    start = time.perf_counter()
    trainer.train(until=until, progress=False)
    wall = time.perf_counter() - start
    host = profile.host_seconds()
    n_host = sum(profile.calls.get(name, 0) for name in StageTimes.HOST_STAGES)
    print(
        f"{args.scene.name}, preset {args.preset} {' '.join(args.set)}: {until} of "
        f"{config.iterations} iterations in {wall:.1f} s, {trainer.state.foam.n_points} points; "
        f"{profile.rays / wall / 1e3:.1f} k training rays/s; mesh rebuilds and "
        f"densification {host:.1f} s ({100 * host / wall:.1f}%, {n_host} of them: "
        f"{profile.calls.get('rebuild', 0)} rebuilds, {profile.calls.get('densify', 0)} "
        f"densifications); the scheduled triangulations' thread {trainer.mesh_thread_seconds:.1f} "
        "s of CPU"
    )
    if args.stages:
        # Each stage timed with the queue drained around it (the whole run is slower).
        for name, seconds in sorted(profile.seconds.items(), key=lambda item: -item[1]):
            calls = profile.calls[name]
            each = seconds / calls * 1e3
            print(f"  {name:9s} {seconds:7.1f} s  {calls:5d} calls  {each:8.2f} ms each")


def resumed(args, device) -> None:
    """Wall time of --steps iterations resumed from a checkpoint, --repeats times."""
    import dataclasses

    from radfoam_cl.train import load_train_state

    dataset = load_dataset(args.scene, "train")
    overrides = set_overrides(args.set)
    for _ in range(args.repeats):
        state, config, _ = load_train_state(args.resume, device)
        start = state.iteration
        # One iteration beyond the last timed one: the schedules do not end the run.
        config = dataclasses.replace(config, iterations=start + args.steps + 1, **overrides)
        profile = StageTimes(device)
        trainer = Trainer(config, dataset, device, state, profiler=profile)
        for _ in range(3):
            trainer.step()  # buffers, the first launches
        device.queue.finish()
        t0 = time.perf_counter()
        trainer.train(until=start + args.steps, progress=False)
        wall = time.perf_counter() - t0
        host = profile.host_seconds()
        print(
            f"{args.steps} iterations from {start} ({trainer.state.foam.n_points} points"
            f"{', ' + ' '.join(args.set) if args.set else ''}): {wall:.1f} s, "
            f"{wall / args.steps * 1e3:.1f} ms each, {profile.rays / wall / 1e3:.1f} k rays/s; "
            f"rebuilds {profile.calls.get('rebuild', 0)}, on the host {host:.1f} s, "
            f"on the mesh thread {trainer.mesh_thread_seconds:.1f} s of CPU",
            flush=True,
        )


def per_stage(args, device) -> None:
    """Mean time of each stage of a step, the queue drained around each."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "scene"
        write_scene(root, SceneSpec(n_train=4, n_test=1, width=args.size, height=args.size))
        dataset = load_dataset(root, "train")
        for n_points in args.points:
            config = TrainConfig(
                iterations=10_000, init_points=n_points, crop_size=0, sh_degree=args.sh_degree
            )
            warm_up = StageTimes(device, drain=True)
            trainer = Trainer(config, dataset, device, profiler=warm_up)
            for _ in range(2):
                trainer.step()  # JIT, buffers
            profile = trainer.profiler = StageTimes(device, drain=True)
            steps = 0.0
            for _ in range(args.iterations):
                trainer.step()
                steps += float(profile.last_traced.output().steps.sum())
            _, rebuild = timed(device, trainer.rebuild_mesh)
            mean = {k: profile.seconds[k] / profile.calls[k] for k in profile.seconds}
            total = sum(mean[k] for k in ("forward", "loss", "backward", "adam"))
            steps /= args.iterations
            print(
                f"{n_points} points ({trainer.state.foam.n_points} with shell), "
                f"{args.size}x{args.size}, SH {args.sh_degree}: "
                f"{total * 1e3:.0f} ms/iteration = "
                + ", ".join(
                    f"{k} {mean[k] * 1e3:.0f} ms" for k in ("forward", "loss", "backward", "adam")
                )
                + f"; mesh rebuild {rebuild * 1e3:.0f} ms; "
                f"{steps / mean['forward'] / 1e6:.1f} M tet-steps/s forward, "
                f"{steps / mean['backward'] / 1e6:.1f} M backward"
            )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, help="dataset folder: end-to-end run")
    parser.add_argument("--resume", type=Path, help="with --scene: resume this checkpoint")
    parser.add_argument("--steps", type=int, default=300, help="with --resume")
    parser.add_argument("--repeats", type=int, default=1, help="with --resume")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--until", type=float, default=1.0, help="fraction of the iterations")
    parser.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=JSON")
    parser.add_argument(
        "--stages",
        action="store_true",
        help="with --scene: time each stage of every step, the queue drained around it",
    )
    parser.add_argument("--points", type=int, nargs="+", default=[30_000, 100_000])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--sh-degree", type=int, default=1)
    args = parser.parse_args()
    device = get_device()
    print(f"device: {device.name}")
    if args.resume is not None:
        resumed(args, device)
    elif args.scene is not None:
        end_to_end(args, device)
    else:
        per_stage(args, device)


if __name__ == "__main__":
    main()
