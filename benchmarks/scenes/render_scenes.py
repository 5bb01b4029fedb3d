"""Render the independent validation scenes with Mitsuba 3 (a path tracer that shares
no code or assumptions with radfoam_cl), in the NeRF-synthetic and the COLMAP layouts.

    pip install '.[bench]'                    # mitsuba
    python benchmarks/scenes/render_scenes.py [--scenes checker360,...] [--spp 64]

Each scene goes to ``benchmarks/scenes/cache/NAME/`` (git-ignored) as

    blender/  transforms_{train,val,test}.json + PNGs; val: 8 more views (v_*.png) at
              poses of their own, for tuning, so that test views never are
    colmap/   sparse/0/{cameras,images,points3D}.txt (ground-truth poses; 3D points =
              first surface hits of random training-view pixels, with their colours),
              images/, test_list.txt
    scene.json  the views, the seed, spp and the measured render-noise ceiling

Rendering is deterministic (fixed seeds, scalar_rgb variant). The noise ceiling: a
few test views are rendered again with another seed; two independent renders differ
by twice the noise variance of one, so a perfect (noise-free) model would score
PSNR(render_a, render_b) + 3.01 dB against the images: that is the ceiling reported.
A finished scene is skipped unless --force; a scene is written into a temporary folder
and renamed at the end, so the cache never holds half a scene.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CACHE = Path(__file__).resolve().parent / "cache"
FORMAT = 1  # bump when a scene definition changes, so caches re-render


# -- camera poses ---------------------------------------------------------------------
def look_at_cv(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 camera-to-world in the OpenCV convention (x right, y down, z forward)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, down, forward], axis=1)
    c2w[:3, 3] = eye
    return c2w


def orbit_cap(n, radius, elevations_deg, target, rng, jitter=0.15) -> list[np.ndarray]:
    """n cameras spread evenly (golden angle) over a spherical cap, looking at target."""
    lo, hi = np.radians(elevations_deg)
    k = np.arange(n) + 0.5
    # Uniform in sin(elevation) = uniform in area on the cap.
    elevation = np.arcsin(np.sin(lo) + (np.sin(hi) - np.sin(lo)) * k / n)
    azimuth = k * np.pi * (3.0 - np.sqrt(5.0))
    poses = []
    for el, az in zip(elevation, azimuth, strict=True):
        eye = radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        aim = np.asarray(target, float) + rng.normal(0, jitter, 3)
        poses.append(look_at_cv(eye, aim))
    return poses


def forward_facing(n, rng) -> list[np.ndarray]:
    """LLFF-like: cameras in a 1.2 x 0.8 rectangle of the plane y = -4, looking +y."""
    poses = []
    for _ in range(n):
        eye = np.array([rng.uniform(-0.6, 0.6), -4.0, 1.2 + rng.uniform(-0.4, 0.4)])
        aim = np.array([0.0, 2.0, 1.0]) + rng.normal(0, 0.2, 3)
        poses.append(look_at_cv(eye, aim))
    return poses


# -- procedural textures ----------------------------------------------------------------
def text_texture(size=1024, seed=0) -> np.ndarray:
    """Dark text on a light ground, lines of varying size: the finest strokes are a few
    texels wide, i.e. sub-pixel in most views."""
    from PIL import Image, ImageDraw, ImageFont

    rng = np.random.default_rng(seed)
    image = Image.new("RGB", (size, size), (235, 228, 210))
    draw = ImageDraw.Draw(image)
    words = "radiant foam delaunay voronoi tetrahedra ray tracing spherical harmonics".split()
    y = 8
    while y < size - 20:
        height = int(rng.choice([14, 20, 28, 40]))
        font = ImageFont.load_default(size=height)
        line = " ".join(rng.choice(words, 8))
        colour = tuple(int(c) for c in rng.integers(0, 120, 3))
        draw.text((8, y), line, fill=colour, font=font)
        y += int(height * 1.3)
    return np.asarray(image, np.float32) / 255.0


def sky_texture(width=1024, height=512, seed=0) -> np.ndarray:
    """An equirectangular sky: blue gradient, bright band near the horizon, a ridge of
    'mountains' with a second colour, a few bright clouds (structure at many scales)."""
    rng = np.random.default_rng(seed)
    v = (np.arange(height) + 0.5) / height  # 0 = zenith, 1 = nadir
    u = (np.arange(width) + 0.5) / width
    elevation = (0.5 - v) * np.pi
    sky = np.empty((height, width, 3), np.float32)
    top, horizon = np.array([0.15, 0.3, 0.7]), np.array([0.8, 0.85, 0.9])
    mix = np.clip(np.sin(np.maximum(elevation, 0)), 0, 1)[:, None, None] ** 0.5
    sky[:] = horizon * (1 - mix) + top * mix
    ridge = 0.06 + 0.05 * np.sin(2 * np.pi * 3 * u + 1.0) + 0.03 * np.sin(2 * np.pi * 11 * u)
    ridge += 0.015 * np.sin(2 * np.pi * 37 * u + 2.0)
    mountain = elevation[:, None] < ridge[None, :]
    shade = np.broadcast_to(0.5 + 0.5 * np.sin(2 * np.pi * 23 * u), (height, width))
    sky[mountain] = np.array([0.25, 0.3, 0.2]) * (0.6 + 0.4 * shade[mountain])[:, None]
    for _ in range(12):
        cu, cv = rng.uniform(0, 1), rng.uniform(0.15, 0.4)
        ru, rv = rng.uniform(0.03, 0.08), rng.uniform(0.01, 0.03)
        du = np.minimum(abs(u[None, :] - cu), 1 - abs(u[None, :] - cu))
        blob = np.exp(-((du / ru) ** 2) - ((v[:, None] - cv) / rv) ** 2)
        sky += 0.6 * blob[:, :, None]
    sky[elevation < 0] = np.array([0.3, 0.28, 0.25])  # below the horizon: ground colour
    return np.clip(sky, 0, 2).astype(np.float32)


def grass_texture(size=512, seed=0) -> np.ndarray:
    """Multi-scale value noise in greens and browns (a ground with texture at all scales)."""
    rng = np.random.default_rng(seed)
    total = np.zeros((size, size), np.float32)
    for octave in range(1, 7):
        cells = 2**octave
        coarse = rng.uniform(0, 1, (cells, cells)).astype(np.float32)
        reps = size // cells
        total += np.kron(coarse, np.ones((reps, reps), np.float32)) / 2 ** (0.7 * octave)
    total = (total - total.min()) / (total.max() - total.min())
    low, high = np.array([0.15, 0.25, 0.08]), np.array([0.55, 0.5, 0.3])
    return (low + (high - low) * total[:, :, None]).astype(np.float32)


# -- scene definitions ------------------------------------------------------------------
@dataclass
class SceneDef:
    name: str
    what: str
    width: int
    height: int
    fov_x: float  # degrees
    n_train: int
    n_test: int
    objects: dict = field(default_factory=dict)  # Mitsuba dict entries
    poses: str = "cap"  # cap | forward
    radius: float = 4.75
    elevations: tuple = (10.0, 60.0)
    target: tuple = (0.0, 0.0, 0.5)


def checker(scale, a=(0.2, 0.2, 0.2), b=(0.8, 0.8, 0.8)):
    import mitsuba as mi

    return {
        "type": "checkerboard",
        "color0": {"type": "rgb", "value": list(a)},
        "color1": {"type": "rgb", "value": list(b)},
        "to_uv": mi.ScalarTransform4f().scale([scale, scale, 1]),
    }


def diffuse(value):
    if isinstance(value, dict):
        return {"type": "diffuse", "reflectance": value}
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(value)}}


def bitmap(array, scale=1.0, filter_type="bilinear"):
    import mitsuba as mi

    return {
        "type": "bitmap",
        "bitmap": mi.Bitmap(np.ascontiguousarray(array)),
        "raw": True,  # the arrays are linear reflectances
        "filter_type": filter_type,
        "to_uv": mi.ScalarTransform4f().scale([scale, scale, 1]),
    }


def floor(half_size, texture):
    """A square floor at z = 0, ``half_size`` to each side (far enough: to the horizon)."""
    import mitsuba as mi

    return {
        "type": "rectangle",
        "to_world": mi.ScalarTransform4f().scale([half_size, half_size, 1]),
        "bsdf": diffuse(texture),
    }


def sphere(centre, radius, bsdf):
    return {"type": "sphere", "center": list(centre), "radius": radius, "bsdf": bsdf}


def cube(centre, half, bsdf, angle=0.0):
    import mitsuba as mi

    to_world = (
        mi.ScalarTransform4f()
        .translate(list(centre))
        .rotate([0, 0, 1], angle)
        .scale([half, half, half])
    )
    return {"type": "cube", "to_world": to_world, "bsdf": bsdf}


def sun(direction=(-0.5, -0.3, -1.0), irradiance=2.5):
    return {
        "type": "directional",
        "direction": list(direction),
        "irradiance": {"type": "rgb", "value": irradiance},
    }


GLOSSY = {
    "type": "roughplastic",
    "distribution": "ggx",
    "alpha": 0.12,
    "diffuse_reflectance": {"type": "rgb", "value": [0.1, 0.25, 0.6]},
}


def scene_definitions() -> dict[str, SceneDef]:
    """The suite. Each is meant to be hard for a different reason (``what``)."""
    import mitsuba as mi

    grey_env = {"type": "constant", "radiance": {"type": "rgb", "value": 0.6}}
    sky_env = {"type": "envmap", "bitmap": mi.Bitmap(sky_texture()), "scale": 1.0}

    base_objects = {
        # A rectangle's uv runs 0..1 over its 2 * half_size; Mitsuba's checkerboard has
        # two checks per unit of uv: 0.5-unit checks on a 100-unit half size need 200.
        "floor": floor(100.0, checker(200.0)),
        "cube": cube(
            (1.2, -0.6, 0.5), 0.5, diffuse(checker(2.0, (0.7, 0.1, 0.1), (0.9, 0.9, 0.8)))
        ),
        "ball_a": sphere((-1.0, -0.9, 0.6), 0.6, diffuse((0.2, 0.6, 0.25))),
        "ball_b": sphere((-0.3, 1.2, 0.45), 0.45, diffuse((0.85, 0.65, 0.2))),
        "ball_c": sphere((1.1, 1.0, 0.55), 0.55, GLOSSY),
        "env": grey_env,
        "sun": sun(),
    }
    glass_objects = dict(base_objects)
    glass_objects["ball_a"] = sphere((-1.0, -0.9, 0.6), 0.6, {"type": "dielectric", "int_ior": 1.5})
    glass_objects["ball_c"] = sphere(
        (1.1, 1.0, 0.55), 0.55, {"type": "conductor", "material": "Al"}
    )

    text = text_texture()
    text_objects = {
        "floor": floor(100.0, checker(800.0, (0.1, 0.1, 0.12), (0.9, 0.88, 0.85))),  # 1/8
        "board": cube((0.0, 0.0, 0.8), 0.8, diffuse(bitmap(text))),
        "small": cube(
            (1.6, 1.3, 0.3), 0.3, diffuse(checker(8.0, (0.1, 0.2, 0.6), (0.9, 0.9, 0.2)))
        ),
        "ball": sphere((-1.6, 1.0, 0.5), 0.5, diffuse(bitmap(text, scale=2.0))),
        "env": grey_env,
        "sun": sun(),
    }

    glossy_objects = {
        "floor": floor(100.0, checker(200.0, (0.3, 0.3, 0.32), (0.7, 0.7, 0.68))),
        "gold": sphere(
            (-1.0, -0.8, 0.6),
            0.6,
            {
                "type": "roughconductor",
                "material": "Au",
                "distribution": "ggx",
                "alpha": 0.08,
            },
        ),
        "copper": sphere(
            (1.0, -0.7, 0.5),
            0.5,
            {
                "type": "roughconductor",
                "material": "Cu",
                "distribution": "ggx",
                "alpha": 0.25,
            },
        ),
        "plastic": sphere((0.0, 1.1, 0.55), 0.55, GLOSSY),
        "shiny_cube": cube(
            (0.2, 0.0, 0.35),
            0.35,
            {
                "type": "plastic",
                "diffuse_reflectance": {"type": "rgb", "value": [0.7, 0.1, 0.1]},
            },
            angle=30.0,
        ),
        "env": sky_env,
        "sun": sun(irradiance=1.5),
    }

    forward_objects = {
        "floor": floor(100.0, checker(200.0)),
        "wall": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f()
            .translate([0, 6.0, 2.0])
            .rotate([1, 0, 0], 90)
            .scale([6.0, 2.0, 1.0]),
            "bsdf": diffuse(bitmap(text, scale=3.0)),
        },
        "cube": cube(
            (-0.8, 1.0, 0.5), 0.5, diffuse(checker(2.0, (0.7, 0.1, 0.1), (0.9, 0.9, 0.8))), 20
        ),
        "ball_a": sphere((0.9, 0.2, 0.45), 0.45, diffuse((0.2, 0.6, 0.25))),
        "ball_b": sphere((0.3, 3.0, 0.7), 0.7, GLOSSY),
        "pole": cube((-2.0, 3.5, 1.0), 0.15, diffuse((0.9, 0.9, 0.9))),
        "env": grey_env,
        "sun": sun((-0.3, 0.6, -1.0)),
    }

    unbounded_objects = {
        "floor": floor(200.0, bitmap(grass_texture(), scale=100.0)),
        "cube": cube(
            (0.0, 0.0, 0.4), 0.4, diffuse(checker(2.0, (0.7, 0.1, 0.1), (0.9, 0.9, 0.8))), 15
        ),
        "ball": sphere((0.9, -0.5, 0.35), 0.35, GLOSSY),
        "tower_a": cube((12.0, 5.0, 3.0), 1.0, diffuse((0.8, 0.75, 0.7))),
        "tower_b": cube(
            (-8.0, 14.0, 2.0), 2.0, diffuse(checker(1.0, (0.3, 0.3, 0.6), (0.8, 0.8, 0.9)))
        ),
        "far_ball": sphere((-15.0, -10.0, 2.5), 2.5, diffuse((0.7, 0.3, 0.2))),
        "env": sky_env,
        "sun": sun(irradiance=2.0),
    }

    defs = [
        SceneDef(
            "checker360",
            "object-centric 360, 0.5-unit checker floor to the horizon, "
            "grey visible environment, one glossy sphere",
            200,
            200,
            45.0,
            80,
            20,
            base_objects,
        ),
        SceneDef(
            "glassmirror",
            "checker360 with a glass and a mirror sphere",
            200,
            200,
            45.0,
            80,
            20,
            glass_objects,
        ),
        SceneDef(
            "text",
            "high-frequency textures: text on a box and a sphere, 1/8-unit floor checkers",
            200,
            200,
            45.0,
            80,
            20,
            text_objects,
            radius=4.0,
        ),
        SceneDef(
            "glossy",
            "glossy and metallic objects reflecting a structured sky",
            200,
            200,
            45.0,
            80,
            20,
            glossy_objects,
        ),
        SceneDef(
            "forward",
            "forward-facing (LLFF-like): cameras in a small rectangle, "
            "objects 4-10 units away, text wall behind",
            256,
            192,
            55.0,
            60,
            10,
            forward_objects,
            poses="forward",
        ),
        SceneDef(
            "unbounded",
            "Mip-NeRF-360-like: small central objects, textured ground "
            "and towers far away, sky with mountains",
            200,
            200,
            60.0,
            100,
            20,
            unbounded_objects,
            radius=2.5,
            elevations=(5.0, 35.0),
            target=(0.0, 0.0, 0.4),
        ),
    ]
    return {d.name: d for d in defs}


# -- rendering --------------------------------------------------------------------------
def mitsuba_scene(definition: SceneDef, max_depth: int):
    import mitsuba as mi

    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": max_depth},
            **definition.objects,
        }
    )


def sensor_for(definition: SceneDef, c2w: np.ndarray, spp: int):
    """A Mitsuba perspective sensor for an OpenCV c2w. Mitsuba's camera frame is x left,
    y up, z forward, hence the flip of the first two axes."""
    import mitsuba as mi

    to_world = c2w @ np.diag([-1.0, -1.0, 1.0, 1.0])
    return mi.load_dict(
        {
            "type": "perspective",
            "fov": definition.fov_x,
            "fov_axis": "x",
            "near_clip": 0.01,
            "far_clip": 10000.0,
            "to_world": mi.ScalarTransform4f(to_world.tolist()),
            "film": {
                "type": "hdrfilm",
                "width": definition.width,
                "height": definition.height,
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
            },
            "sampler": {"type": "independent", "sample_count": spp},
        }
    )


def intrinsics(definition: SceneDef) -> tuple[float, float, float, float]:
    fx = 0.5 * definition.width / np.tan(0.5 * np.radians(definition.fov_x))
    return fx, fx, definition.width / 2.0, definition.height / 2.0


def pixel_ray(definition: SceneDef, c2w: np.ndarray, col: int, row: int) -> np.ndarray:
    """Unit world direction through a pixel centre, OpenCV convention (DESIGN.md §3)."""
    fx, fy, cx, cy = intrinsics(definition)
    d = c2w[:3, :3] @ np.array([(col + 0.5 - cx) / fx, (row + 0.5 - cy) / fy, 1.0])
    return d / np.linalg.norm(d)


def check_sensor_frame(definition: SceneDef, c2w: np.ndarray) -> None:
    """Mitsuba's ray through a pixel centre must be ours (OpenCV, DESIGN.md §3)."""
    import mitsuba as mi

    sensor = sensor_for(definition, c2w, 1)
    for col, row in [(0, 0), (definition.width - 1, 3), (17, definition.height - 1)]:
        u = (col + 0.5) / definition.width
        v = (row + 0.5) / definition.height
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.ScalarPoint2f(u, v), mi.ScalarPoint2f(0.5, 0.5))
        ours = pixel_ray(definition, c2w, col, row)
        theirs = np.array(ray.d)
        if np.abs(ours - theirs).max() > 1e-4:
            raise RuntimeError(f"camera frame mismatch at pixel {col},{row}: {ours} vs {theirs}")


def to_srgb(linear: np.ndarray) -> np.ndarray:
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)


def render_view(scene, definition, c2w, spp, seed) -> np.ndarray:
    """sRGB, quantized to 8 bits as a PNG stores it, as float32 in [0, 1]."""
    import mitsuba as mi

    image = np.asarray(mi.render(scene, sensor=sensor_for(definition, c2w, spp), seed=seed))
    return np.round(to_srgb(image[:, :, :3]) * 255.0).astype(np.float32) / 255.0


def surface_points(scene, definition, poses, images, count, rng):
    """First hits of rays through random pixels of the training views, with the pixel's
    colour: what an SfM reconstruction would give (ground-truth positions)."""
    import mitsuba as mi

    points, colours = [], []
    per_view = int(np.ceil(count / len(poses)))
    for c2w, image in zip(poses, images, strict=True):
        cols = rng.integers(0, definition.width, per_view)
        rows = rng.integers(0, definition.height, per_view)
        for col, row in zip(cols, rows, strict=True):
            d = pixel_ray(definition, c2w, col, row)
            ray = mi.Ray3f(mi.ScalarPoint3f(*c2w[:3, 3]), mi.ScalarVector3f(*d))
            hit = scene.ray_intersect(ray)
            if hit.is_valid():
                points.append(np.array(hit.p))
                colours.append(image[row, col])
    return np.array(points[:count]), np.array(colours[:count])


def write_blender(root: Path, definition, names, poses, split_of, splits=("train", "test")):
    for split in splits:
        frames = [
            {
                "file_path": f"./images/{Path(name).stem}",
                "transform_matrix": (c2w @ np.diag([1.0, -1.0, -1.0, 1.0])).tolist(),
            }
            for name, c2w, s in zip(names, poses, split_of, strict=True)
            if s == split
        ]
        meta = {"camera_angle_x": float(np.radians(definition.fov_x)), "frames": frames}
        (root / f"transforms_{split}.json").write_text(json.dumps(meta, indent=1))


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """(w, x, y, z), w >= 0, for a proper rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def write_colmap_text(root: Path, definition, names, poses, split_of, points, colours) -> None:
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    fx, fy, cx, cy = (float(v) for v in intrinsics(definition))
    (sparse / "cameras.txt").write_text(
        f"1 PINHOLE {definition.width} {definition.height} {fx!r} {fy!r} {cx!r} {cy!r}\n"
    )
    lines = []
    for image_id, (name, c2w) in enumerate(zip(names, poses, strict=True), start=1):
        rotation = c2w[:3, :3].T  # world -> camera
        translation = -rotation @ c2w[:3, 3]
        q = rotation_to_quaternion(rotation)
        values = " ".join(repr(float(v)) for v in (*q, *translation))
        lines += [f"{image_id} {values} 1 {name}", ""]
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    rgb = np.round(np.clip(colours, 0, 1) * 255).astype(int)
    (sparse / "points3D.txt").write_text(
        "".join(
            f"{i} {p[0]!r} {p[1]!r} {p[2]!r} {c[0]} {c[1]} {c[2]} 0.0\n"
            for i, (p, c) in enumerate(zip(points.tolist(), rgb, strict=True), start=1)
        )
    )
    tests = [name for name, s in zip(names, split_of, strict=True) if s == "test"]
    (root / "test_list.txt").write_text("\n".join(tests) + "\n")


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10.0 * np.log10(max(np.mean((a - b) ** 2), 1e-12)))


def render_scene(definition: SceneDef, out: Path, spp: int, noise_views: int, max_depth: int):
    from radfoam_cl.data.images import write_image

    rng = np.random.default_rng(sum(map(ord, definition.name)))
    n = definition.n_train + definition.n_test
    if definition.poses == "forward":
        poses = forward_facing(n, rng)
    else:
        poses = orbit_cap(n, definition.radius, definition.elevations, definition.target, rng)
    # Every k-th view is a test view, spread over the cap like the training views.
    step = n / definition.n_test
    test_ids = {int(i * step + step / 2) for i in range(definition.n_test)}
    split_of = ["test" if i in test_ids else "train" for i in range(n)]
    names = [f"r_{i:03d}.png" for i in range(n)]
    check_sensor_frame(definition, poses[0])

    scene = mitsuba_scene(definition, max_depth)
    tmp = out.with_name(f".{out.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "blender" / "images").mkdir(parents=True)
    (tmp / "colmap" / "images").mkdir(parents=True)
    images = []
    t0 = time.perf_counter()
    for i, (name, c2w) in enumerate(zip(names, poses, strict=True)):
        image = render_view(scene, definition, c2w, spp, seed=i)
        images.append(image)
        write_image(tmp / "blender" / "images" / name, image)
        print(
            f"\r{definition.name}: {i + 1}/{n} views, {time.perf_counter() - t0:.0f} s",
            end="",
            file=sys.stderr,
            flush=True,
        )
    print(file=sys.stderr)
    for name in names:
        os.link(tmp / "blender" / "images" / name, tmp / "colmap" / "images" / name)

    # Noise ceiling from a few test views rendered with another seed.
    noisy = [i for i, s in enumerate(split_of) if s == "test"][:noise_views]
    pairs = [
        psnr(images[i], render_view(scene, definition, poses[i], spp, seed=10_000 + i))
        for i in noisy
    ]
    two_render = float(np.mean(pairs))

    train = [i for i, s in enumerate(split_of) if s == "train"]
    points, colours = surface_points(
        scene, definition, [poses[i] for i in train], [images[i] for i in train], 3000, rng
    )
    write_blender(tmp / "blender", definition, names, poses, split_of)
    write_colmap_text(tmp / "colmap", definition, names, poses, split_of, points, colours)
    meta = {
        "format": FORMAT,
        "name": definition.name,
        "what": definition.what,
        "size": [definition.width, definition.height],
        "views": {"train": len(train), "test": definition.n_test},
        "spp": spp,
        "max_depth": max_depth,
        "psnr_two_renders": two_render,
        "noise_ceiling_psnr": two_render + 10 * np.log10(2.0),
        "render_seconds": time.perf_counter() - t0,
        "sfm_points": len(points),
    }
    (tmp / "scene.json").write_text(json.dumps(meta, indent=1))
    shutil.rmtree(out, ignore_errors=True)
    os.replace(tmp, out)
    add_validation_views(definition, out, spp, max_depth)
    return meta


N_VALIDATION = 8


def add_validation_views(definition: SceneDef, out: Path, spp: int, max_depth: int) -> None:
    """Render the validation views (poses of their own, another random stream) into
    blender/ and list them in transforms_val.json; scene.json records them last, so a
    cache without them gets them added, and one with them is left alone."""
    from radfoam_cl.data.images import write_image

    meta = json.loads((out / "scene.json").read_text())
    if meta["views"].get("val"):
        return
    rng = np.random.default_rng(sum(map(ord, definition.name)) + 7919)
    if definition.poses == "forward":
        poses = forward_facing(N_VALIDATION, rng)
    else:
        poses = orbit_cap(
            N_VALIDATION, definition.radius, definition.elevations, definition.target, rng
        )
    scene = mitsuba_scene(definition, max_depth)
    names = [f"v_{i:03d}.png" for i in range(N_VALIDATION)]
    for i, (name, c2w) in enumerate(zip(names, poses, strict=True)):
        image = render_view(scene, definition, c2w, spp, seed=20_000 + i)
        write_image(out / "blender" / "images" / name, image)
    write_blender(out / "blender", definition, names, poses, ["val"] * len(names), ("val",))
    meta["views"]["val"] = len(names)
    (out / "scene.json").write_text(json.dumps(meta, indent=1))


def scene_is_current(out: Path, spp: int) -> bool:
    try:
        meta = json.loads((out / "scene.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return meta.get("format") == FORMAT and meta.get("spp") == spp


def ensure_scenes(
    names=None,
    cache: Path = CACHE,
    spp: int = 64,
    force: bool = False,
    noise_views: int = 4,
    max_depth: int = 8,
) -> dict[str, Path]:
    """Render the named scenes (all by default) unless cached; their folders."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    definitions = scene_definitions()
    names = list(definitions) if not names else list(names)
    unknown = set(names) - set(definitions)
    if unknown:
        raise SystemExit(
            f"unknown scene(s): {', '.join(sorted(unknown))}; choose from {', '.join(definitions)}"
        )
    folders = {}
    for name in names:
        out = cache / name
        if force or not scene_is_current(out, spp):
            meta = render_scene(definitions[name], out, spp, noise_views, max_depth)
            print(
                f"{name}: {meta['render_seconds']:.0f} s, noise ceiling "
                f"{meta['noise_ceiling_psnr']:.2f} dB, {meta['sfm_points']} SfM points",
                file=sys.stderr,
            )
        else:
            add_validation_views(definitions[name], out, spp, max_depth)
        folders[name] = out
    return folders


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default="", help="comma-separated names (default: all)")
    parser.add_argument("--cache", type=Path, default=CACHE)
    parser.add_argument("--spp", type=int, default=64, help="samples per pixel")
    parser.add_argument("--force", action="store_true", help="re-render cached scenes")
    args = parser.parse_args()
    names = [s for s in args.scenes.split(",") if s]
    for name, folder in ensure_scenes(names, args.cache, args.spp, args.force).items():
        print(f"{name}\t{folder}")


if __name__ == "__main__":
    main()
