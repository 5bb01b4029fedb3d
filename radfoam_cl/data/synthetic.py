"""The built-in scene: textured spheres on a textured ground under a sky gradient,
ray-traced analytically in NumPy and written in the NeRF-synthetic layout.

Textures are solid (3D) multi-octave value noise mixed into per-object palettes:
rich enough for SIFT to match between views, smooth enough for a foam to fit.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import GL_TO_CV, look_at
from .images import write_image

SPHERES = (  # centre, radius, palette (dark, light), noise frequency
    ((0.0, 0.0, 0.55), 0.55, ((0.65, 0.12, 0.08), (0.98, 0.78, 0.25)), 4.0),
    ((0.95, -0.55, 0.38), 0.38, ((0.05, 0.25, 0.55), (0.55, 0.90, 0.95)), 6.0),
    ((-0.85, -0.45, 0.32), 0.32, ((0.10, 0.45, 0.12), (0.85, 0.95, 0.40)), 7.0),
    ((-0.35, 0.95, 0.42), 0.42, ((0.35, 0.10, 0.45), (0.95, 0.70, 0.90)), 5.0),
)
GROUND_PALETTE = ((0.30, 0.24, 0.18), (0.82, 0.76, 0.62))
GROUND_RADIUS = 2.2  # the ground is a disc; beyond it the sky shows
LIGHT = np.array([0.4, -0.5, 0.75]) / np.linalg.norm([0.4, -0.5, 0.75])


def _lattice_values(seed: int, size: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 1.0, (size, size, size))


_LATTICE = _lattice_values(7)


def value_noise(p: np.ndarray, octaves: int = 4) -> np.ndarray:
    """Smooth solid noise in [0, 1] at points p (..., 3)."""
    total = np.zeros(p.shape[:-1])
    amplitude, norm = 1.0, 0.0
    size = _LATTICE.shape[0]
    flat = _LATTICE.ravel()
    for octave in range(octaves):
        q = p * (2.0**octave) + 17.0 * octave
        base = np.floor(q).astype(np.int64)
        frac = q - base
        smooth = frac * frac * (3.0 - 2.0 * frac)
        # Per axis, the lattice coordinate and the weight of each side: every corner
        # below reuses them (the same products in the same order as a per-corner
        # weight, so the images stay bit for bit what they were).
        sides = [
            [
                (
                    (base[..., axis] + side) % size,
                    smooth[..., axis] if side else 1.0 - smooth[..., axis],
                )
                for side in (0, 1)
            ]
            for axis in range(3)
        ]
        acc = np.zeros(p.shape[:-1])
        for corner in range(8):
            (ix, wx), (iy, wy), (iz, wz) = (sides[axis][(corner >> axis) & 1] for axis in range(3))
            acc += wx * wy * wz * flat[(ix * size + iy) * size + iz]
        total += amplitude * acc
        norm += amplitude
        amplitude *= 0.5
    return total / norm


def _palette(noise: np.ndarray, palette) -> np.ndarray:
    dark, light = (np.asarray(c) for c in palette)
    return dark + (light - dark) * noise[..., None]


def sky(directions: np.ndarray) -> np.ndarray:
    up = np.clip(directions[..., 2], -1.0, 1.0)[..., None]
    horizon, zenith = np.array([0.92, 0.94, 0.97]), np.array([0.35, 0.55, 0.90])
    return horizon + (zenith - horizon) * np.sqrt(np.clip(up, 0.0, 1.0))


def trace_scene(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Shaded colour (R, 3) of each ray: nearest hit of spheres and ground, else sky."""
    n = len(origins)
    best_t = np.full(n, np.inf)
    colour = sky(directions)
    hits = []
    for centre, radius, palette, frequency in SPHERES:
        oc = origins - np.asarray(centre)
        b = np.einsum("ij,ij->i", oc, directions)
        c = np.einsum("ij,ij->i", oc, oc) - radius**2
        disc = b * b - c
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        ok = (disc > 0) & (t > 1e-6)
        hits.append((np.where(ok, t, np.inf), centre, radius, palette, frequency))
    tz = np.where(
        directions[:, 2] < -1e-9, -origins[:, 2] / np.minimum(directions[:, 2], -1e-9), np.inf
    )
    ground_point = origins + tz[:, None] * directions
    tz = np.where(np.linalg.norm(ground_point[:, :2], axis=1) < GROUND_RADIUS, tz, np.inf)
    for t, *_ in hits:
        best_t = np.minimum(best_t, t)
    best_t = np.minimum(best_t, tz)
    for t, centre, radius, palette, frequency in hits:
        sel = (t == best_t) & np.isfinite(t)
        if sel.any():
            p = origins[sel] + t[sel, None] * directions[sel]
            normal = (p - np.asarray(centre)) / radius
            albedo = _palette(value_noise(p * frequency), palette)
            colour[sel] = albedo * _shade(p, normal)[:, None]
    sel = (tz == best_t) & np.isfinite(tz)
    if sel.any():
        p = ground_point[sel]
        checker = ((np.floor(p[:, 0] * 2.0) + np.floor(p[:, 1] * 2.0)) % 2)[:, None]
        albedo = _palette(value_noise(p * 3.0), GROUND_PALETTE) * (0.8 + 0.2 * checker)
        normal = np.tile([0.0, 0.0, 1.0], (len(p), 1))
        colour[sel] = albedo * _shade(p, normal)[:, None]
    return np.clip(colour, 0.0, 1.0)


def _shade(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Lambert + ambient, with hard shadows from the spheres."""
    lit = np.clip(normals @ LIGHT, 0.0, 1.0)
    origins = points + 1e-4 * normals
    shadow = np.zeros(len(points), dtype=bool)
    for centre, radius, *_ in SPHERES:
        oc = origins - np.asarray(centre)
        b = oc @ LIGHT
        c = np.einsum("ij,ij->i", oc, oc) - radius**2
        disc = b * b - c
        shadow |= (disc > 0) & (-b - np.sqrt(np.maximum(disc, 0.0)) > 0)
    return 0.35 + 0.65 * lit * ~shadow


@dataclass(frozen=True)
class SceneSpec:
    n_train: int = 48
    n_test: int = 8
    width: int = 96
    height: int = 96
    fov_degrees: float = 50.0
    radius: float = 3.6
    seed: int = 0


def hemisphere_c2w(spec: SceneSpec, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """OpenCV c2w of cameras on the upper hemisphere looking at the scene centre."""
    poses = []
    golden = np.pi * (3.0 - np.sqrt(5.0))
    for i in range(n):
        elevation = np.radians(12.0 + 50.0 * (i + 0.5) / n)
        azimuth = i * golden + rng.uniform(-0.1, 0.1)
        eye = spec.radius * np.array(
            [
                np.cos(elevation) * np.cos(azimuth),
                np.cos(elevation) * np.sin(azimuth),
                np.sin(elevation),
            ]
        )
        poses.append(look_at(eye, [0.0, 0.0, 0.35]))
    return poses


def render_view(spec: SceneSpec, c2w_cv: np.ndarray) -> np.ndarray:
    focal = 0.5 * spec.width / np.tan(0.5 * np.radians(spec.fov_degrees))
    cols, rows = np.meshgrid(np.arange(spec.width) + 0.5, np.arange(spec.height) + 0.5)
    d = (
        np.stack(
            [(cols - spec.width / 2) / focal, (rows - spec.height / 2) / focal, np.ones_like(cols)],
            -1,
        ).reshape(-1, 3)
        @ c2w_cv[:3, :3].T
    )
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(c2w_cv[:3, 3], d.shape)
    # 2x2 supersampling so edges are not aliased.
    offsets = [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)]
    image = np.zeros((spec.height * spec.width, 3))
    right, down = c2w_cv[:3, 0], c2w_cv[:3, 1]
    for dx, dy in offsets:
        ds = d + (dx * right + dy * down) / focal
        ds /= np.linalg.norm(ds, axis=1, keepdims=True)
        image += trace_scene(o, ds)
    return (image / len(offsets)).reshape(spec.height, spec.width, 3)


# A mirror and a glass sphere in front of the scene's own spheres, in its world frame
# (the floor is z = 0): the objects `radfoam demo` and examples/mirror_sphere.py insert.
INSERTED_OBJECTS = {
    "objects": [
        {"type": "sphere", "center": [0.9, -0.9, 0.4], "radius": 0.4,
         "material": {"type": "mirror"}},
        {"type": "sphere", "center": [-0.9, -0.9, 0.4], "radius": 0.4,
         "material": {"type": "glass", "ior": 1.5}},
    ]
}  # fmt: skip


def write_scene(out_dir, spec: SceneSpec = SceneSpec(), progress=None) -> Path:
    """Render the scene into ``out_dir`` (NeRF-synthetic layout: transforms_*.json and
    PNGs). Written into a temporary folder and renamed, so a failure leaves nothing."""
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir} exists and is not empty")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        rng = np.random.default_rng(spec.seed)
        poses = hemisphere_c2w(spec, spec.n_train + spec.n_test, rng)
        order = rng.permutation(len(poses))
        splits = {"train": order[: spec.n_train], "test": order[spec.n_train :]}
        splits["val"] = splits["test"]
        done = 0
        for split in ("train", "test"):
            (tmp / split).mkdir()
            frames = []
            for k, index in enumerate(splits[split]):
                c2w = poses[index]
                write_image(tmp / split / f"r_{k}.png", render_view(spec, c2w))
                frames.append(
                    {"file_path": f"./{split}/r_{k}", "transform_matrix": (c2w @ GL_TO_CV).tolist()}
                )
                done += 1
                if progress:
                    progress(done, spec.n_train + spec.n_test)
            meta = {"camera_angle_x": float(np.radians(spec.fov_degrees)), "frames": frames}
            (tmp / f"transforms_{split}.json").write_text(json.dumps(meta, indent=1))
        shutil.copy(tmp / "transforms_test.json", tmp / "transforms_val.json")
        if out_dir.exists():
            out_dir.rmdir()
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir
