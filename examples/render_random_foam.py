"""Render a random foam from one camera and save it: the smallest use of the API.

python examples/render_random_foam.py out.png
"""

import sys

import numpy as np

import radfoam_cl as rf
from radfoam_cl.data.images import write_image

rng = np.random.default_rng(0)
n = 5000
points = rng.uniform(-1.0, 1.0, (n, 3))
density_raw = rng.normal(-1.0, 2.0, n)  # sigma = softplus(density_raw)
sh = rng.normal(0.0, 0.3, (n, 4, 3))  # SH degree 1: K = 4 coefficients per channel
foam = rf.Foam(points, density_raw, sh)

c2w = rf.look_at(eye=[0.0, -3.0, 0.5], target=[0.0, 0.0, 0.0])
camera = rf.Camera.pinhole(256, 256, fx=300.0, fy=300.0, cx=128.0, cy=128.0, c2w=c2w)
image = rf.render(foam, camera, background=(1.0, 1.0, 1.0))
print(f"{foam}: mean alpha {image.alpha.mean():.3f}, {image.steps.mean():.0f} tets per ray")
write_image(sys.argv[1] if len(sys.argv) > 1 else "random_foam.png", image.rgb)
