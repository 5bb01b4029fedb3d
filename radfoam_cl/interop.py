"""The official Radiant Foam ``scene.ply`` in and out, and plain point clouds.

The official layout (its ``save_ply``): element ``vertex`` with float x, y, z, uint8
red, green, blue (the DC colour, 0.5 + C0 dc, clipped and quantized), float
``density`` (activated: the density per unit length the tracer integrates), uint32
``adjacency_offset`` (the end of the point's run in ``adjacency``: CSR offsets without
their leading 0) and float ``color_sh_0`` ... (the higher SH coefficients, coefficient
major, RGB inner); element ``adjacency`` with uint32 ``adjacency`` (each point's
Delaunay neighbours). The same colour convention as here (colour = max(0, 0.5 +
sum_k Y_k(d) sh_k), the same real SH basis and signs), so the values carry over as
they are. Written here as well: float ``color_dc_0..2`` (the DC term unquantized; the
official uint8 colour washes colours out) and header comments saying the field, the SH
degree, the number of shell points and the run's normalization, so that importing a
file written here restores the run. A file without them (the official code's) is read
as the official model's field (fields.OFFICIAL_FIELD) in its dataset's world frame.

Coordinates and densities are written in the dataset's world frame (x_world = x_run /
scale + centre, density_world = density_run * scale: optical depth is invariant), so
the file lines up with the dataset's cameras in other tools.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data.dataset import Normalization
from .fields import FIELD_NAMES, OFFICIAL_FIELD
from .files import atomic_path
from .foam import Foam

SH_C0 = 0.28209479177387814
COMMENT_PREFIX = "radfoam_cl"


class PlyFormatError(ValueError):
    """A PLY file that is not a radiant foam scene; the message names the file."""


@dataclass
class ImportedScene:
    foam: Foam  # in the normalized frame of ``normalization``
    normalization: Normalization
    n_shell: int
    field_stated: bool  # the file said its field (written by radfoam_cl)


def dc_colour_uint8(sh: np.ndarray) -> np.ndarray:
    return np.clip(255 * (0.5 + SH_C0 * sh[:, 0, :]), 0, 255).astype(np.uint8)


def _write_atomic(ply_data, path: Path) -> None:
    with atomic_path(path) as tmp:
        ply_data.write(tmp)


def _comments(foam: Foam, normalization: Normalization, n_shell: int) -> list[str]:
    from . import __version__

    centre = " ".join(repr(float(c)) for c in normalization.centre)
    return [
        f"{COMMENT_PREFIX} {__version__} scene",
        f"{COMMENT_PREFIX} field {foam.field}",
        f"{COMMENT_PREFIX} sh_degree {foam.sh_degree}",
        f"{COMMENT_PREFIX} n_shell {n_shell}",
        f"{COMMENT_PREFIX} normalization {float(normalization.scale)!r} {centre}",
    ]


def write_radfoam_ply(path, foam: Foam, normalization: Normalization, n_shell: int = 0) -> Path:
    """The official scene.ply layout (plus the float DC term and our header comments).
    The adjacency is of a fresh Delaunay triangulation of the points, as the
    official tracer's always is (a checkpoint's mesh is of the positions at its last
    rebuild)."""
    from plyfile import PlyData, PlyElement

    from .fields.delaunay import build_mesh

    sh = np.asarray(foam.sh, np.float32)
    n, k = sh.shape[0], sh.shape[1]
    points = normalization.undo_points(np.asarray(foam.points, np.float64))
    sigma = np.logaddexp(0.0, np.asarray(foam.density_raw, np.float64)) * normalization.scale
    offsets, neighbours = build_mesh(foam.points).adjacency()
    colour = dc_colour_uint8(sh)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
              ("blue", "u1"), ("density", "f4"), ("adjacency_offset", "u4")]  # fmt: skip
    fields += [(f"color_sh_{i}", "f4") for i in range(3 * (k - 1))]
    fields += [(f"color_dc_{i}", "f4") for i in range(3)]
    vertex = np.empty(n, dtype=fields)
    for axis, name in enumerate("xyz"):
        vertex[name] = points[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        vertex[name] = colour[:, channel]
    vertex["density"] = sigma
    vertex["adjacency_offset"] = offsets[1:]
    higher = sh[:, 1:, :].reshape(n, -1)
    for i in range(higher.shape[1]):
        vertex[f"color_sh_{i}"] = higher[:, i]
    for i in range(3):
        vertex[f"color_dc_{i}"] = sh[:, 0, i]
    adjacency = np.empty(len(neighbours), dtype=[("adjacency", "u4")])
    adjacency["adjacency"] = neighbours
    ply = PlyData(
        [PlyElement.describe(vertex, "vertex"), PlyElement.describe(adjacency, "adjacency")],
        comments=_comments(foam, normalization, n_shell),
    )
    _write_atomic(ply, path)
    return Path(path)


def write_point_cloud_ply(path, foam: Foam, normalization: Normalization, n_shell: int = 0) -> Path:
    """The foam's points (the background shell left out) with their DC colour and
    density, for MeshLab / CloudCompare."""
    from plyfile import PlyData, PlyElement

    n = foam.n_points - n_shell
    points = normalization.undo_points(np.asarray(foam.points[:n], np.float64))
    colour = dc_colour_uint8(np.asarray(foam.sh[:n], np.float32))
    sigma = np.logaddexp(0.0, np.asarray(foam.density_raw[:n], np.float64)) * normalization.scale
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
              ("blue", "u1"), ("density", "f4")]  # fmt: skip
    vertex = np.empty(n, dtype=fields)
    for axis, name in enumerate("xyz"):
        vertex[name] = points[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        vertex[name] = colour[:, channel]
    vertex["density"] = sigma
    _write_atomic(PlyData([PlyElement.describe(vertex, "vertex")], text=False), path)
    return Path(path)


def _stated(comments: list[str]) -> dict:
    values = {}
    for comment in comments:
        parts = comment.split()
        if len(parts) >= 3 and parts[0] == COMMENT_PREFIX:
            values[parts[1]] = parts[2:]
    return values


def inverse_softplus(sigma: np.ndarray) -> np.ndarray:
    """density_raw with softplus(density_raw) = sigma (float64; sigma = 0 maps to a raw
    value whose softplus underflows float32)."""
    sigma = np.maximum(np.asarray(sigma, np.float64), 1e-45)
    with np.errstate(over="ignore"):
        small = np.log(np.expm1(np.minimum(sigma, 20.0)))
    return np.where(sigma > 20.0, sigma + np.log(-np.expm1(-sigma)), small)


def read_radfoam_ply(path, world_normalization: Normalization | None = None) -> ImportedScene:
    """A scene.ply (official or written here) as a foam. The normalization comes from
    the file when it states one, else ``world_normalization`` (the dataset's own, so
    the foam sits in the frame a run on that dataset uses), else the identity."""
    from plyfile import PlyData, PlyParseError

    path = Path(path)
    try:
        ply = PlyData.read(str(path))
    except (PlyParseError, OSError, ValueError, TypeError, KeyError, IndexError) as error:
        raise PlyFormatError(f"{path}: not a readable PLY file ({error})") from None
    if "vertex" not in ply:
        raise PlyFormatError(f"{path}: no vertex element")
    vertex = ply["vertex"].data
    names = set(vertex.dtype.names or ())
    needed = {"x", "y", "z", "density"}
    if not needed <= names or not ({"red", "green", "blue"} <= names or "color_dc_0" in names):
        missing = sorted(needed - names) or ["red/green/blue or color_dc_*"]
        raise PlyFormatError(
            f"{path}: not a radiant foam scene.ply (vertex lacks {', '.join(missing)}); "
            "for a plain point cloud, train on the images instead"
        )
    stated = _stated(ply.comments)
    n = len(vertex)
    if n < 5:
        raise PlyFormatError(f"{path}: {n} points; a foam needs at least 5")
    n_higher = sum(1 for name in names if name.startswith("color_sh_"))
    k = 1 + n_higher // 3
    if n_higher % 3 or int(round(np.sqrt(k))) ** 2 != k or k > 16:
        raise PlyFormatError(
            f"{path}: {n_higher} color_sh_* properties: not 3 x ((degree + 1)^2 - 1) for "
            "an SH degree of 0 to 3"
        )
    sh = np.empty((n, k, 3), np.float32)
    if "color_dc_0" in names:
        sh[:, 0, :] = np.stack([vertex[f"color_dc_{i}"] for i in range(3)], axis=1)
    else:  # the official file's quantized colour: the best it holds
        rgb = np.stack([vertex[c] for c in ("red", "green", "blue")], axis=1) / 255.0
        sh[:, 0, :] = (rgb - 0.5) / SH_C0
    if k > 1:
        higher = np.stack([vertex[f"color_sh_{i}"] for i in range(n_higher)], axis=1)
        sh[:, 1:, :] = higher.reshape(n, k - 1, 3)
    world = np.stack([vertex[a] for a in "xyz"], axis=1).astype(np.float64)
    sigma_world = np.asarray(vertex["density"], np.float64)
    if not (np.isfinite(world).all() and np.isfinite(sigma_world).all() and np.isfinite(sh).all()):
        raise PlyFormatError(f"{path}: non-finite coordinates, densities or colours")
    if (sigma_world < 0).any():
        raise PlyFormatError(f"{path}: negative densities (the file's density is activated)")
    if "normalization" in stated:
        scale, *centre = (float(v) for v in stated["normalization"])
        normalization = Normalization(centre=np.array(centre), scale=scale)
    else:
        normalization = world_normalization or Normalization()
    points = (world - normalization.centre) * normalization.scale
    density_raw = inverse_softplus(sigma_world / normalization.scale).astype(np.float32)
    field = stated.get("field", [OFFICIAL_FIELD])[0]
    if field not in FIELD_NAMES:
        raise PlyFormatError(f"{path}: unknown field {field!r}")
    foam = Foam(points.astype(np.float32), density_raw, sh, field=field)
    n_shell = int(stated.get("n_shell", ["0"])[0])
    return ImportedScene(foam, normalization, n_shell, "field" in stated)
