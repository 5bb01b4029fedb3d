"""Train every scene of the independent validation suite (benchmarks/scenes/, rendered
by Mitsuba 3) at default settings and report test-view quality against each scene's
render-noise ceiling (a benchmark, not a test).

    pip install '.[bench]'
    python benchmarks/fidelity.py [--scenes checker360,text] [--layout blender|colmap|sfm|both]
        [--preset quick|default|high] [--set key=json ...] [--tag NAME]

Per scene and layout: test PSNR, SSIM (3DGS definition), the noise ceiling, wall time of
training, final point count, render FPS of the test views, and the fog diagnostics (mean
rendered alpha over the test views and the share of pixels below alpha 0.99; the images
are opaque, so a faithful foam has alpha 1 everywhere). Layout ``sfm``: the scene's
images go through ``radfoam ingest`` (SIFT + incremental SfM, cached beside the scene)
and training uses the recovered poses and points; the test views keep their split
(their poses come from the same SfM, so they are in its frame). Results are appended to
``benchmarks/out/fidelity/TAG.json``; a Markdown table is printed. ``--set`` overrides
TrainConfig fields after the preset (for experiments; the table of defaults is run
without it). Test views are never used for any choice made in training.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "scenes"))

from options import set_overrides  # noqa: E402
from render_scenes import ensure_scenes  # noqa: E402

from radfoam_cl import get_device  # noqa: E402
from radfoam_cl.checkpoint import save_checkpoint  # noqa: E402
from radfoam_cl.data.dataset import load_dataset  # noqa: E402
from radfoam_cl.data.images import write_image  # noqa: E402
from radfoam_cl.evaluate import evaluate  # noqa: E402
from radfoam_cl.presets import config_for_dataset  # noqa: E402
from radfoam_cl.rendering import render  # noqa: E402
from radfoam_cl.train import StageTimes, Trainer  # noqa: E402


def save_previews(foam, dataset, device, folder: Path, count: int = 3) -> None:
    """Render | truth for the first ``count`` test views, to look at."""
    folder.mkdir(parents=True, exist_ok=True)
    for camera, target, name in list(
        zip(dataset.cameras, dataset.images, dataset.image_names, strict=True)
    )[:count]:
        out = render(foam, camera, device=device)
        write_image(folder / name, np.concatenate([np.clip(out.rgb, 0, 1), target], axis=1))


def sfm_dataset(folder: Path) -> tuple[Path, dict]:
    """The scene's images through SfM (cached in folder/sfm), and what registered."""

    from radfoam_cl.data.colmap import read_model
    from radfoam_cl.data.ingest import ingest

    out = folder / "sfm"
    info_file = folder / "sfm.json"
    if not (out / "sparse").is_dir():
        t0 = time.perf_counter()
        result = ingest(folder / "colmap" / "images", out, pyramid=(), progress=False)
        info = {
            "registered": result.n_registered,
            "photos": result.n_photos,
            "seconds": time.perf_counter() - t0,
        }
        info_file.write_text(json.dumps(info))
    info = json.loads(info_file.read_text())
    # The held-out views SfM registered (the others have no pose to evaluate at).
    model, _ = read_model(out)
    registered = {image.name for image in model.images.values()}
    wanted = (folder / "colmap" / "test_list.txt").read_text().split()
    test = [name for name in wanted if name in registered]
    (out / "test_list.txt").write_text("".join(f"{name}\n" for name in test))
    info["test_registered"] = f"{len(test)} of {len(wanted)}"
    return out, info


def run_scene(
    name, folder, layout, preset, overrides, device, out_dir, tag, eval_split, eval_samples=1
) -> dict:
    meta = json.loads((folder / "scene.json").read_text())
    extra = {}
    if layout == "sfm":
        data, extra = sfm_dataset(folder)
        extra = {"sfm_" + k: v for k, v in extra.items()}
    else:
        data = folder / layout
    train = load_dataset(data, "train")
    test = load_dataset(data, eval_split, normalization=train.normalization)
    config = config_for_dataset(train, preset, overrides)
    t0 = time.perf_counter()
    # Not draining: it counts the rays and times the host's mesh work (which waits on
    # the device anyway), so the run is the same as without it.
    profile = StageTimes(device)
    trainer = Trainer(config, train, device, tell=print, profiler=profile)
    state = trainer.train(progress=True)
    seconds = time.perf_counter() - t0
    result = evaluate(state.foam, test, device, samples=eval_samples)
    save_previews(state.foam, test, device, out_dir / f"{tag}_previews" / f"{name}_{layout}")
    last = state.log[-1] if state.log else {}
    log_dir = out_dir / f"{tag}_logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    (log_dir / f"{name}_{layout}.jsonl").write_text(
        "".join(json.dumps(record) + "\n" for record in state.log)
    )
    save_checkpoint(log_dir / f"{name}_{layout}.h5", state, config, train.normalization)
    return {
        "scene": name,
        "layout": layout,
        "eval_split": eval_split,
        "eval_samples": eval_samples,
        "preset": preset,
        "overrides": overrides,
        "psnr": result["psnr"],
        "ssim": result["ssim"],
        "lpips": result.get("lpips"),
        "noise_ceiling": meta["noise_ceiling_psnr"],
        "train_seconds": seconds,
        "points": state.foam.n_points,
        "fps": result["fps"],
        "train_psnr_last": last.get("psnr"),
        "iterations": config.iterations,
        "size": meta["size"],
        "train_views": len(train),
        "rebuilds": int(sum(r["rebuilt"] for r in state.log)),
        "training_rays_per_second": profile.rays / seconds,
        "host_mesh_seconds": profile.host_seconds(),
        "mesh_thread_cpu_seconds": trainer.mesh_thread_seconds,
        "checks": len(state.log),
        "alpha_mean": result["alpha_mean"],
        "alpha_below_099": result["alpha_below_099"],
        **extra,
    }


def table(rows) -> str:
    lines = [
        "| scene | layout | test PSNR | ceiling | SSIM | LPIPS | alpha mean | alpha<0.99 "
        "| train time | points | FPS | k rays/s | host mesh work | mesh thread CPU |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lpips = "–" if r.get("lpips") is None else f"{r['lpips']:.3f}"
        # The scheduled triangulations' thread (older results files lack it): on a
        # CPU device it runs on the kernels' cores, so it is part of the rebuilds' cost.
        thread = r.get("mesh_thread_cpu_seconds")
        thread_cpu = "–" if thread is None else f"{thread:.0f} s"
        lines.append(
            f"| {r['scene']} | {r['layout']} | {r['psnr']:.2f} | {r['noise_ceiling']:.1f} "
            f"| {r['ssim']:.3f} | {lpips} | {r['alpha_mean']:.3f} "
            f"| {100 * r['alpha_below_099']:.0f}% "
            f"| {r['train_seconds'] / 60:.1f} min | {r['points']} | {r['fps']:.1f} "
            f"| {r['training_rays_per_second'] / 1e3:.1f} "
            f"| {100 * r['host_mesh_seconds'] / r['train_seconds']:.1f}% "
            f"| {thread_cpu} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default="", help="comma-separated (default: all)")
    parser.add_argument("--layout", choices=["blender", "colmap", "sfm", "both"], default="blender")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=JSON")
    parser.add_argument("--tag", default="latest", help="results file name")
    parser.add_argument(
        "--eval-split",
        choices=["test", "val"],
        default="test",
        help="val (blender layout): the validation views, for tuning; the table is test",
    )
    parser.add_argument(
        "--eval-samples",
        type=int,
        default=1,
        help="rays per pixel side when evaluating (render(..., samples=K))",
    )
    args = parser.parse_args()
    overrides = set_overrides(args.set)
    folders = ensure_scenes([s for s in args.scenes.split(",") if s])
    layouts = ["blender", "colmap"] if args.layout == "both" else [args.layout]
    device = get_device()
    out_dir = HERE / "out" / "fidelity"
    out_dir.mkdir(parents=True, exist_ok=True)
    results_file = out_dir / f"{args.tag}.json"
    rows = json.loads(results_file.read_text()) if results_file.exists() else []
    print(f"device: {device.name}", file=sys.stderr)
    for name, folder in folders.items():
        for layout in layouts:
            row = run_scene(
                name,
                folder,
                layout,
                args.preset,
                overrides,
                device,
                out_dir,
                args.tag,
                args.eval_split,
                args.eval_samples,
            )
            rows.append(row)
            results_file.write_text(json.dumps(rows, indent=1))
            print(
                f"{name}/{layout}: {row['psnr']:.2f} dB (ceiling {row['noise_ceiling']:.1f}), "
                f"SSIM {row['ssim']:.3f}, alpha {row['alpha_mean']:.3f}, "
                f"{row['train_seconds'] / 60:.1f} min, {row['points']} points",
                file=sys.stderr,
            )
    print(table(rows))


if __name__ == "__main__":
    main()
