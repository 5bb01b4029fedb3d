"""COLMAP datasets (pycolmap): ``DATA/sparse/0`` (or ``DATA/sparse``) in .bin or .txt,
images in ``DATA/images/`` or the downsampled ``DATA/images_{2,4,8}/``.

Pinhole models map to the device's pinhole camera. Every other model (radial, OpenCV,
fisheye, ...) gets per-pixel camera-frame rays from the model's own unprojection,
computed once per camera and resolution: a ray tracer needs no undistortion.

Split (the Mip-NeRF 360 protocol): test = every 8th image in sorted-name order, or the
names listed in ``DATA/test_list.txt`` when it exists; train = the rest.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..camera import Camera, pose_problem
from .dataset import Dataset, DatasetError, Normalization, camera_normalization
from .images import has_transparency, read_image, to_rgb, write_image

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
DOWNSAMPLE_FACTORS = (1, 2, 4, 8)
TEST_EVERY = 8


def sparse_folder(root: Path) -> Path:
    """``sparse/0`` when it exists, else ``sparse`` itself."""
    for candidate in (root / "sparse" / "0", root / "sparse"):
        if any((candidate / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return candidate
    raise DatasetError(
        f"{root / 'sparse'}: no COLMAP model (expected cameras, images and points3D "
        "as .bin or .txt in sparse/0 or sparse)"
    )


def read_model(root: Path):
    import pycolmap

    folder = sparse_folder(root)
    try:
        return pycolmap.Reconstruction(str(folder)), folder
    except Exception as exc:  # pycolmap raises RuntimeError/ValueError from C++
        message = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise DatasetError(f"{folder}: cannot read the COLMAP model ({message})") from exc


def _resize_image(source: Path, target: Path, factor: int) -> None:
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(source))
    if buf.has_error:
        raise DatasetError(f"{source}: cannot read image ({buf.geterror()})")
    spec = buf.spec()
    width, height = max(1, round(spec.width / factor)), max(1, round(spec.height / factor))
    roi = oiio.ROI(0, width, 0, height, 0, 1, 0, spec.nchannels)
    # Box filter: for these integer factors, the mean of each K x K block (an area
    # filter, no aliasing from point sampling), and ~10x faster than Lanczos.
    small = oiio.ImageBufAlgo.resize(buf, filtername="box", roi=roi)
    if small.has_error:
        raise DatasetError(f"{source}: cannot resize image ({small.geterror()})")
    # OIIO filters premultiplied colour (right for alpha edges); files store it straight.
    straight = oiio.ImageBufAlgo.unpremult(small)
    write_image(target, np.clip(straight.get_pixels(oiio.FLOAT), 0.0, 1.0))


def cache_root() -> Path:
    """Where radfoam_cl keeps what it derives from read-only datasets."""
    base = os.environ.get("RADFOAM_CL_CACHE_DIR") or os.environ.get("XDG_CACHE_HOME")
    return Path(base) / "radfoam_cl" if base else Path.home() / ".cache" / "radfoam_cl"


def _writable(folder: Path) -> bool:
    try:
        probe = Path(tempfile.mkdtemp(prefix=".radfoam_cl_probe.", dir=folder))
    except OSError:
        return False
    probe.rmdir()
    return True


def image_folder(
    root: Path, downsample: int, names: list[str], progress: bool = False, notes=None
) -> Path:
    """The folder of images at ``1/downsample`` resolution; builds ``images_K`` from
    ``images`` once (in a temporary folder renamed at the end, so a user's dataset is
    never left half-written) when it is missing. A dataset folder we cannot write to
    gets its ``images_K`` in our cache folder instead (said in ``notes``)."""
    if downsample not in DOWNSAMPLE_FACTORS:
        raise DatasetError(f"downsample must be one of {DOWNSAMPLE_FACTORS}, got {downsample}")
    full = root / "images"
    if downsample == 1:
        if not full.is_dir():
            raise DatasetError(f"{full}: no such folder (the images of the COLMAP model)")
        return full
    small = root / f"images_{downsample}"
    if small.is_dir():
        return small
    if not full.is_dir():
        raise DatasetError(f"{full}: no such folder (needed to build {small.name})")
    parent = root
    if not _writable(root):
        import hashlib

        key = hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:16]
        parent = cache_root() / "downsampled" / f"{root.name}-{key}"
        small = parent / small.name
        if notes is not None:
            notes.append(f"{root} is read-only: {small.name} is in {parent}")
        if small.is_dir():
            return small
        parent.mkdir(parents=True, exist_ok=True)
    for stale in parent.glob(f".{small.name}.*"):  # from a killed earlier build
        shutil.rmtree(stale, ignore_errors=True)
    _build_downsampled(full, small, downsample, names, progress)
    return small


def _build_downsampled(full: Path, small: Path, downsample: int, names, progress) -> None:
    from tqdm import tqdm

    work = Path(tempfile.mkdtemp(prefix=f".{small.name}.", dir=small.parent))
    try:
        for name in tqdm(names, desc=f"building {small.name}", disable=not progress, unit="img"):
            source = full / name
            if not source.is_file():
                raise DatasetError(f"{source}: image referenced by the model is missing")
            target = (work / name).with_suffix(".png")
            target.parent.mkdir(parents=True, exist_ok=True)
            _resize_image(source, target, downsample)
        os.replace(work, small)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise


def _find_image(folder: Path, name: str) -> Path:
    """The image file for a model name; downsampled folders may have changed the suffix."""
    exact = folder / name
    if exact.is_file():
        return exact
    stem = (folder / name).with_suffix("")
    for suffix in (".png", ".jpg", ".jpeg", ".JPG", ".PNG"):
        candidate = stem.with_suffix(suffix)
        if candidate.is_file():
            return candidate
    raise DatasetError(f"{exact}: image referenced by the model is missing")


def split_test_names(root: Path, names: list[str]) -> set[str]:
    listed = root / "test_list.txt"
    if listed.is_file():
        wanted = {line.strip() for line in listed.read_text().splitlines() if line.strip()}
        unknown = wanted - set(names)
        if unknown:
            raise DatasetError(
                f"{listed}: {len(unknown)} name(s) not in the model, e.g. {sorted(unknown)[0]}"
            )
        return wanted
    return set(sorted(names)[::TEST_EVERY])


def camera_for(model_camera, width: int, height: int, c2w: np.ndarray, cache: dict) -> Camera:
    """Our camera for a COLMAP camera at ``width x height`` (intrinsics rescaled)."""
    import pycolmap

    camera = pycolmap.Camera(model_camera.todict())  # a copy: rescale mutates
    if (camera.width, camera.height) != (width, height):
        camera.rescale(width, height)
    name = camera.model.name
    fx, fy = camera.focal_length_x, camera.focal_length_y
    cx, cy = camera.principal_point_x, camera.principal_point_y
    if name in PINHOLE_MODELS:
        return Camera.pinhole(width, height, fx, fy, cx, cy, c2w)
    key = (model_camera.camera_id, width, height)
    table = cache.get(key)
    if table is None:
        table = unprojection_table(camera)
        cache[key] = table
    return Camera.with_ray_table(width, height, fx, fy, cx, cy, c2w, name.lower(), table)


def unprojection_table(camera) -> np.ndarray:
    """(H*W, 3) unit camera-frame rays through the pixel centres, row-major."""
    cols, rows = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    pixels = np.stack([cols.reshape(-1) + 0.5, rows.reshape(-1) + 0.5], axis=1)
    rays = np.asarray(camera.cam_ray_from_img(pixels), dtype=np.float64)
    bad = ~np.isfinite(rays).all(axis=1)
    if bad.any():
        raise DatasetError(
            f"COLMAP camera {camera.camera_id} ({camera.model.name}): "
            f"{int(bad.sum())} pixel(s) cannot be unprojected with its parameters"
        )
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _c2w(image) -> np.ndarray:
    world_to_cam = np.eye(4)
    world_to_cam[:3] = image.cam_from_world().matrix()
    return np.linalg.inv(world_to_cam)


def load_colmap(
    root: Path,
    split: str = "train",
    background=(1.0, 1.0, 1.0),
    normalization: Normalization | None = None,
    downsample: int = 1,
    progress: bool = False,
) -> Dataset:
    root = Path(root)
    if split not in ("train", "test"):
        raise DatasetError(f"{root}: COLMAP datasets have the splits train and test, not {split!r}")
    model, folder = read_model(root)
    registered = sorted(
        (image for image in model.images.values() if image.has_pose), key=lambda im: im.name
    )
    if not registered:
        raise DatasetError(f"{folder}: the model has no registered images")
    names = [image.name for image in registered]
    test = split_test_names(root, names)
    chosen = [im for im in registered if (im.name in test) == (split == "test")]
    if not chosen:
        raise DatasetError(f"{root}: the {split} split is empty")
    notes = []
    images_dir = image_folder(root, downsample, names, progress, notes)
    if normalization is None:
        train_c2w = [_c2w(im) for im in registered if im.name not in test]
        normalization = camera_normalization(train_c2w or [_c2w(im) for im in registered])

    for image in registered:
        problem = pose_problem(_c2w(image))
        if problem:
            raise DatasetError(f"{folder}: image {image.name!r}: {problem}")
    cameras, pixels_list, table_cache = [], [], {}
    opaque = True
    files = []
    for image in chosen:
        path = _find_image(images_dir, image.name)
        files.append(path)
        try:
            pixels = read_image(path)
        except OSError as exc:
            raise DatasetError(f"{path}: corrupt or not an image ({exc})") from exc
        height, width = pixels.shape[:2]
        model_camera = model.cameras[image.camera_id]
        expected = (model_camera.width / downsample, model_camera.height / downsample)
        if abs(width - expected[0]) > 1 or abs(height - expected[1]) > 1:
            raise DatasetError(
                f"{path}: image is {width}x{height} but COLMAP camera {image.camera_id} is "
                f"{model_camera.width}x{model_camera.height}"
                + (f" (expected about 1/{downsample} of it)" if downsample > 1 else "")
            )
        c2w = normalization.apply_c2w(_c2w(image))
        cameras.append(camera_for(model_camera, width, height, c2w, table_cache))
        opaque = opaque and not has_transparency(pixels)
        pixels_list.append(to_rgb(pixels, background, path).astype(np.float32))

    points = colours = None
    if model.num_points3D():
        xyz = np.array([p.xyz for p in model.points3D.values()], dtype=np.float64)
        rgb = np.array([p.color for p in model.points3D.values()], dtype=np.float64) / 255.0
        finite = np.isfinite(xyz).all(axis=1)
        if not finite.all():
            notes.append(
                f"{folder}: dropped {int((~finite).sum())} of {len(xyz)} points3D with "
                "non-finite coordinates"
            )
        points = normalization.scale * (xyz[finite] - normalization.centre)
        colours = rgb[finite]
    return Dataset(
        name=root.name,
        root=root,
        cameras=cameras,
        images=pixels_list,
        image_names=[image.name for image in chosen],
        normalization=normalization,
        background=tuple(float(b) for b in background),
        points=points,
        point_colours=colours,
        opaque=opaque,
        notes=notes,
        camera_files=sorted(p for p in folder.iterdir() if p.is_file())
        + [p for p in (root / "test_list.txt",) if p.is_file()],
        image_files=files,
    )
