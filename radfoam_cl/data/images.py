"""Image files through OpenImageIO; writes are atomic (temporary file, then rename)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..files import atomic_path


def write_image(path, pixels: np.ndarray) -> None:
    """Write float pixels in [0, 1] (H, W, C; alpha not premultiplied) as PNG (8-bit) or
    EXR (float), atomically."""
    import OpenImageIO as oiio

    path = Path(path)
    pixels = np.ascontiguousarray(pixels, dtype=np.float32)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    height, width, channels = pixels.shape
    is_exr = path.suffix.lower() == ".exr"
    fmt = oiio.FLOAT if is_exr else oiio.UINT8
    data = pixels if is_exr else np.clip(pixels, 0.0, 1.0)
    with atomic_path(path, prefix=f".{path.stem}.", suffix=path.suffix) as tmp:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise OSError(f"cannot write {path}: {oiio.geterror()}")
        spec = oiio.ImageSpec(width, height, channels, fmt)
        spec.attribute("oiio:UnassociatedAlpha", 1)  # pixels are straight alpha
        if not out.open(tmp, spec) or not out.write_image(data):
            message = out.geterror()
            out.close()
            raise OSError(f"cannot write {path}: {message}")
        out.close()


def read_image(path) -> np.ndarray:
    """Float32 pixels (H, W, C) in [0, 1] for integer formats; alpha not premultiplied."""
    import OpenImageIO as oiio

    # Straight (unassociated) alpha, as PNG stores it: OIIO would premultiply by
    # default, and compositing on the background would then apply alpha twice.
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    image = oiio.ImageInput.open(str(path), config)
    if image is None:
        raise OSError(f"cannot read {path}: {oiio.geterror()}")
    try:
        pixels = image.read_image(oiio.FLOAT)
    finally:
        image.close()
    if pixels is None:
        raise OSError(f"cannot read {path}: not a readable image")
    return np.asarray(pixels, dtype=np.float32)


def has_transparency(pixels: np.ndarray) -> bool:
    """Whether an image has an alpha channel that is not everywhere 1."""
    return pixels.shape[2] in (2, 4) and bool((pixels[:, :, -1] < 1.0).any())


def to_rgb(pixels: np.ndarray, background, path: Path) -> np.ndarray:
    """RGB from grey, grey + alpha, RGB or RGBA pixels; alpha composited on ``background``."""
    channels = pixels.shape[2]
    if channels == 1:
        return np.repeat(pixels, 3, axis=2)
    if channels == 2:  # grey + alpha
        grey, alpha = pixels[:, :, :1], pixels[:, :, 1:2]
        return np.repeat(grey, 3, axis=2) * alpha + (1 - alpha) * np.asarray(background)
    if channels == 3:
        return pixels
    if channels == 4:
        alpha = pixels[:, :, 3:4]
        return pixels[:, :, :3] * alpha + (1 - alpha) * np.asarray(background)
    raise ValueError(f"{path}: unsupported channel count {channels}")


def block_means(values: np.ndarray, factor: int) -> np.ndarray:
    """(H // factor, W // factor, C) means of the factor x factor blocks of (H, W, C)
    values (rows and columns past the last whole block dropped)."""
    h, w = values.shape[0] // factor, values.shape[1] // factor
    blocks = values[: h * factor, : w * factor].reshape(h, factor, w, factor, -1)
    return blocks.mean(axis=(1, 3))
