"""Insert a mirror and a glass sphere into a trained foam of the built-in scene and
render an orbit and a 360-degree panorama with them.

    radfoam demo --out demo_out              # trains demo_out/run (about 3 minutes)
    python examples/mirror_sphere.py demo_out/run mirror_views/
"""

import sys
from pathlib import Path

import numpy as np

import radfoam_cl as rf
from radfoam_cl.camera import orbit_cameras
from radfoam_cl.data.images import write_image
from radfoam_cl.data.synthetic import INSERTED_OBJECTS
from radfoam_cl.objects import Glass, Mirror, Sphere, transformed
from radfoam_cl.run import load_run

run = Path(sys.argv[1] if len(sys.argv) > 1 else "demo_out/run")
out = Path(sys.argv[2] if len(sys.argv) > 2 else "mirror_views")
out.mkdir(parents=True, exist_ok=True)
foam, meta, dataset = load_run(run, None, "train")

# The objects in the scene's world frame, moved into the run's normalized frame.
world = [
    Sphere(tuple(o["center"]), o["radius"],
           Mirror() if o["material"]["type"] == "mirror" else Glass(o["material"]["ior"]))
    for o in INSERTED_OBJECTS["objects"]
]  # fmt: skip
scale, centre = meta["normalization"].scale, meta["normalization"].centre
objects = [transformed(o, scale, centre) for o in world]

for i, camera in enumerate(orbit_cameras(dataset.cameras, 8)):
    camera = rf.Camera.pinhole(256, 256, camera.fx * 4, camera.fy * 4, 128, 128, camera.c2w)
    image = rf.render(foam, camera, objects=objects)
    write_image(out / f"orbit_{i:03d}.png", image.rgb)

# A panorama from above the scene's centre, looking along the first orbit camera's axis.
c2w = orbit_cameras(dataset.cameras, 1)[0].c2w.copy()
c2w[:3, 3] = c2w[:3, 3] * 0.35
panorama = rf.render(foam, rf.Camera.equirect(512, 256, c2w), objects=objects)
write_image(out / "panorama.png", panorama.rgb)
print(f"{foam}: 8 views and a panorama in {out}/ (mean alpha {np.mean(panorama.alpha):.3f})")
