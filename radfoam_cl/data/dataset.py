"""Posed images for training and evaluation, whatever the source format."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera


class DatasetError(ValueError):
    """A dataset folder or file that cannot be used; the message names it."""


@dataclass
class Normalization:
    """world_normalized = scale * (world - centre); stored with checkpoints."""

    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def apply_c2w(self, c2w: np.ndarray) -> np.ndarray:
        out = np.array(c2w, dtype=np.float64)
        out[:3, 3] = self.scale * (out[:3, 3] - self.centre)
        return out

    def undo_points(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points) / self.scale + self.centre

    def as_matrix(self) -> np.ndarray:
        """4x4 similarity taking dataset coordinates to normalized ones."""
        m = np.eye(4)
        m[:3, :3] *= self.scale
        m[:3, 3] = -self.scale * np.asarray(self.centre)
        return m

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Normalization:
        scale = float(matrix[0, 0])
        return cls(centre=-np.asarray(matrix[:3, 3]) / scale, scale=scale)


@dataclass
class Dataset:
    name: str
    root: Path
    cameras: list[Camera]
    images: list[np.ndarray]  # float32 (H, W, 3) in [0, 1]
    image_names: list[str]
    normalization: Normalization
    background: tuple[float, float, float]
    points: np.ndarray | None = None  # (P, 3) SfM points, normalized frame
    point_colours: np.ndarray | None = None  # (P, 3) in [0, 1]
    # No image had transparent pixels: the foam must be opaque everywhere, and the
    # trainer may composite on any background (it draws a random one per iteration).
    opaque: bool = True
    # What the loader had to fix and the user should hear about (one line each).
    notes: list[str] = field(default_factory=list)
    # The files it was read from: camera files (fingerprinted by content) and images
    # (by name and size), for dataset_fingerprint.
    camera_files: list[Path] = field(default_factory=list)
    image_files: list[Path] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.cameras)


def dataset_fingerprint(dataset: Dataset) -> str:
    """A hash of what defines a dataset for training: its camera files' contents and
    its images' names and sizes (stored with checkpoints; resuming on other data is
    refused). Cheap: images are not read."""
    import hashlib

    digest = hashlib.sha256()
    for path in sorted(dataset.camera_files):
        digest.update(f"camera {path.name}\n".encode())
        digest.update(hashlib.sha256(Path(path).read_bytes()).digest())
    for path in sorted(dataset.image_files):
        digest.update(f"image {Path(path).name} {Path(path).stat().st_size}\n".encode())
    return digest.hexdigest()


def camera_normalization(c2ws: list[np.ndarray], target_radius: float = 1.0) -> Normalization:
    """Centre and scale so the camera centres' bounding sphere has ``target_radius``."""
    centres = np.array([c[:3, 3] for c in c2ws])
    centre = 0.5 * (centres.min(axis=0) + centres.max(axis=0))
    radius = float(np.linalg.norm(centres - centre, axis=1).max())
    return Normalization(centre=centre, scale=target_radius / max(radius, 1e-9))


def detect_format(root: Path) -> str:
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: no such folder")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a folder")
    if (root / "transforms_train.json").is_file():
        return "blender"
    if (root / "sparse").is_dir():
        return "colmap"
    raise DatasetError(
        f"{root}: unknown dataset format (expected transforms_train.json "
        "of NeRF-synthetic, or a COLMAP sparse/ folder)"
    )


def load_dataset(
    root,
    split: str = "train",
    background=(1.0, 1.0, 1.0),
    normalization: Normalization | None = None,
    downsample: int = 1,
    progress: bool = False,
) -> Dataset:
    """Load one split of the dataset at ``root`` (format detected). ``downsample``
    (COLMAP only): use images at 1/K resolution."""
    root = Path(root)
    fmt = detect_format(root)
    if fmt == "blender":
        if downsample != 1:
            raise DatasetError(f"{root}: --downsample applies to COLMAP datasets only")
        from .blender import load_blender

        return load_blender(root, split, background, normalization)
    from .colmap import load_colmap

    return load_colmap(root, split, background, normalization, downsample, progress)
