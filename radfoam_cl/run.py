"""A training run's folder: config.json, run.json (where its data is), log.jsonl and
checkpoint.h5. Shared by the train, eval and render commands."""

from __future__ import annotations

import json
import os
from pathlib import Path

CHECKPOINT = "checkpoint.h5"


def write_json_atomic(path: Path, payload) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, path)


def run_info(run: Path) -> dict:
    path = Path(run) / "run.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run}: not a training run (no run.json)")
    return json.loads(path.read_text())


def checkpoint_path(run: Path) -> Path:
    path = Path(run) / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint in this run")
    return path


def data_path(run: Path, override: Path | None) -> Path:
    if override is not None:
        return Path(override)
    return Path(run_info(run)["data"])
