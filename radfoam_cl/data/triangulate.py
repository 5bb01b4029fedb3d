"""Points for datasets that have poses but no SfM points (the NeRF-synthetic layout):
SIFT features of the training views, matched between views that look the same way, and
triangulated with the dataset's own poses by pycolmap (no pose is estimated, so the
points are in the dataset's frame, and a scene SfM cannot register still gets them).

Why: on checker360 the quick preset scored 22.22 dB initialized from 2,763 surface
points against 20.93 from random points (benchmarks/README.md, session 13): points on
the surfaces let the foam start where the images say something is.

Deterministic for a given dataset: extraction, matching and triangulation on one thread
(image ids follow the file names), a fixed RANSAC seed, a fixed triangulation seed
(data/ingest.py says why each).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .views import nearest_views, pinhole_views_problem

# Each view is matched with this many others, those whose optical axes are closest in
# direction (centre distance breaking near-ties): exhaustive matching of 80 views is
# 3,160 pairs, of 300 views 44,850; views that look elsewhere share few features anyway.
# But not too few: the nearest views have short baselines, and a point needs a wide one
# to pass the triangulation angle. checker360's 80 views (benchmarks/README.md): 20
# neighbours, 852 pairs, 934 points; 50, 2,175 pairs, 1,710 points; all 3,160, 2,033.
DEFAULT_NEIGHBOURS = 50
# COLMAP's SIFT contrast threshold (its own default).
DEFAULT_PEAK_THRESHOLD = 0.0067
# Fewer views or matches than this give no useful points: random init is used instead.
MIN_VIEWS = 3


@dataclass
class Triangulation:
    points: np.ndarray  # (P, 3) in the dataset's (normalized) frame
    colours: np.ndarray  # (P, 3) in [0, 1], the mean colour of each track
    n_pairs: int  # image pairs matched
    seconds: float


def triangulation_problem(dataset) -> str | None:
    """Why points cannot be triangulated for ``dataset``, or None."""
    return pinhole_views_problem(dataset, MIN_VIEWS, "triangulation")


def neighbour_pairs(cameras, neighbours: int = DEFAULT_NEIGHBOURS) -> list[tuple[int, int]]:
    """Index pairs (i < j): every view with its ``neighbours`` nearest views, nearness
    being the angle between optical axes plus the distance between centres (in the
    normalized frame the cameras' bounding radius is 1, so both are of order 1); the
    union of every view's list."""
    nearest = nearest_views(cameras, neighbours)
    pairs = {(min(i, int(j)), max(i, int(j))) for i, row in enumerate(nearest) for j in row}
    return sorted(pairs)


def triangulate(
    dataset,
    neighbours: int = DEFAULT_NEIGHBOURS,
    peak_threshold: float = DEFAULT_PEAK_THRESHOLD,
    tell=None,
) -> Triangulation:
    """Triangulate SIFT matches between ``dataset``'s views with its poses (each view
    matched with its ``neighbours`` nearest; ``peak_threshold``: SIFT's contrast
    threshold, lower finds more features in soft images). Raises ValueError where
    triangulation_problem says it cannot."""
    problem = triangulation_problem(dataset)
    if problem:
        raise ValueError(f"cannot triangulate points: {problem}")
    from .ingest import native_stderr_silenced

    tell = tell or (lambda message: None)
    start = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="radfoam-triangulate-"))
    try:
        names = _write_images(dataset, work / "images")
        camera_of = dict(zip(names, dataset.cameras, strict=True))
        database = work / "database.db"
        pairs = neighbour_pairs(dataset.cameras, neighbours)
        with native_stderr_silenced():
            tell(f"triangulating points: SIFT features of {len(names)} views")
            _extract(database, work / "images", camera_of, peak_threshold)
            tell(f"triangulating points: matching {len(pairs)} view pairs")
            _match(database, work / "pairs.txt", names, pairs)
            points, colours = _triangulate(database, work, camera_of)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return Triangulation(points, colours, len(pairs), time.perf_counter() - start)


def _write_images(dataset, folder: Path) -> list[str]:
    """8-bit PNGs of the training images, named by index (their database ids then
    follow the dataset's order)."""
    from PIL import Image

    folder.mkdir(parents=True)
    names = []
    for index, image in enumerate(dataset.images):
        name = f"{index:06d}.png"
        pixels = np.clip(np.asarray(image) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        Image.fromarray(pixels).save(folder / name)
        names.append(name)
    return names


def _extract(database: Path, images: Path, camera_of: dict, peak_threshold: float) -> None:
    """``camera_of``: our Camera for each image file name."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.peak_threshold = peak_threshold
    extraction.num_threads = 1  # ids in name order: see data/ingest.py
    pycolmap.extract_features(
        database,
        images,
        camera_mode=pycolmap.CameraMode.PER_IMAGE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    # Geometric verification uses the cameras' intrinsics: give it the dataset's, not
    # the reader's guess from the image size.
    db = pycolmap.Database.open(database)
    try:
        for image in db.read_all_images():
            camera = db.read_camera(image.camera_id)
            ours = camera_of[image.name]
            camera.params = [ours.fx, ours.fy, ours.cx, ours.cy]
            camera.has_prior_focal_length = True
            db.update_camera(camera)
    finally:
        db.close()


def _match(database: Path, pair_file: Path, names: list[str], pairs) -> None:
    import pycolmap

    pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pair_file)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0  # see data/ingest.py
    matching = pycolmap.FeatureMatchingOptions()
    # One thread, as data/ingest.py matches: with several, the same views once gave 196
    # points where they had given 195 (tests/test_triangulate.py).
    matching.num_threads = 1
    pycolmap.match_image_pairs(
        database,
        matching_options=matching,
        pairing_options=pairing,
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )


def _triangulate(database: Path, work: Path, camera_of: dict):
    """(P, 3) points and (P, 3) colours in [0, 1] from the matches in ``database`` and
    the poses of ``camera_of`` (our Camera for each image file name)."""
    import pycolmap

    model = pycolmap.Reconstruction()
    db = pycolmap.Database.open(database)
    try:
        for camera in db.read_all_cameras():
            model.add_camera_with_trivial_rig(camera)
        for image in db.read_all_images():
            world_to_camera = np.linalg.inv(camera_of[image.name].c2w)
            pose = pycolmap.Rigid3d(
                pycolmap.Rotation3d(world_to_camera[:3, :3]), world_to_camera[:3, 3]
            )
            posed = pycolmap.Image(
                name=image.name, camera_id=image.camera_id, image_id=image.image_id
            )
            model.add_image_with_trivial_frame(posed, pose)
    finally:
        db.close()
    options = pycolmap.IncrementalPipelineOptions()
    options.triangulation.random_seed = 0
    options.num_threads = 1  # as data/ingest.py's mapper: the same points every run
    output = work / "model"
    output.mkdir()
    model = pycolmap.triangulate_points(model, database, work / "images", output, options=options)
    if model.num_points3D() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    points = np.array([p.xyz for p in model.points3D.values()], dtype=np.float64)
    colours = np.array([p.color for p in model.points3D.values()], dtype=np.float64) / 255.0
    finite = np.isfinite(points).all(axis=1)
    return points[finite], colours[finite]
