"""Frames of a video for SfM: evenly spread in time, the sharpest of each stretch.

Decoded with PyAV (PyPI ``av``), whose wheels ship their own FFmpeg libraries, so no
system ffmpeg is needed. The video is cut into equal stretches of time (1 / fps seconds
each, or duration / N for N frames) and from each stretch the frame with the largest
variance of the Laplacian (of a grey, at most 480-pixel-wide copy) is kept: a phone
moved by hand blurs many frames, and SfM matches sharp ones far better.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mts", ".mpg", ".mpeg")
SHARPNESS_WIDTH = 480
DEFAULT_FPS = 2.0


class VideoError(ValueError):
    """A video that cannot be turned into frames; one line, naming the file."""


def is_video(path) -> bool:
    path = Path(path)
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def sharpness(grey: np.ndarray) -> float:
    """Variance of the 4-neighbour Laplacian: larger for sharper images."""
    g = grey.astype(np.float32)
    laplacian = 4 * g[1:-1, 1:-1] - g[:-2, 1:-1] - g[2:, 1:-1] - g[1:-1, :-2] - g[1:-1, 2:]
    return float(laplacian.var())


def _open(video: Path):
    import av

    try:
        container = av.open(str(video))
    except (av.error.FFmpegError, OSError) as error:
        raise VideoError(f"{video}: not a video this build of FFmpeg can read ({error})") from None
    if not container.streams.video:
        container.close()
        raise VideoError(f"{video}: no video stream")
    return container


def _duration_seconds(container, stream) -> float | None:
    if stream.duration is not None and stream.time_base is not None:
        return float(stream.duration * stream.time_base)
    if container.duration is not None:
        return container.duration / 1_000_000  # microseconds (av.time_base)
    return None


def extract_frames(
    video,
    out_dir,
    fps: float | None = None,
    frames: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[str]:
    """Write the chosen frames of ``video`` into ``out_dir`` as frame_NNNNN.png and
    return their names. Give ``fps`` (frames per second of video kept) or ``frames``
    (how many, spread over the whole video); neither: DEFAULT_FPS. ``progress(n)``
    is called with the number of frames decoded so far."""
    import av

    from .images import write_image

    if fps is not None and frames is not None:
        raise VideoError("give --fps or --frames, not both")
    if fps is not None and not fps > 0:
        raise VideoError(f"--fps must be positive, got {fps}")
    if frames is not None and frames < 2:
        raise VideoError(f"--frames must be at least 2 (SfM needs two views), got {frames}")
    video, out_dir = Path(video), Path(out_dir)
    container = _open(video)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        rate = float(stream.average_rate) if stream.average_rate else 30.0
        if frames is not None:
            duration = _duration_seconds(container, stream)
            if not duration:
                raise VideoError(f"{video}: the video does not say its duration: use --fps")
            stretch, n_stretches = duration / frames, frames
        else:
            stretch, n_stretches = 1.0 / (fps or DEFAULT_FPS), None
        names: list[str] = []
        best = None  # (stretch index, sharpness, RGB frame) of the current stretch

        def keep(rgb):
            name = f"frame_{len(names):05d}.png"
            write_image(out_dir / name, rgb.astype(np.float32) / 255.0)
            names.append(name)

        decoded = 0
        for frame in container.decode(stream):
            seconds = frame.time if frame.time is not None else decoded / rate
            index = int(max(seconds, 0.0) / stretch)
            if n_stretches is not None:
                index = min(index, n_stretches - 1)
            width = min(frame.width, SHARPNESS_WIDTH)
            height = max(1, round(frame.height * width / frame.width))
            score = sharpness(
                frame.reformat(width=width, height=height, format="gray").to_ndarray()
            )
            if best is not None and index != best[0]:
                keep(best[2])
                best = None
            if best is None or score > best[1]:
                best = (index, score, frame.to_ndarray(format="rgb24"))
            decoded += 1
            if progress:
                progress(decoded)
        if best is not None:
            keep(best[2])
    except av.error.FFmpegError as error:
        raise VideoError(f"{video}: decoding failed ({error})") from None
    finally:
        container.close()
    if len(names) < 2:
        raise VideoError(
            f"{video}: {len(names)} frame(s) chosen; SfM needs at least two: use a longer "
            "video, a higher --fps or --frames"
        )
    return names
