"""Forward-render throughput on a random foam (a benchmark, not a test).

100k points uniform in the unit cube, random raw density N(mean, 1) and SH of the
given degree; one 256x256 pinhole camera inside the foam, one outside it. Prints the
device, rays/s, steps/s (tets or cells crossed, from out.steps; ``--field``) and
kernel vs whole-call time.

    python benchmarks/bench_render.py [--points 100000] [--size 256] [--sh-degree 3]

``--compare-native``: instead, the native anchor (../shared/native-anchor, a C tracer
of the same field: 8 rays per thread in vector lanes, 2 threads) and this project's
forward render the very same foam (the anchor's make_foam / Mesh, Morton-ordered) and
rays (its two cameras), in one run; prints both tet-steps/s, their ratio and the
largest image difference.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import radfoam_cl as rf
from radfoam_cl.rendering import pass_seconds


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--sh-degree", type=int, default=3, choices=[0, 1, 2, 3])
    parser.add_argument("--density-mean", type=float, default=-2.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--field", choices=["tet", "voronoi"], default="tet")
    parser.add_argument("--compare-native", action="store_true")
    parser.add_argument(
        "--backward",
        action="store_true",
        help="also time rf.trace(...).backward(grad_rgb) on each camera's rays (issue 10)",
    )
    parser.add_argument(
        "--sigma", type=float, default=2.0, help="--compare-native: median density (anchor's)"
    )
    parser.add_argument(
        "--anchor",
        type=Path,
        default=Path(__file__).resolve().parents[2] / "shared" / "native-anchor",
        help="folder of the native anchor's driver.py",
    )
    return parser.parse_args()


def compare_native(args, device) -> None:
    """Anchor vs project on one foam and one set of rays, alternating, best of repeats."""
    sys.path.insert(0, str(args.anchor))
    import driver  # the anchor's own driver: foam, mesh, rays, files, runs

    exe = driver.build(tempfile.gettempdir() + "/tettrace_build", ["tettrace"], quiet=True)
    exe = exe["tettrace"]
    points, raw, sh = driver.make_foam(args.points, args.seed, args.sh_degree, args.sigma)
    mesh = driver.Mesh(points, raw, sh)
    foam = rf.Foam(mesh.points, mesh.raw, mesh.sh)
    print(f"device: {device.name}\nfoam: {foam} (the anchor's, Morton-ordered)")
    with tempfile.TemporaryDirectory() as tmp:
        scene = f"{tmp}/scene.bin"
        driver.write_scene(scene, mesh.points, mesh.raw, mesh.sh, mesh.tets, mesh.neighbors)
        for name, (eye, target, up, fov) in driver.CAMERAS.items():
            rotation, eye = driver.look_at(eye, target, up)
            origins, dirs = driver.pinhole_rays(args.size, args.size, fov, rotation, eye)
            tet, face = mesh.start_cells(origins, dirs)
            rays, out_path = f"{tmp}/rays_{name}.bin", f"{tmp}/out_{name}.bin"
            driver.write_rays(rays, origins, dirs, tet, face, args.size, args.size)
            traced = rf.trace(foam, origins, dirs, device=device)  # JIT, uploads
            native_best = ours_best = np.inf
            for _ in range(args.repeats):
                result = driver.run_trace(exe, scene, rays, out_path, threads=2, reps=3)
                native_best = min(native_best, min(result["times"]))
                traced = rf.trace(foam, origins, dirs, device=device)
                ours_best = min(ours_best, pass_seconds(traced.kernel_seconds, "forward"))
            ours = traced.output()
            rgb, alpha, _, steps = driver.read_out(out_path)
            native_rate = steps.sum() / native_best / 1e6
            ours_rate = ours.steps.sum() / ours_best / 1e6
            print(
                f"[{name:7s}] native {native_rate:6.1f} M tet-steps/s, ours (trace + vertex rows) "
                f"{ours_rate:6.1f} M: ratio {ours_rate / native_rate:.2f}; steps/ray "
                f"{steps.mean():.1f} vs {ours.steps.mean():.1f}; max |rgb diff| "
                f"{np.abs(rgb - ours.rgb).max():.1e}, |alpha diff| "
                f"{np.abs(alpha - ours.alpha).max():.1e}"
            )


def main():
    args = parse_args()
    device = rf.get_device()
    device.profiling = True  # the table reports kernel event times
    if args.compare_native:
        compare_native(args, device)
        return
    rng = np.random.default_rng(args.seed)
    points = rng.uniform(0.0, 1.0, (args.points, 3))
    density = rng.normal(args.density_mean, 1.0, args.points)
    sh = rng.normal(0.0, 0.2, (args.points, (args.sh_degree + 1) ** 2, 3))
    t0 = time.perf_counter()
    foam = rf.Foam(points, density, sh, field=args.field)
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
        trace = pass_seconds(best.kernel_seconds, "forward")
        rays = camera.n_pixels
        print(
            f"[{name:7s}] {rays / best.total_seconds / 1e6:6.3f} M rays/s  "
            f"{steps / best.total_seconds / 1e6:6.2f} M {args.field}-steps/s (whole call)  "
            f"{steps / trace / 1e6:6.2f} M {args.field}-steps/s (trace kernel, rows)  "
            f"{steps / rays:6.1f} steps/ray  alpha {best.alpha.mean():.3f}"
        )
        parts = "  ".join(f"{k} {v * 1e3:.1f}" for k, v in best.kernel_seconds.items())
        print(
            f"          {1.0 / best.total_seconds:.1f} FPS, whole call "
            f"{best.total_seconds * 1e3:.1f} ms, kernels "
            f"{kernel * 1e3:.1f} ms ({parts} ms)"
        )
        if args.backward:
            time_backward(foam, camera, device, args.repeats, rng)


def time_backward(foam, camera, device, repeats: int, rng) -> None:
    """Best of ``repeats``: rf.trace of the camera's rays, then backward of a random
    colour cotangent with the gradients read back; kernel times and whole calls."""
    origins, directions = camera.rays()
    grad_rgb = rng.normal(0.0, 1.0, (len(origins), 3))
    best = None
    for _ in range(repeats + 1):  # the first call builds the backward kernel
        t0 = time.perf_counter()
        traced = rf.trace(foam, origins, directions, device=device)
        forward_call = time.perf_counter() - t0
        t0 = time.perf_counter()
        traced.backward(grad_rgb)
        backward_call = time.perf_counter() - t0
        times = (pass_seconds(traced.kernel_seconds, "forward"),
                 pass_seconds(traced.kernel_seconds, "backward"),
                 forward_call, backward_call)  # fmt: skip
        if best is None or sum(times) < sum(best):
            best = times
    trace, backward, forward_call, backward_call = best
    print(
        f"          backward kernel {backward * 1e3:.1f} ms = {backward / trace:.2f}x the "
        f"trace kernel; rf.trace {forward_call * 1e3:.1f} ms, .backward "
        f"{backward_call * 1e3:.1f} ms = {backward_call / forward_call:.2f}x"
    )


if __name__ == "__main__":
    main()
