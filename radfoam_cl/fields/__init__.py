"""The fields a foam's values can define, behind one interface (fields/base.py)."""

from __future__ import annotations

from .base import Field
from .tet import TetField
from .voronoi import VoronoiField

_FIELDS: dict[str, Field] = {field.name: field for field in (TetField(), VoronoiField())}
FIELD_NAMES = tuple(_FIELDS)


def field_for(name: str) -> Field:
    field = _FIELDS.get(name)
    if field is None:
        raise ValueError(f"unknown field {name!r}; available: {', '.join(FIELD_NAMES)}")
    return field


__all__ = ["FIELD_NAMES", "Field", "TetField", "VoronoiField", "field_for"]
