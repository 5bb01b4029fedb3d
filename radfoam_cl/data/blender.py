"""NeRF-synthetic ("blender") datasets: transforms_{train,val,test}.json + images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..camera import GL_TO_CV, Camera
from .dataset import Dataset, DatasetError, Normalization, camera_normalization
from .images import has_transparency, read_image, to_rgb

IMAGE_SUFFIXES = ("", ".png", ".jpg", ".jpeg", ".exr")


def _image_path(root: Path, file_path: str) -> Path:
    base = root / file_path
    for suffix in IMAGE_SUFFIXES:
        candidate = base.with_name(base.name + suffix)
        if candidate.is_file():
            return candidate
    raise DatasetError(f"{base}: image listed in the transforms file is missing")


def read_transforms(root: Path, split: str) -> dict:
    path = root / f"transforms_{split}.json"
    if not path.is_file():
        raise DatasetError(f"{path}: no such file (splits: train, val, test)")
    try:
        meta = json.loads(path.read_text())
        frames = meta["frames"]
        if not frames:
            raise DatasetError(f"{path}: no frames")
        for frame in frames:
            frame["file_path"], np.asarray(frame["transform_matrix"], float).reshape(4, 4)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{path}: not a NeRF-synthetic transforms file ({exc})") from exc
    return meta


def load_blender(
    root: Path, split: str, background=(1.0, 1.0, 1.0), normalization: Normalization | None = None
) -> Dataset:
    root = Path(root)
    meta = read_transforms(root, split)
    if normalization is None:
        # Normalize from the training cameras, whatever split is loaded.
        train = read_transforms(root, "train")
        c2ws = [np.asarray(f["transform_matrix"], float) @ GL_TO_CV for f in train["frames"]]
        normalization = camera_normalization(c2ws)
    cameras, images, names = [], [], []
    opaque = True
    for frame in meta["frames"]:
        path = _image_path(root, frame["file_path"])
        try:
            pixels = read_image(path)
        except OSError as exc:
            raise DatasetError(str(exc)) from exc
        opaque = opaque and not has_transparency(pixels)
        rgb = to_rgb(pixels, background, path).astype(np.float32)
        height, width = rgb.shape[:2]
        if "fl_x" in meta or "fl_x" in frame:
            fx = float(frame.get("fl_x", meta.get("fl_x")))
            fy = float(frame.get("fl_y", meta.get("fl_y", fx)))
        else:
            fx = fy = 0.5 * width / np.tan(0.5 * float(meta["camera_angle_x"]))
        cx = float(frame.get("cx", meta.get("cx", width / 2)))
        cy = float(frame.get("cy", meta.get("cy", height / 2)))
        c2w = np.asarray(frame["transform_matrix"], float) @ GL_TO_CV
        cameras.append(Camera.pinhole(width, height, fx, fy, cx, cy, normalization.apply_c2w(c2w)))
        images.append(rgb)
        names.append(path.name)
    return Dataset(
        name=root.name,
        root=root,
        cameras=cameras,
        images=images,
        image_names=names,
        normalization=normalization,
        background=tuple(float(b) for b in background),
        opaque=opaque,
    )
