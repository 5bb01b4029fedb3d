"""scene.ply out and in (radfoam_cl/interop.py; `radfoam export`, `radfoam import-ply`)."""

import json
import os

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import tiny_config
from plyfile import PlyData, PlyElement
from radfoam_cl.cli.main import cli

import radfoam_cl as rf
from radfoam_cl.checkpoint import load_foam, save_foam_checkpoint
from radfoam_cl.data.dataset import Normalization, load_dataset
from radfoam_cl.fields.delaunay import build_mesh
from radfoam_cl.interop import SH_C0, read_radfoam_ply, write_radfoam_ply


def foam_in_world(rng, n=300, sh_degree=2, field="tet"):
    points = rng.uniform(-1.0, 1.0, (n, 3))
    return rf.Foam(
        points,
        rng.normal(0.0, 1.5, n),
        rng.normal(0.0, 0.3, (n, (sh_degree + 1) ** 2, 3)),
        field=field,
    )


def test_written_adjacency_is_the_delaunay_neighbourhood(rng, tmp_path):
    foam = foam_in_world(rng, n=60)
    path = write_radfoam_ply(tmp_path / "scene.ply", foam, Normalization())
    ply = PlyData.read(str(path))
    offsets = np.concatenate([[0], ply["vertex"].data["adjacency_offset"]])
    neighbours = ply["adjacency"].data["adjacency"]
    listed = {(i, int(j)) for i in range(60) for j in neighbours[offsets[i] : offsets[i + 1]]}
    edges = {(int(a), int(b)) for t in build_mesh(foam.points).tets for a in t for b in t if a != b}
    assert listed == edges


def test_written_file_has_the_official_layout(rng, tmp_path):
    foam = foam_in_world(rng)
    normalization = Normalization(centre=np.array([1.0, -2.0, 0.5]), scale=0.25)
    path = write_radfoam_ply(tmp_path / "scene.ply", foam, normalization, n_shell=7)
    ply = PlyData.read(str(path))
    vertex, adjacency = ply["vertex"].data, ply["adjacency"].data
    official = ["x", "y", "z", "red", "green", "blue", "density", "adjacency_offset"]
    assert list(vertex.dtype.names[:8]) == official
    assert [vertex.dtype[name].kind + str(vertex.dtype[name].itemsize) for name in official] == [
        "f4", "f4", "f4", "u1", "u1", "u1", "f4", "u4"
    ]  # fmt: skip
    assert [n for n in vertex.dtype.names if n.startswith("color_sh_")] == [
        f"color_sh_{i}" for i in range(24)
    ]
    assert vertex["adjacency_offset"][-1] == len(adjacency)
    # World frame: x_world = x_run / scale + centre; density per world unit.
    world = np.stack([vertex[a] for a in "xyz"], axis=1)
    assert np.allclose(world, foam.points / 0.25 + [1.0, -2.0, 0.5], atol=1e-5)
    sigma = np.logaddexp(0, foam.density_raw.astype(np.float64)) * 0.25
    assert np.allclose(vertex["density"], sigma, rtol=1e-6)
    expected_red = np.clip(255 * (0.5 + SH_C0 * foam.sh[:, 0, 0]), 0, 255).astype(np.uint8)
    assert np.array_equal(vertex["red"], expected_red)
    assert np.allclose(vertex["color_sh_0"], foam.sh[:, 1, 0])  # coefficient-major, RGB inner
    assert np.allclose(vertex["color_sh_5"], foam.sh[:, 2, 2])
    assert any("field tet" in c for c in ply.comments)
    assert oct(os.stat(path).st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_read_back_restores_the_foam(rng, tmp_path):
    foam = foam_in_world(rng, field="voronoi")
    normalization = Normalization(centre=np.array([0.3, 0.0, -1.0]), scale=2.0)
    write_radfoam_ply(tmp_path / "scene.ply", foam, normalization, n_shell=11)
    scene = read_radfoam_ply(tmp_path / "scene.ply")
    assert scene.foam.field == "voronoi" and scene.n_shell == 11 and scene.field_stated
    assert scene.normalization.scale == 2.0
    assert np.allclose(scene.normalization.centre, [0.3, 0.0, -1.0])
    assert np.allclose(scene.foam.points, foam.points, atol=1e-6)
    assert np.array_equal(scene.foam.sh, foam.sh)
    sigma = np.logaddexp(0, foam.density_raw.astype(np.float64))
    sigma_back = np.logaddexp(0, scene.foam.density_raw.astype(np.float64))
    assert np.allclose(sigma_back, sigma, rtol=1e-6)


def write_official_ply(path, foam, sh_degree):
    """The layout of the official code's save_ply, without anything of ours."""
    n = foam.n_points
    offsets, neighbours = foam.mesh.adjacency()
    higher = foam.sh[:, 1:, :].reshape(n, -1)
    dtype = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
             ("blue", "u1"), ("density", "f4"), ("adjacency_offset", "u4")]  # fmt: skip
    dtype += [(f"color_sh_{i}", "f4") for i in range(higher.shape[1])]
    vertex = np.empty(n, dtype)
    for axis, name in enumerate("xyz"):
        vertex[name] = foam.points[:, axis]
    rgb = np.clip(255 * (0.5 + SH_C0 * foam.sh[:, 0, :]), 0, 255).astype(np.uint8)
    for channel, name in enumerate(("red", "green", "blue")):
        vertex[name] = rgb[:, channel]
    vertex["density"] = np.logaddexp(0, foam.density_raw.astype(np.float64))
    vertex["adjacency_offset"] = offsets[1:]
    for i in range(higher.shape[1]):
        vertex[f"color_sh_{i}"] = higher[:, i]
    adjacency = np.empty(len(neighbours), [("adjacency", "u4")])
    adjacency["adjacency"] = neighbours
    PlyData(
        [PlyElement.describe(vertex, "vertex"), PlyElement.describe(adjacency, "adjacency")]
    ).write(str(path))


def test_an_official_file_reads_as_the_voronoi_field(rng, tmp_path):
    foam = foam_in_world(rng, sh_degree=1)
    write_official_ply(tmp_path / "official.ply", foam, 1)
    normalization = Normalization(centre=np.array([0.0, 0.0, 1.0]), scale=0.5)
    scene = read_radfoam_ply(tmp_path / "official.ply", world_normalization=normalization)
    assert scene.foam.field == "voronoi" and not scene.field_stated and scene.n_shell == 0
    assert np.allclose(scene.foam.points, (foam.points - [0, 0, 1]) * 0.5, atol=1e-6)
    # The DC term is only as good as the uint8 colour; the rest is exact.
    assert np.abs(scene.foam.sh[:, 0] - foam.sh[:, 0]).max() <= 1.01 / 255 / SH_C0
    assert np.array_equal(scene.foam.sh[:, 1:], foam.sh[:, 1:])
    sigma_run = np.logaddexp(0, scene.foam.density_raw.astype(np.float64))
    assert np.allclose(sigma_run, np.logaddexp(0, foam.density_raw.astype(np.float64)) / 0.5,
                       rtol=1e-5)  # fmt: skip


@pytest.fixture(scope="module")
def foam_run(tiny_scene, tmp_path_factory):
    """A run folder holding a random foam for the tiny scene, its mesh of its points."""
    run = tmp_path_factory.mktemp("foamrun") / "run"
    dataset = load_dataset(tiny_scene, "train")
    foam = foam_in_world(np.random.default_rng(5), n=400, sh_degree=1)
    config = tiny_config()
    save_foam_checkpoint(run / "checkpoint.h5", foam, config, dataset.normalization, 0, {})
    (run / "config.json").write_text(config.to_json())
    (run / "run.json").write_text(json.dumps({"data": str(tiny_scene)}))
    return run


def test_export_import_round_trip_renders_the_same(foam_run, tiny_scene, tmp_path, device):
    runner = CliRunner()
    ply = tmp_path / "scene.ply"
    result = runner.invoke(cli, ["export", str(foam_run), str(ply)])
    assert result.exit_code == 0, result.output
    assert "the official viewer shows the same points as its own (voronoi) field" in result.output
    imported = tmp_path / "imported"
    result = runner.invoke(
        cli, ["import-ply", str(ply), "--out", str(imported), "--data", str(tiny_scene)]
    )
    assert result.exit_code == 0, result.output
    assert "imported 400 points (tet field, SH degree 1)" in result.output
    original, _ = load_foam(foam_run / "checkpoint.h5")
    restored, meta = load_foam(imported / "checkpoint.h5")
    assert restored.field == "tet" and str(meta["imported_from"]) == str(ply.resolve())
    assert np.array_equal(restored.mesh.tets, original.mesh.tets)
    camera = load_dataset(tiny_scene, "test").cameras[0]
    a = rf.render(original, camera, device=device)
    b = rf.render(restored, camera, device=device)
    assert np.isfinite(a.rgb).all() and a.alpha.max() > 0.1
    assert np.abs(a.rgb - b.rgb).max() < 1e-5 and np.abs(a.alpha - b.alpha).max() < 1e-5
    # The imported run is a run: eval and a second export accept it; resuming it is refused.
    result = runner.invoke(cli, ["eval", str(imported), "--json", "--no-pictures"])
    assert result.exit_code == 0, result.output
    assert np.isfinite(json.loads(result.stdout)["psnr"])
    result = runner.invoke(cli, ["train", str(tiny_scene), "--out", str(imported), "--resume"])
    assert result.exit_code == 1 and "imported from" in result.output
    assert "not resumed" in result.output


def test_export_points_leaves_the_shell_out(tiny_scene, tmp_path):
    run = tmp_path / "run"
    config = tmp_path / "config.json"
    config.write_text(tiny_config(iterations=10, densify=False).to_json())
    args = ["train", str(tiny_scene), "--out", str(run), "--config", str(config), "--quiet"]
    assert CliRunner().invoke(cli, args).exit_code == 0
    foam, meta = load_foam(run / "checkpoint.h5")
    out = tmp_path / "points.ply"
    result = CliRunner().invoke(cli, ["export", str(run), str(out), "--format", "points"])
    assert result.exit_code == 0, result.output
    vertex = PlyData.read(str(out))["vertex"].data
    assert len(vertex) == foam.n_points - int(meta["n_shell"]) and int(meta["n_shell"]) > 0
    assert set(vertex.dtype.names) == {"x", "y", "z", "red", "green", "blue", "density"}
    result = CliRunner().invoke(cli, ["export", str(run), str(out), "--format", "points"])
    assert result.exit_code == 1 and "--overwrite" in result.output


def _write_vertex_only(path, dtype, n=10):
    vertex = np.zeros(n, dtype)
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(path))


@pytest.mark.parametrize(
    "make,message",
    [
        (lambda p: p.write_text("not a ply"), "not a readable PLY file"),
        (lambda p: _write_vertex_only(p, [("x", "f4"), ("y", "f4"), ("z", "f4")]),
         "not a radiant foam scene.ply (vertex lacks density)"),
        (lambda p: _write_vertex_only(
            p, [(n, "f4") for n in ("x", "y", "z", "density", "color_dc_0", "color_sh_0")]),
         "color_sh_* properties"),
    ],
)  # fmt: skip
def test_bad_ply_files_get_one_line(make, message, tiny_scene, tmp_path):
    bad = tmp_path / "bad.ply"
    make(bad)
    out = tmp_path / "run"
    result = CliRunner().invoke(
        cli, ["import-ply", str(bad), "--out", str(out), "--data", str(tiny_scene)]
    )
    assert result.exit_code == 1, result.output
    assert message in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_negative_densities_are_refused(rng, tmp_path):
    foam = foam_in_world(rng, n=50, sh_degree=0)
    write_official_ply(tmp_path / "scene.ply", foam, 0)
    ply = PlyData.read(str(tmp_path / "scene.ply"))
    ply["vertex"].data["density"][3] = -1.0
    ply.write(str(tmp_path / "negative.ply"))
    with pytest.raises(ValueError, match="negative densities"):
        read_radfoam_ply(tmp_path / "negative.ply")
