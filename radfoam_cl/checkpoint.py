"""HDF5 checkpoints of a training run, written atomically.

Layout (format version 1): attributes ``radfoam_cl_format``, ``package_version``,
``field``, ``iteration``, ``n_shell``, ``config`` (JSON), ``rng_state`` (JSON),
``adam_step``; datasets ``points``, ``density_raw``, ``sh``, ``tets``, ``neighbors``,
``mesh_points`` (the positions the mesh was built from, so a resumed run locates
cameras exactly as the uninterrupted one would), ``normalization`` (4x4, dataset ->
normalized frame), ``adam/<group>/m``, ``adam/<group>/v`` and, optional,
``point_stats`` (N x 4, the densification statistics since the last densification).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from . import __version__
from .data.dataset import Normalization
from .foam import Foam
from .mesh import build_mesh
from .optim import Adam, AdamState

FORMAT_VERSION = 1
REQUIRED = ("points", "density_raw", "sh", "tets", "neighbors", "mesh_points", "normalization")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be loaded; the message names the file."""


def save_checkpoint(path, state, config, normalization: Normalization) -> Path:
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    foam = state.foam
    adam_state = state.adam.state()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["radfoam_cl_format"] = FORMAT_VERSION
            f.attrs["package_version"] = __version__
            f.attrs["field"] = foam.field
            f.attrs["iteration"] = int(state.iteration)
            f.attrs["n_shell"] = int(state.n_shell)
            f.attrs["config"] = config.to_json()
            f.attrs["rng_state"] = json.dumps(state.rng.bit_generator.state)
            f.attrs["adam_step"] = int(adam_state.step)
            f["points"] = foam.points
            f["density_raw"] = foam.density_raw
            f["sh"] = foam.sh
            f["tets"] = foam.mesh.tets
            f["neighbors"] = foam.mesh.neighbors
            f["mesh_points"] = state.mesh_points
            f["normalization"] = normalization.as_matrix()
            if state.point_stats is not None:
                f["point_stats"] = state.point_stats
            group = f.create_group("adam")
            for name, (m, v) in adam_state.moments.items():
                group[f"{name}/m"] = m
                group[f"{name}/v"] = v
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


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
        tets = f["tets"][()]
        if "point_stats" in f:
            meta["point_stats"] = f["point_stats"][()]
        meta["adam"] = {
            name: (f[f"adam/{name}/m"][()], f[f"adam/{name}/v"][()]) for name in f.get("adam", {})
        }
    mesh = build_mesh(mesh_points)
    if not np.array_equal(mesh.tets, tets):
        raise CheckpointError(f"{path}: stored mesh does not match its points")
    meta["mesh_points"] = mesh_points
    return Foam(points, density, sh, field=str(meta["field"]), mesh=mesh), meta


def load_train_state(path, device):
    """(TrainState, TrainConfig, Normalization) to resume training from ``path``."""
    from .train import TrainConfig, TrainState

    foam, meta = load_foam(path)
    try:
        values = json.loads(meta["config"])
        # Runs saved before coarse to fine existed trained at full resolution throughout:
        # resume them so (the new default would switch them to reduced resolution).
        values.setdefault("coarse_until", 0.0)
        config = TrainConfig.from_dict(values)
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: bad stored config ({exc})") from exc
    rng = np.random.default_rng()
    rng.bit_generator.state = json.loads(meta["rng_state"])
    adam = Adam(device, eps=config.adam_eps)
    adam.load_state(AdamState(int(meta["adam_step"]), meta["adam"]))
    state = TrainState(
        foam,
        int(meta["n_shell"]),
        int(meta["iteration"]),
        adam,
        rng,
        meta["mesh_points"],
        point_stats=meta.get("point_stats"),
    )
    return state, config, meta["normalization"]
