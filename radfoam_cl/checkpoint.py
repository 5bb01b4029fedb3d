"""HDF5 checkpoints of a training run, written atomically.

Layout (format version 1): attributes ``radfoam_cl_format``, ``package_version``,
``field``, ``iteration``, ``n_shell``, ``config`` (JSON), ``rng_state`` (JSON),
``adam_step``; datasets ``points``, ``density_raw``, ``sh``, the mesh's tables
(DelaunayMesh.CHECKPOINT_ARRAYS), ``mesh_points`` (the positions the mesh was built
from, so a resumed run locates cameras exactly as the uninterrupted one would),
``normalization`` (4x4, dataset -> normalized frame), ``adam/<group>/m``,
``adam/<group>/v`` and, optional,
``point_stats`` (N x 4, the densification statistics since the last densification)
and ``pending_rebuild/points`` with its attribute ``started`` (a scheduled rebuild that
was triangulating on a host thread: TrainConfig.rebuild_lag).
Optional attributes: ``dataset_fingerprint`` (checked on resume), ``imported_from``
(a scene imported from a PLY file: evaluated and rendered, not resumed).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .data.dataset import Normalization
from .fields.delaunay import DelaunayMesh, build_mesh
from .files import atomic_path
from .foam import Foam

FORMAT_VERSION = 1
REQUIRED = ("points", "density_raw", "sh", *DelaunayMesh.CHECKPOINT_ARRAYS, "mesh_points",
            "normalization")  # fmt: skip


class CheckpointError(ValueError):
    """A checkpoint file that cannot be loaded; the message names the file."""


# Test hook: the checkpoint of this iteration pauses for a minute inside its write,
# after part of the file is written (tests/test_faults.py kills the process there).
# Never set it otherwise.
PAUSE_ENV = "RADFOAM_CL_TEST_PAUSE_IN_CHECKPOINT"


def save_checkpoint(
    path, state, config, normalization: Normalization, fingerprint: str | None = None
) -> Path:
    """Write the training state atomically (a temporary file renamed over ``path``):
    a reader, or a kill at any moment, sees the previous checkpoint or this one.
    ``fingerprint``: of the dataset (data/dataset.py), checked when resuming."""
    adam_state = state.adam.state()
    return _write_checkpoint(
        path,
        state.foam,
        config,
        normalization,
        iteration=int(state.iteration),
        n_shell=int(state.n_shell),
        rng_state=state.rng.bit_generator.state,
        adam_step=int(adam_state.step),
        moments=adam_state.moments,
        mesh_points=state.mesh_points,
        point_stats=state.point_stats,
        attrs={} if fingerprint is None else {"dataset_fingerprint": fingerprint},
        pending_rebuild=state.pending_rebuild,
    )


def save_foam_checkpoint(
    path, foam: Foam, config, normalization: Normalization, n_shell: int, attrs: dict
) -> Path:
    """A checkpoint of a foam that was not trained here (an imported scene): iteration
    0, no optimizer state; ``attrs`` say where it came from."""
    return _write_checkpoint(
        path,
        foam,
        config,
        normalization,
        iteration=0,
        n_shell=n_shell,
        rng_state=np.random.default_rng(config.seed).bit_generator.state,
        adam_step=0,
        moments={},
        mesh_points=foam.points,
        point_stats=None,
        attrs=attrs,
    )


def _write_checkpoint(
    path,
    foam: Foam,
    config,
    normalization: Normalization,
    *,
    iteration: int,
    n_shell: int,
    rng_state: dict,
    adam_step: int,
    moments: dict,
    mesh_points: np.ndarray,
    point_stats: np.ndarray | None,
    attrs: dict,
    pending_rebuild=None,
) -> Path:
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["radfoam_cl_format"] = FORMAT_VERSION
            f.attrs["package_version"] = __version__
            f.attrs["field"] = foam.field
            f.attrs["iteration"] = iteration
            f.attrs["n_shell"] = n_shell
            f.attrs["config"] = config.to_json()
            f.attrs["rng_state"] = json.dumps(rng_state)
            f.attrs["adam_step"] = adam_step
            for key, value in attrs.items():
                f.attrs[key] = value
            f["points"] = foam.points
            _test_pause(f, iteration)
            f["density_raw"] = foam.density_raw
            f["sh"] = foam.sh
            for name, array in foam.mesh.checkpoint_arrays().items():
                f[name] = array
            f["mesh_points"] = mesh_points
            f["normalization"] = normalization.as_matrix()
            if point_stats is not None:
                f["point_stats"] = point_stats
            if pending_rebuild is not None:
                f["pending_rebuild/points"] = pending_rebuild.points
                f["pending_rebuild"].attrs["started"] = int(pending_rebuild.started)
            group = f.create_group("adam")
            for name, (m, v) in moments.items():
                group[f"{name}/m"] = m
                group[f"{name}/v"] = v
    return path


def _test_pause(f, iteration: int) -> None:
    if os.environ.get(PAUSE_ENV) == str(iteration):
        f.flush()
        print("checkpoint write paused (test hook)", file=sys.stderr, flush=True)
        time.sleep(60)


def read_fingerprint(path) -> str | None:
    """The dataset fingerprint stored with a checkpoint (None: saved before they were)."""
    value = read_attribute(path, "dataset_fingerprint")
    return None if value is None else str(value)


def read_attribute(path, name: str):
    """One attribute of a checkpoint (None where it has none of that name)."""
    with _open(Path(path)) as f:
        return f.attrs.get(name)


def _open(path: Path):
    import h5py

    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise CheckpointError(f"{path}: not an HDF5 file ({exc})") from exc
    if "radfoam_cl_format" not in f.attrs:
        f.close()
        raise CheckpointError(f"{path}: not a radfoam_cl checkpoint")
    version = int(f.attrs["radfoam_cl_format"])
    if version != FORMAT_VERSION:
        f.close()
        raise CheckpointError(
            f"{path}: unknown checkpoint format version {version} "
            f"(this radfoam_cl reads version {FORMAT_VERSION})"
        )
    missing = [name for name in REQUIRED if name not in f]
    if missing:
        f.close()
        raise CheckpointError(f"{path}: missing dataset(s) {', '.join(missing)}")
    return f


def load_foam(path) -> tuple[Foam, dict]:
    """The trained foam (mesh as stored) and the checkpoint's metadata."""
    path = Path(path)
    with _open(path) as f:
        points, density, sh = f["points"][()], f["density_raw"][()], f["sh"][()]
        mesh_points = f["mesh_points"][()]
        meta = {key: f.attrs[key] for key in f.attrs}
        meta["normalization"] = Normalization.from_matrix(f["normalization"][()])
        stored_mesh = {name: f[name][()] for name in DelaunayMesh.CHECKPOINT_ARRAYS}
        if "point_stats" in f:
            meta["point_stats"] = f["point_stats"][()]
        if "pending_rebuild" in f:
            group = f["pending_rebuild"]
            meta["pending_rebuild"] = (int(group.attrs["started"]), group["points"][()])
        meta["adam"] = {
            name: (f[f"adam/{name}/m"][()], f[f"adam/{name}/v"][()]) for name in f.get("adam", {})
        }
    mesh = build_mesh(mesh_points)
    if not mesh.matches(stored_mesh):
        if not mesh.same_tets(stored_mesh):
            raise CheckpointError(f"{path}: stored mesh does not match its points")
        mesh = mesh.with_tables(stored_mesh)
    meta["mesh_points"] = mesh_points
    return Foam(points, density, sh, field=str(meta["field"]), mesh=mesh), meta
