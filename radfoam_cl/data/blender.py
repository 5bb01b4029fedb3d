"""NeRF-synthetic ("blender") datasets: transforms_{train,val,test}.json + images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..camera import GL_TO_CV, Camera, pose_problem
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
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: not a NeRF-synthetic transforms file ({exc})") from exc
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list):
        raise DatasetError(f"{path}: not a NeRF-synthetic transforms file (no 'frames' list)")
    if not frames:
        raise DatasetError(f"{path}: no frames")
    for index, frame in enumerate(frames):
        where = f"{path}: frame {index}"
        if not isinstance(frame, dict) or "file_path" not in frame:
            raise DatasetError(f"{where}: no file_path")
        where = f"{path}: frame {frame['file_path']!r}"
        if "transform_matrix" not in frame:
            raise DatasetError(f"{where}: no transform_matrix")
        try:
            c2w = np.asarray(frame["transform_matrix"], dtype=float)
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{where}: transform_matrix is not a 4x4 matrix ({exc})") from exc
        problem = pose_problem(c2w)
        if problem:
            raise DatasetError(f"{where}: {problem}")
        _focal_source(meta, frame, where)
    return meta


# Intrinsics as NeRF-synthetic (camera_angle_x) or instant-ngp / nerfstudio (fl_x, fl_y,
# cx, cy, w, h at the top level or per frame) write them.
def _field(meta: dict, frame: dict, name: str, where: str) -> float | None:
    value = frame.get(name, meta.get(name))
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise DatasetError(f"{where}: {name} must be a number, got {value!r}")
    return float(value)


def _focal_source(meta: dict, frame: dict, where: str) -> str:
    """Which field gives the frame's focal length; every intrinsic field it has must be
    a number."""
    present = {
        name: _field(meta, frame, name, where)
        for name in ("fl_x", "fl_y", "camera_angle_x", "camera_angle_y", "cx", "cy", "w", "h")
    }
    if present["fl_x"] is not None or present["fl_y"] is not None:
        return "fl"
    if present["camera_angle_x"] is not None:
        return "angle_x"
    if present["camera_angle_y"] is not None:
        return "angle_y"
    raise DatasetError(
        f"{where}: no focal length: needs camera_angle_x, or fl_x (and fl_y) at the top "
        "level or in the frame"
    )


def intrinsics(meta: dict, frame: dict, width: int, height: int, where: str):
    """(fx, fy, cx, cy) of a frame whose image is width x height pixels."""
    source = _focal_source(meta, frame, where)

    def get(name):
        return _field(meta, frame, name, where)

    for name, actual in (("w", width), ("h", height)):
        stated = get(name)
        if stated is not None and int(stated) != actual:
            raise DatasetError(
                f"{where}: image is {width}x{height} but the transforms say {name}={stated:g}"
            )
    if source == "fl":
        fx, fy = get("fl_x"), get("fl_y")
        fx, fy = (fy if fx is None else fx), (fx if fy is None else fy)
    elif source == "angle_x":
        fx = fy = 0.5 * width / np.tan(0.5 * get("camera_angle_x"))
    else:
        fx = fy = 0.5 * height / np.tan(0.5 * get("camera_angle_y"))
    cx, cy = get("cx"), get("cy")
    cx = width / 2 if cx is None else cx
    cy = height / 2 if cy is None else cy
    if not (fx > 0 and fy > 0):
        raise DatasetError(f"{where}: focal lengths must be positive, got fx={fx:g}, fy={fy:g}")
    return fx, fy, cx, cy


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
    cameras, images, names, files = [], [], [], []
    opaque = True
    for frame in meta["frames"]:
        path = _image_path(root, frame["file_path"])
        files.append(path)
        try:
            pixels = read_image(path)
        except OSError as exc:
            raise DatasetError(str(exc)) from exc
        opaque = opaque and not has_transparency(pixels)
        rgb = to_rgb(pixels, background, path).astype(np.float32)
        height, width = rgb.shape[:2]
        where = f"{root / f'transforms_{split}.json'}: frame {frame['file_path']!r}"
        fx, fy, cx, cy = intrinsics(meta, frame, width, height, where)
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
        camera_files=[root / f"transforms_{split}.json"],
        image_files=files,
    )
