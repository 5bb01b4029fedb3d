"""A folder of photos (or a video) -> a COLMAP dataset, by pycolmap's SfM on the CPU:
feature extraction, matching (exhaustive or sequential), incremental mapping; the
largest model is kept. Everything is built in a temporary folder beside the destination
and renamed at the end, so a failure leaves nothing under the destination's name.

A video's frames are chosen by data/video.py (evenly spread, the sharpest of each
stretch) and written straight into ``images/``.

Layout written: ``images/`` (copies, or the video's frames), ``sparse/0/`` (binary
model), ``images_{2,4,8}/``, ``database.db``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .colmap import image_folder
from .images import read_image

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
MATCHERS = ("exhaustive", "sequential")
CAMERA_MODELS = (
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "OPENCV_FISHEYE",
    "FULL_OPENCV",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
)

# Fewer registered photos than this is no dataset: SfM found almost no matches.
MIN_REGISTERED = 3
# `radfoam ingest` warns when SfM posed less than this share of the photos (good
# captures register nearly all; the 200-pixel renders of benchmarks/scenes with
# checkerboards and text register 2-75%, and train poorly on what is left).
WARN_REGISTERED_SHARE = 0.8

log = logging.getLogger(__name__)


class IngestError(ValueError):
    """SfM cannot turn the photos into a dataset; the message says why, in one line."""


@dataclass
class VideoFrames:
    """How many frames of a video to use (data/video.py); ignored for photo folders."""

    fps: float | None = None
    frames: int | None = None


@dataclass
class IngestResult:
    root: Path
    n_photos: int
    n_registered: int
    n_points: int
    seconds: dict

    def registration_warning(self) -> str | None:
        """A one-line warning when SfM left many photos without a pose, else None."""
        missing = self.n_photos - self.n_registered
        if self.n_registered >= WARN_REGISTERED_SHARE * self.n_photos:
            return None
        return (
            f"warning: SfM posed only {self.n_registered} of {self.n_photos} photos; the other "
            f"{missing} are left out of the dataset. Repeated patterns (checkerboards, text), "
            "weak texture, small images or little overlap between neighbours give few "
            "matches: try a lower --sift-threshold (e.g. 0.002), or more, overlapping photos"
        )


def list_photos(photos: Path) -> list[str]:
    photos = Path(photos)
    if not photos.is_dir():
        raise IngestError(f"{photos}: no such folder")
    names = sorted(
        p.name for p in photos.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES
    )
    if not names:
        raise IngestError(
            f"{photos}: no photos (expected files ending in {', '.join(PHOTO_SUFFIXES)})"
        )
    if len(names) < 2:
        raise IngestError(f"{photos}: one photo; SfM needs at least two overlapping photos")
    return names


def _check_readable(photos: Path, names: list[str]) -> None:
    for name in names:
        try:
            read_image(photos / name)
        except OSError as exc:
            raise IngestError(f"{photos / name}: corrupt or not an image") from exc


def ingest(
    photos,
    out,
    matcher: str = "exhaustive",
    camera_model: str = "SIMPLE_RADIAL",
    single_camera: bool = True,
    pyramid: tuple[int, ...] = (2, 4, 8),
    peak_threshold: float = 0.0067,
    stage: Callable[[str], None] | None = None,
    progress: bool = True,
    colmap_log: bool = False,
    fps: float | None = None,
    frames: int | None = None,
) -> IngestResult:
    """Run SfM on the photos in ``photos`` (a folder, or a video file: then ``fps`` or
    ``frames`` say how many of its frames to use, data/video.py) and write the dataset
    to ``out``. ``stage(message)`` is told when each stage starts; ``colmap_log``
    keeps COLMAP's own (verbose) log on stderr, else only its errors show."""
    import pycolmap

    previous_level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if colmap_log else 2
    quiet = contextlib.nullcontext() if colmap_log else native_stderr_silenced()
    try:
        with quiet:
            return _ingest(
                photos,
                out,
                matcher,
                camera_model,
                single_camera,
                pyramid,
                peak_threshold,
                stage,
                progress,
                VideoFrames(fps, frames),
            )
    finally:
        pycolmap.logging.minloglevel = previous_level


@contextlib.contextmanager
def native_stderr_silenced():
    """COLMAP's C++ logging writes to file descriptor 2 whatever its log level (its
    errors about a failed reconstruction come before ours): send fd 2 to a scratch file
    while pycolmap runs, and keep Python's own stderr (progress bars, messages) on the
    real one."""
    import sys

    try:
        sys.stderr.flush()
        original = os.dup(2)
    except (OSError, ValueError):  # no usable fd 2 (e.g. embedded): nothing to silence
        yield
        return
    python_stderr = sys.stderr
    uses_fd2 = getattr(python_stderr, "fileno", None) is not None
    try:
        uses_fd2 = uses_fd2 and python_stderr.fileno() == 2
    except (OSError, ValueError):
        uses_fd2 = False
    with tempfile.TemporaryFile() as scratch:
        os.dup2(scratch.fileno(), 2)
        if uses_fd2:
            sys.stderr = os.fdopen(os.dup(original), "w", buffering=1)
        try:
            yield
        finally:
            if uses_fd2:
                sys.stderr.flush()
                sys.stderr.close()
                sys.stderr = python_stderr
            os.dup2(original, 2)
            os.close(original)


def _created_parents(folder: Path) -> list[Path]:
    """The folders ``folder.mkdir(parents=True)`` would create, deepest first."""
    missing = []
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    return missing


def _ingest(
    photos,
    out,
    matcher,
    camera_model,
    single_camera,
    pyramid,
    peak_threshold,
    stage,
    progress,
    video_frames: VideoFrames,
) -> IngestResult:
    import pycolmap

    from .video import is_video

    photos, out = Path(photos), Path(out)
    if matcher not in MATCHERS:
        raise IngestError(f"unknown matcher {matcher!r}; choose from {', '.join(MATCHERS)}")
    if camera_model not in CAMERA_MODELS:
        raise IngestError(
            f"unknown camera model {camera_model!r}; choose from {', '.join(CAMERA_MODELS)}"
        )
    if out.exists():
        raise IngestError(f"{out}: already exists (choose a new --out)")
    tell = stage or (lambda message: None)
    video = photos if is_video(photos) else None
    if video is None:
        if video_frames.fps is not None or video_frames.frames is not None:
            raise IngestError(f"{photos}: --fps and --frames apply to a video file")
        names = list_photos(photos)
        tell(f"checking {len(names)} photos")
        _check_readable(photos, names)
    created = _created_parents(out.parent)
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.ingest.*"):  # a killed earlier ingest's
        shutil.rmtree(stale, ignore_errors=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.ingest.", dir=out.parent))
    seconds = {}
    try:
        images = work / "images"
        images.mkdir()
        if video is None:
            for name in names:
                shutil.copy2(photos / name, images / name)
        else:
            names = _video_frames(video, images, video_frames, tell, progress)
        database = work / "database.db"

        t0 = time.perf_counter()
        tell("extracting SIFT features")
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.sift.peak_threshold = peak_threshold
        # One thread: with several, images get their database ids in the order their
        # threads finish, and the mapper's result follows that order: it differed run
        # to run until this was set.
        extraction.num_threads = 1
        pycolmap.extract_features(
            database,
            images,
            camera_mode=pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.AUTO,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        seconds["features"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        tell(f"matching features ({matcher})")
        match = pycolmap.match_exhaustive if matcher == "exhaustive" else pycolmap.match_sequential
        # A fixed RANSAC seed: COLMAP's default (-1) seeds geometric verification from the
        # clock, so the same photos gave different inlier sets, and SfM different results.
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = 0
        # One thread, as for the features: the same photos then give the same matches.
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = 1
        match(
            database,
            matching_options=matching,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )
        seconds["matching"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        tell("incremental mapping")
        models = _map(database, images, work / "models", len(names), progress)
        seconds["mapping"] = time.perf_counter() - t0
        if not models:
            raise IngestError(
                f"{photos}: SfM registered no images (too few feature matches between "
                "the photos: they need overlap and texture)"
            )
        model = max(models.values(), key=lambda m: m.num_reg_images())
        if model.num_reg_images() < MIN_REGISTERED:
            raise IngestError(
                f"{photos}: SfM registered only {model.num_reg_images()} of {len(names)} "
                "photos (too few feature matches between them: repeated patterns, weak "
                "texture or little overlap); try a lower --sift-threshold"
            )
        sparse = work / "sparse" / "0"
        sparse.mkdir(parents=True)
        model.write_binary(str(sparse))
        shutil.rmtree(work / "models", ignore_errors=True)

        t0 = time.perf_counter()
        registered = sorted(image.name for image in model.images.values() if image.has_pose)
        for factor in pyramid:
            tell(f"building images_{factor}")
            image_folder(work, factor, registered)
        seconds["pyramid"] = time.perf_counter() - t0
        result = IngestResult(
            out, len(names), model.num_reg_images(), model.num_points3D(), seconds
        )
        os.replace(work, out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        for folder in created:  # the parents this call made, if still empty
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    return result


def _video_frames(video: Path, images: Path, wanted: VideoFrames, tell, progress) -> list[str]:
    from tqdm import tqdm

    from .video import DEFAULT_FPS, extract_frames

    how = (
        f"{wanted.frames} frames" if wanted.frames else f"{wanted.fps or DEFAULT_FPS:g} per second"
    )
    tell(f"choosing the sharpest frames of {video.name} ({how})")
    with tqdm(desc="decoding", unit=" frames", disable=not progress, leave=False) as bar:
        names = extract_frames(
            video, images, wanted.fps, wanted.frames, lambda n: bar.update(n - bar.n)
        )
    tell(f"kept {len(names)} frames")
    return names


def _map(database: Path, images: Path, output: Path, n_photos: int, progress: bool) -> dict:
    import pycolmap
    from tqdm import tqdm

    output.mkdir()
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = 0
    # One thread: with several (bundle adjustment, registration) a video of the built-in
    # scene registered 21 of 32 frames in one run of tests/test_video.py and all of them
    # in others (session 18).
    options.num_threads = 1
    bar = tqdm(total=n_photos, desc="registering", unit="img", disable=not progress)

    def next_image():
        bar.update(1)

    try:
        return pycolmap.incremental_mapping(
            database, images, output, options=options, next_image_callback=next_image
        )
    finally:
        bar.close()
