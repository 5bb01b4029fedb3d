"""The cost of inserted objects (a benchmark, not a test): FPS of a trained run's
orbit views at 256x256 plain, with a mirror sphere, with a glass sphere, and with both
(the objects of the built-in scene's demo, radfoam_cl.data.synthetic.INSERTED_OBJECTS,
so RUN should be a run of that scene: `radfoam demo --out demo_out` makes one).

    python benchmarks/bench_objects.py demo_out/run [--size 256] [--views 4] [--field tet]
"""

from __future__ import annotations

import argparse
import time

import radfoam_cl as rf
from radfoam_cl.camera import orbit_cameras
from radfoam_cl.data.synthetic import INSERTED_OBJECTS
from radfoam_cl.objects import Glass, Mirror, Sphere, transformed
from radfoam_cl.run import load_run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument(
        "--field", choices=["tet", "voronoi"], help="render the run's points as this field"
    )
    args = parser.parse_args()
    foam, meta, dataset = load_run(args.run, None, "train")
    if args.field and args.field != foam.field:
        foam = rf.Foam(foam.points, foam.density_raw, foam.sh, field=args.field)
    device = rf.get_device()
    scale, centre = meta["normalization"].scale, meta["normalization"].centre
    mirror, glass = (
        transformed(Sphere(tuple(o["center"]), o["radius"], material), scale, centre)
        for o, material in zip(INSERTED_OBJECTS["objects"], (Mirror(), Glass(1.5)), strict=True)
    )
    cameras = []
    for camera in orbit_cameras(dataset.cameras, args.views):
        zoom = args.size / camera.width
        cameras.append(rf.Camera.pinhole(args.size, args.size, camera.fx * zoom, camera.fy * zoom,
                                         args.size / 2, args.size / 2, camera.c2w))  # fmt: skip
    print(f"{device.name}; {foam}; {args.views} orbit views at {args.size}x{args.size}")
    plain_fps = None
    for name, objects in [("plain", None), ("mirror sphere", [mirror]),
                          ("glass sphere", [glass]), ("both", [mirror, glass])]:  # fmt: skip
        rf.render(foam, cameras[0], device=device, objects=objects)  # compile, warm up
        t0, steps = time.perf_counter(), 0
        for camera in cameras:
            steps += int(rf.render(foam, camera, device=device, objects=objects).steps.sum())
        fps = len(cameras) / (time.perf_counter() - t0)
        plain_fps = plain_fps or fps
        print(f"{name:>14s}: {fps:6.2f} FPS ({plain_fps / fps:.2f}x the plain render's time), "
              f"{steps / len(cameras) / args.size**2:.1f} cells per pixel")  # fmt: skip


if __name__ == "__main__":
    main()
