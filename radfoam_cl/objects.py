"""Analytic objects inserted into a trained foam at render time: spheres and planes
(optionally bounded: discs, rectangles) of mirror, glass or opaque material.

A ray composites the foam up to the nearest object, then a mirror reflects it, glass
splits it into a reflected and a refracted branch weighted by the Fresnel reflectance
(Snell's law for the direction; total internal reflection included), and an opaque
object ends it with its colour. Every branch walks on from the cell that holds the hit
point. A plane's normal points to its outside (the air, for glass: the half-space behind
it is glass, as a sphere's inside is). Objects are surfaces: the foam is integrated along
every piece of a ray between them, inside glass too. cl/objects.h has the kernel side.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# cl/objects.h
OBJECT_STRIDE = 7
SHAPES = {"sphere": 0, "plane": 1, "disc": 2, "rectangle": 3}
MATERIALS = {"opaque": 0, "mirror": 1, "glass": 2}
DEFAULT_MAX_BOUNCES = 8
MAX_BOUNCES_LIMIT = 15  # the kernel's branch stack holds 16


def _vector(value, name: str, length: int = 3) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (length,) or not np.isfinite(array).all():
        raise ValueError(f"{name} must be {length} finite numbers, got {value!r}")
    return array


def _colour(value, name: str) -> np.ndarray:
    colour = _vector(value, name)
    if (colour < 0).any():
        raise ValueError(f"{name} must not be negative, got {value!r}")
    return colour


@dataclass(frozen=True)
class Mirror:
    """Perfect reflection, times ``tint`` per channel."""

    tint: tuple = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Glass:
    """A dielectric of index ``ior``: reflected and refracted branches, Fresnel-weighted,
    both times ``tint``."""

    ior: float = 1.5
    tint: tuple = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Opaque:
    """An unlit colour; with ``checker`` > 0, a 3D checker of cells that size
    alternating ``colour`` and ``colour2`` (to test with)."""

    colour: tuple = (0.8, 0.8, 0.8)
    checker: float = 0.0
    colour2: tuple = (0.1, 0.1, 0.1)


Material = Mirror | Glass | Opaque


@dataclass(frozen=True)
class Sphere:
    center: tuple
    radius: float
    material: Material = Mirror()


@dataclass(frozen=True)
class Plane:
    """The plane through ``point`` with (outward) ``normal``; bounded to a disc of
    ``radius`` or to a rectangle of ``size`` = (along ``u_axis``, along normal x u),
    centred at ``point``, if given."""

    point: tuple
    normal: tuple
    material: Material = Mirror()
    radius: float | None = None
    size: tuple | None = None
    u_axis: tuple | None = None


InsertedObject = Sphere | Plane


def _material_row(material) -> tuple[int, np.ndarray, np.ndarray, float, float]:
    """(code, colour or tint, second colour, ior, checker cell)."""
    if isinstance(material, Mirror):
        return MATERIALS["mirror"], _colour(material.tint, "mirror tint"), np.zeros(3), 1.0, 0.0
    if isinstance(material, Glass):
        if not (np.isfinite(material.ior) and material.ior > 0):
            raise ValueError(f"glass ior must be positive, got {material.ior!r}")
        return (MATERIALS["glass"], _colour(material.tint, "glass tint"), np.zeros(3),
                float(material.ior), 0.0)  # fmt: skip
    if isinstance(material, Opaque):
        if not (np.isfinite(material.checker) and material.checker >= 0):
            raise ValueError(f"checker size must be >= 0, got {material.checker!r}")
        return (MATERIALS["opaque"], _colour(material.colour, "colour"),
                _colour(material.colour2, "colour2"), 1.0, float(material.checker))  # fmt: skip
    raise ValueError(f"unknown material {material!r}: use rf.Mirror, rf.Glass or rf.Opaque")


def _plane_axes(normal: np.ndarray, u_axis) -> tuple[np.ndarray, np.ndarray]:
    if u_axis is None:
        helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(normal, helper)
    else:
        u = _vector(u_axis, "u_axis")
        u = u - (u @ normal) * normal
    if np.linalg.norm(u) < 1e-9:
        raise ValueError("a rectangle's u_axis must not be parallel to its normal")
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def pack_objects(objects) -> np.ndarray:
    """[n * OBJECT_STRIDE, 4] float32, the layout of cl/objects.h."""
    rows = np.zeros((len(objects), OBJECT_STRIDE, 4), np.float32)
    for i, obj in enumerate(objects):
        material, colour, colour2, ior, checker = _material_row(obj.material)
        row = rows[i]
        if isinstance(obj, Sphere):
            if not (np.isfinite(obj.radius) and obj.radius > 0):
                raise ValueError(f"sphere radius must be positive, got {obj.radius!r}")
            row[0] = [*_vector(obj.center, "sphere center"), obj.radius]
            shape = SHAPES["sphere"]
        elif isinstance(obj, Plane):
            normal = _vector(obj.normal, "plane normal")
            if np.linalg.norm(normal) < 1e-12:
                raise ValueError("a plane's normal must not be zero")
            normal = normal / np.linalg.norm(normal)
            u, v = _plane_axes(normal, obj.u_axis)
            shape = SHAPES["plane"]
            radius = 0.0
            if obj.radius is not None and obj.size is not None:
                raise ValueError("a plane is bounded by a radius (disc) or a size, not both")
            if obj.radius is not None:
                if not (np.isfinite(obj.radius) and obj.radius > 0):
                    raise ValueError(f"disc radius must be positive, got {obj.radius!r}")
                shape, radius = SHAPES["disc"], obj.radius
            half_u = half_v = 0.0
            if obj.size is not None:
                size = _vector(obj.size, "rectangle size", 2)
                if (size <= 0).any():
                    raise ValueError(f"rectangle size must be positive, got {obj.size!r}")
                shape, (half_u, half_v) = SHAPES["rectangle"], size / 2
            row[0] = [*_vector(obj.point, "plane point"), radius]
            row[1, :3] = normal
            row[2] = [*u, half_u]
            row[3] = [*v, half_v]
        else:
            raise ValueError(f"unknown object {obj!r}: use rf.Sphere or rf.Plane")
        row[4] = [*colour, ior]
        row[5] = [*colour2, checker]
        row[6, :2] = [shape, material]
    return rows.reshape(-1, 4)


def transformed(obj: InsertedObject, scale: float, centre) -> InsertedObject:
    """``obj`` in a normalized frame x' = scale (x - centre) (a run's, from its dataset's
    world frame): positions and lengths change, directions and materials do not."""
    import dataclasses

    centre = np.asarray(centre, np.float64)

    def move(p):
        return tuple(scale * (_vector(p, "position") - centre))

    if isinstance(obj, Sphere):
        return dataclasses.replace(obj, center=move(obj.center), radius=obj.radius * scale)
    return dataclasses.replace(
        obj,
        point=move(obj.point),
        radius=None if obj.radius is None else obj.radius * scale,
        size=None if obj.size is None else tuple(np.asarray(obj.size, np.float64) * scale),
    )


def _material_from_json(spec, where: str):
    if not isinstance(spec, dict) or "type" not in spec:
        raise ValueError(f"{where}: material must be an object with a type (mirror, glass, opaque)")
    kind = spec["type"]
    fields = {k: v for k, v in spec.items() if k != "type"}
    classes = {"mirror": Mirror, "glass": Glass, "opaque": Opaque}
    if kind not in classes:
        raise ValueError(f"{where}: unknown material {kind!r}; choose from {', '.join(classes)}")
    try:
        return classes[kind](
            **{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
        )
    except TypeError as error:
        raise ValueError(f"{where}: {error}") from None


def load_objects(path) -> list[InsertedObject]:
    """Objects from a JSON file: {"objects": [{"type": "sphere", "center": [x, y, z],
    "radius": r, "material": {"type": "mirror"}}, {"type": "plane", "point": [...],
    "normal": [...], "size": [w, h] | "radius": r, "material": {"type": "glass",
    "ior": 1.5}}, ...]} (a bare list works too); coordinates as the caller's frame."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error.strerror})") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not JSON ({error.msg} at line {error.lineno})") from None
    items = data.get("objects") if isinstance(data, dict) else data
    if not isinstance(items, list) or not items:
        raise ValueError(f'{path}: expected a non-empty list of objects under "objects"')
    out = []
    for i, item in enumerate(items):
        where = f"{path}: object {i}"
        if not isinstance(item, dict) or item.get("type") not in ("sphere", "plane"):
            raise ValueError(f'{where}: type must be "sphere" or "plane"')
        fields = {k: v for k, v in item.items() if k not in ("type", "material")}
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
        material = _material_from_json(item.get("material", {"type": "mirror"}), where)
        try:
            obj = (Sphere if item["type"] == "sphere" else Plane)(**fields, material=material)
            pack_objects([obj])  # checks every value
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}: {error}") from None
        out.append(obj)
    return out
