"""Command-line pieces the benchmark scripts share."""

from __future__ import annotations

import json


def set_overrides(items: list[str]) -> dict:
    """TrainConfig fields from --set KEY=JSON items."""
    return {key: json.loads(value) for key, value in (item.split("=", 1) for item in items)}
