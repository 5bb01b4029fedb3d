"""Every kernel of the project on tiny inputs, on one OpenCL device, with a summary of
what each produced written as JSON: tests/test_kernel_checks.py runs it on PoCL and
under Oclgrind (an OpenCL simulator that reports out-of-bounds accesses and data races,
which PoCL on a CPU tolerates and a GPU does not) and compares the two.

    python tests/kernel_workload.py DEVICE OUT.json [--train]

Seeded; small enough for an interpreter (a few hundred points, a few dozen rays).
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from conftest import inside_rays, outside_rays, random_foam  # noqa: E402

import radfoam_cl as rf  # noqa: E402


def magnitudes(gradients) -> dict:
    return {
        name: float(np.abs(value).sum())
        for name, value in vars(gradients).items()
        if isinstance(value, np.ndarray)
    }


def trace_summary(foam, origins, directions, device, rng, **options) -> dict:
    """Forward and backward of the rays, reduced to a few sums."""
    traced = rf.trace(foam, origins, directions, device=device, **options)
    out = traced.output()
    grads = traced.backward(
        rng.normal(size=(len(origins), 3)),
        grad_alpha=rng.normal(size=len(origins)),
        grad_depth=rng.normal(size=len(origins)),
    )
    return {
        "rgb": float(np.asarray(out.rgb, np.float64).sum()),
        "alpha": float(np.asarray(out.alpha, np.float64).sum()),
        "depth": float(np.asarray(out.depth, np.float64).sum()),
        **magnitudes(grads),
    }


def traces(device) -> dict:
    rng = np.random.default_rng(7)
    results = {}
    for field in ("tet", "voronoi"):
        for sh_degree in (0, 1, 3):
            base = random_foam(rng, n_points=80, sh_degree=sh_degree)
            foam = rf.Foam(base.points, base.density_raw, base.sh, field=field)
            # A third of the outside rays miss the hull.
            origins, directions = outside_rays(rng, 24)
            directions[::3] = -directions[::3]
            rays = {"inside": inside_rays(rng, 24), "outside": (origins, directions)}
            for where, (o, d) in rays.items():
                key = f"{field}_sh{sh_degree}_{where}"
                results[key] = trace_summary(foam, o, d, device, rng)
            o, d = rays["inside"]
            results[f"{field}_sh{sh_degree}_near_steps"] = trace_summary(
                foam, o, d, device, rng, near=0.2, max_steps=6, transmittance_threshold=0.05
            )
    foam = random_foam(rng, n_points=80)
    o, d = inside_rays(rng, 24)
    levels = np.column_stack([np.full(24, 0.2), np.full(24, 0.8)])
    traced = rf.trace(foam, o, d, device=device, depth_quantiles=levels)
    results["depth_quantiles"] = float(np.nansum(traced.output().quantile_depth))
    return results


def camera_and_objects(device) -> dict:
    from radfoam_cl.objects import Glass, Mirror, Sphere
    from radfoam_cl.rendering import segment_integral

    rng = np.random.default_rng(8)
    foam = random_foam(rng, n_points=120)
    c2w = rf.look_at(eye=[0.0, -3.0, 0.5], target=[0.0, 0.0, 0.0])
    inside = rf.look_at(eye=[0.1, -0.2, 0.1], target=[0.0, 1.0, 0.0])
    camera = rf.Camera.pinhole(8, 6, 8.0, 8.0, 4.0, 3.0, c2w)
    objects = [Sphere((0.3, 0.0, 0.0), 0.3, Mirror()), Sphere((-0.4, 0.2, 0.1), 0.25, Glass(1.5))]
    voronoi = rf.Foam(foam.points, foam.density_raw, foam.sh, field="voronoi")
    renders = {
        "plain": (foam, camera, {}),
        "objects": (foam, camera, {"objects": objects}),
        "voronoi_objects": (voronoi, camera, {"objects": objects}),
        "equirect_inside": (foam, rf.Camera.equirect(8, 4, inside), {}),
        "fisheye_inside": (foam, rf.Camera.fisheye(6, 6, 200.0, inside), {}),
        "samples": (foam, camera, {"samples": 2}),
    }
    results = {}
    for name, (model, view, options) in renders.items():
        image = rf.render(model, view, device=device, **options)
        results[name] = float(np.asarray(image.rgb, np.float64).sum())
    thickness = rng.uniform(0.0, 30.0, (2, 40))
    integral = segment_integral(thickness[0], thickness[1], device=device)
    results["segment_integral"] = float(np.abs(integral).sum())
    return results


def training(device) -> dict:
    """A few iterations of the trainer on a tiny scene: ray generation, the loss and
    SSIM kernels, Adam, activations, statistics, inversion checks, densification."""
    from conftest import tiny_config

    from radfoam_cl.data.dataset import load_dataset
    from radfoam_cl.data.synthetic import SceneSpec, write_scene
    from radfoam_cl.train import Trainer

    with tempfile.TemporaryDirectory() as folder:
        spec = SceneSpec(n_train=3, n_test=1, width=12, height=12)
        scene = write_scene(Path(folder) / "scene", spec)
        dataset = load_dataset(scene, "train")
        base = dict(
            iterations=4, init_points=150, shell_points=40, crop_size=8, check_every=3,
            rebuild_every=3, target_points=200, coarse_until=0.0,
        )  # fmt: skip
        # The second run: the regularizers' kernels, patches of several views, and
        # (the third) several rays per pixel.
        runs = {
            "plain": {},
            "regularized": dict(distortion_weight=0.01, quantile_weight=0.01, patch_size=4),
            "samples": dict(pixel_samples=2, iterations=2),
        }
        results = {}
        for name, overrides in runs.items():
            config = tiny_config(**{**base, **overrides})
            state = Trainer(config, dataset, device).train(progress=False)
            results[name] = {
                "points": int(state.foam.n_points),
                "density_raw": float(np.abs(state.foam.density_raw).sum()),
                "sh": float(np.abs(state.foam.sh).sum()),
                "loss": [float(record["loss"]) for record in state.log],
            }
    return results


def main():
    device = rf.get_device(sys.argv[1])
    results = {"device": device.name, "lanes": device.packet_lanes, "traces": traces(device)}
    results["cameras"] = camera_and_objects(device)
    if "--train" in sys.argv:
        results["training"] = training(device)
    Path(sys.argv[2]).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
