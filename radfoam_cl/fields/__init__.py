"""The fields a foam's values can define, behind one interface (fields/base.py)."""

from __future__ import annotations

from .base import Field
from .tet import TetField
from .voronoi import VoronoiField

_FIELDS: dict[str, Field] = {field.name: field for field in (TetField(), VoronoiField())}
FIELD_NAMES = tuple(_FIELDS)
#: what rf.Foam and TrainConfig use unless told otherwise
DEFAULT_FIELD = TetField.name
#: the field of the official Radiant Foam code's scene.ply (its published model)
OFFICIAL_FIELD = VoronoiField.name


def field_for(name: str) -> Field:
    field = _FIELDS.get(name)
    if field is None:
        raise ValueError(f"unknown field {name!r}; available: {', '.join(FIELD_NAMES)}")
    return field


__all__ = [
    "DEFAULT_FIELD",
    "FIELD_NAMES",
    "OFFICIAL_FIELD",
    "Field",
    "TetField",
    "VoronoiField",
    "field_for",
]
