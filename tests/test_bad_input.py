"""The catalogue of bad input (issue 14): every case is one line naming the problem, a
non-zero exit status, no traceback, and the folder exactly as it was before.

Each CLI case gets its own copy of a tiny dataset (and, where it needs one, of a
trained run) under ``tmp_path``; the test snapshots every file there (path and content
hash) before and after the command."""

import hashlib
import json
import re
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import tiny_config
from radfoam_cl.cli.main import cli

import radfoam_cl as rf
from radfoam_cl.data.dataset import DatasetError, load_dataset


def snapshot(root):
    """{relative path: content hash or 'dir'} of everything under ``root``."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        out[rel] = "dir" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def trained(tiny_scene, tmp_path_factory):
    """A finished 10-iteration run of the tiny scene, to copy into each case."""
    root = tmp_path_factory.mktemp("trained")
    config = root / "config_in.json"
    config.write_text(tiny_config(iterations=10, densify=False).to_json())
    result = CliRunner().invoke(
        cli,
        ["train", str(tiny_scene), "--out", str(root / "run"), "--config", str(config), "--quiet"],
    )
    assert result.exit_code == 0, result.output
    return root / "run"


def _transforms(data):
    return json.loads((data / "transforms_train.json").read_text())


def _write_transforms(data, meta):
    (data / "transforms_train.json").write_text(json.dumps(meta))


def no_focal_length(data):
    meta = _transforms(data)
    del meta["camera_angle_x"]
    _write_transforms(data, meta)


def zero_pose(data):
    meta = _transforms(data)
    meta["frames"][3]["transform_matrix"] = np.zeros((4, 4)).tolist()
    _write_transforms(data, meta)


def scaled_pose(data):
    meta = _transforms(data)
    c2w = np.array(meta["frames"][2]["transform_matrix"])
    c2w[:3, :3] *= 2.0
    meta["frames"][2]["transform_matrix"] = c2w.tolist()
    _write_transforms(data, meta)


def mirrored_pose(data):
    meta = _transforms(data)
    c2w = np.array(meta["frames"][1]["transform_matrix"])
    c2w[:3, 0] *= -1.0
    meta["frames"][1]["transform_matrix"] = c2w.tolist()
    _write_transforms(data, meta)


def nan_pose(data):
    text = (data / "transforms_train.json").read_text()
    meta = json.loads(text)
    meta["frames"][0]["transform_matrix"][0][3] = float("nan")
    (data / "transforms_train.json").write_text(json.dumps(meta))  # json writes NaN


def no_frames(data):
    meta = _transforms(data)
    meta["frames"] = []
    _write_transforms(data, meta)


def invalid_json(data):
    (data / "transforms_train.json").write_text("{ not json")


def missing_image(data):
    next(iter(sorted((data / "train").glob("*.png")))).unlink()


def truncated_image(data):
    path = sorted((data / "train").glob("*.png"))[0]
    path.write_bytes(path.read_bytes()[:60])


def config_file(values):
    def make(data):
        (data.parent / "config.json").write_text(json.dumps(values))

    return make


def run_files_without_checkpoint(data):
    run = data.parent / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "log.jsonl").write_text("")


def copy_run(trained, data):
    shutil.copytree(trained, data.parent / "run")
    info = json.loads((data.parent / "run" / "run.json").read_text())
    info["data"] = str(data)
    (data.parent / "run" / "run.json").write_text(json.dumps(info))


def other_dataset(trained, data):
    copy_run(trained, data)
    shutil.copytree(data, data.parent / "other")
    meta = _transforms(data.parent / "other")
    meta["frames"] = meta["frames"][:-1]
    _write_transforms(data.parent / "other", meta)


def corrupt_checkpoint(trained, data):
    copy_run(trained, data)
    path = data.parent / "run" / "checkpoint.h5"
    path.write_bytes(path.read_bytes()[:1000])


def future_checkpoint(trained, data):
    import h5py

    copy_run(trained, data)
    with h5py.File(data.parent / "run" / "checkpoint.h5", "a") as f:
        f.attrs["radfoam_cl_format"] = 99


def one_photo(data):
    (data.parent / "photos").mkdir()
    shutil.copy(data / "test" / "r_0.png", data.parent / "photos")


def colmap_dataset(data):
    from test_colmap import write_colmap

    write_colmap(data.parent / "colmap", n_images=4)
    return data.parent / "colmap"


def colmap_missing_image(data):
    (colmap_dataset(data) / "images" / "img_002.png").unlink()


def colmap_unknown_camera_model(data):
    import pycolmap

    root = colmap_dataset(data)
    sparse = root / "sparse" / "0"
    pycolmap.Reconstruction(str(sparse)).write_text(str(sparse))
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        (sparse / name).unlink()
    text = (sparse / "cameras.txt").read_text()
    (sparse / "cameras.txt").write_text(text.replace("SIMPLE_RADIAL", "NO_SUCH_MODEL"))


def colmap_truncated_model(data):
    path = colmap_dataset(data) / "sparse" / "0" / "images.bin"
    path.write_bytes(path.read_bytes()[:50])


def colmap_without_model(data):
    (data.parent / "colmap" / "sparse").mkdir(parents=True)


TRAIN = ["train", "{data}", "--out", "{tmp}/run", "--quiet"]
WITH_CONFIG = TRAIN + ["--config", "{tmp}/config.json"]
RESUME = ["train", "{data}", "--out", "{tmp}/run", "--resume", "--quiet"]
COLMAP = ["train", "{tmp}/colmap", "--out", "{tmp}/run", "--quiet"]

# (id, setup of the dataset folder, setup needing the trained run, command, env,
#  exit status, message)
CASES = [
    ("missing-folder", None, None, ["train", "{tmp}/nope", "--out", "{tmp}/run"], {}, 1,
     "no such folder"),
    ("empty-folder", lambda d: (d.parent / "empty").mkdir(), None,
     ["train", "{tmp}/empty", "--out", "{tmp}/run"], {}, 1, "unknown dataset format"),
    ("invalid-json", invalid_json, None, TRAIN, {}, 1, "not a NeRF-synthetic transforms file"),
    ("zero-frames", no_frames, None, TRAIN, {}, 1, "no frames"),
    ("no-focal-length", no_focal_length, None, TRAIN, {}, 1,
     "no focal length: needs camera_angle_x, or fl_x"),
    ("zero-pose", zero_pose, None, TRAIN, {}, 1,
     "frame './train/r_3': rotation part is not orthonormal"),
    ("scaled-pose", scaled_pose, None, TRAIN, {}, 1, "rotation part is not orthonormal"),
    ("mirrored-pose", mirrored_pose, None, TRAIN, {}, 1, "rotation part is a reflection"),
    ("nan-pose", nan_pose, None, TRAIN, {}, 1, "non-finite entries"),
    ("missing-image", missing_image, None, TRAIN, {}, 1, "image listed in the transforms file"),
    ("truncated-image", truncated_image, None, TRAIN, {}, 1, "r_0.png"),
    ("config-type", config_file({"iterations": "ten"}), None, WITH_CONFIG, {}, 1,
     "iterations: expected an integer, got 'ten'"),
    ("config-float-for-int", config_file({"iterations": 10.5}), None, WITH_CONFIG, {}, 1,
     "iterations: expected an integer, got 10.5"),
    ("config-short-list", config_file({"lr_positions": [1e-4]}), None, WITH_CONFIG, {}, 1,
     "lr_positions: expected a list of 2 numbers"),
    ("config-bool-string", config_file({"densify": "no"}), None, WITH_CONFIG, {}, 1,
     "densify: expected true or false, got 'no'"),
    ("config-background", config_file({"background": [1, 1]}), None, WITH_CONFIG, {}, 1,
     "background: expected a list of 3 numbers"),
    ("config-checkpoint-every", config_file({"checkpoint_every": -1}), None, WITH_CONFIG, {},
     1, "checkpoint_every: must be >= 0"),
    ("config-warmup", config_file({"warmup": -5}), None, WITH_CONFIG, {}, 1,
     "warmup: must be >= 0"),
    ("config-ssim-weight", config_file({"ssim_weight": -1}), None, WITH_CONFIG, {}, 1,
     "ssim_weight: must be >= 0 and <= 1"),
    ("config-max-steps", config_file({"max_steps": 0}), None, WITH_CONFIG, {}, 1,
     "max_steps: must be >= 1"),
    ("config-unknown", config_file({"nope": 1}), None, WITH_CONFIG, {}, 1,
     "unknown config option(s): nope"),
    ("config-not-object", config_file([1, 2]), None, WITH_CONFIG, {}, 1,
     "config must be a JSON object"),
    ("bad-iterations", None, None, TRAIN + ["--iterations", "0"], {}, 2, "Invalid value"),
    ("downsample-3", None, None, TRAIN + ["--downsample", "3"], {}, 2, "Invalid value"),
    ("downsample-blender", None, None, TRAIN + ["--downsample", "2"], {}, 1,
     "COLMAP datasets only"),
    ("colmap-without-model", colmap_without_model, None,
     ["train", "{tmp}/colmap", "--out", "{tmp}/run"], {}, 1, "no COLMAP model"),
    ("colmap-missing-image", colmap_missing_image, None, COLMAP, {}, 1,
     "img_002.png: image referenced by the model is missing"),
    ("colmap-unknown-camera-model", colmap_unknown_camera_model, None, COLMAP, {}, 1,
     "cannot read the COLMAP model"),
    ("colmap-truncated-model", colmap_truncated_model, None, COLMAP, {}, 1,
     "cannot read the COLMAP model"),
    ("folder-without-checkpoint", run_files_without_checkpoint, None, TRAIN, {}, 1,
     "holds a run's files (config.json, log.jsonl) but no checkpoint"),
    ("train-over-run", None, copy_run, TRAIN, {}, 1, "already holds a run: use --resume"),
    ("resume-with-config", config_file({"iterations": 20}), copy_run,
     RESUME + ["--config", "{tmp}/config.json"], {}, 2,
     "--config cannot change a resumed run"),
    ("resume-with-seed-and-sh", None, copy_run, RESUME + ["--seed", "3", "--sh-degree", "0"],
     {}, 2, "--seed, --sh-degree cannot change a resumed run"),
    ("resume-finished", None, copy_run, RESUME, {}, 1,
     "already finished (10 of 10 iterations): give --iterations N with N > 10"),
    ("resume-fewer-iterations", None, copy_run, RESUME + ["--iterations", "5"], {}, 1,
     "is at iteration 10: --iterations 5 would not train"),
    ("resume-other-dataset", None, other_dataset,
     ["train", "{tmp}/other", "--out", "{tmp}/run", "--resume", "--iterations", "20"], {}, 1,
     "is not the dataset"),
    ("force-without-resume", None, None, TRAIN + ["--force"], {}, 2,
     "--force applies to --resume only"),
    ("resume-without-run", None, None, RESUME, {}, 1, "no checkpoint in this run"),
    ("eval-not-a-run", None, None, ["eval", "{tmp}"], {}, 1, "no checkpoint in this run"),
    ("eval-corrupt-checkpoint", None, corrupt_checkpoint, ["eval", "{tmp}/run"], {}, 1,
     "not an HDF5 file"),
    ("eval-future-checkpoint", None, future_checkpoint, ["eval", "{tmp}/run"], {}, 1,
     "unknown checkpoint format version 99"),
    ("render-over-ground-truth", None, copy_run,
     ["render", "{tmp}/run", "--split", "test", "--out", "{data}/test"], {}, 1,
     "r_0.png exists (and 1 more): pass --overwrite"),
    ("render-needs-source", None, copy_run, ["render", "{tmp}/run", "--out", "{tmp}/o"], {}, 2,
     "exactly one of --split or --orbit"),
    ("devices-bad-setting", None, None, ["devices"], {"RADFOAM_CL_DEVICE": "nosuchdevice"}, 1,
     "RADFOAM_CL_DEVICE=nosuchdevice matches none of the devices listed above"),
    ("train-bad-device", None, None, TRAIN, {"RADFOAM_CL_DEVICE": "nosuchdevice"}, 1,
     "matches no OpenCL device"),
    ("ingest-empty", lambda d: (d.parent / "photos").mkdir(), None,
     ["ingest", "{tmp}/photos", "--out", "{tmp}/new/d"], {}, 1, "no photos"),
    ("ingest-one-photo", one_photo, None,
     ["ingest", "{tmp}/photos", "--out", "{tmp}/new/d", "--quiet"], {}, 1,
     "SfM needs at least two"),
]  # fmt: skip


@pytest.mark.parametrize(
    "data_setup, run_setup, args, env, status, message",
    [case[1:] for case in CASES],
    ids=[case[0] for case in CASES],
)
def test_bad_input_is_one_line_and_leaves_nothing(
    data_setup, run_setup, args, env, status, message, tiny_scene, trained, tmp_path
):
    data = tmp_path / "data"
    shutil.copytree(tiny_scene, data)
    if data_setup:
        data_setup(data)
    if run_setup:
        run_setup(trained, data)
    before = snapshot(tmp_path)
    args = [a.format(data=data, tmp=tmp_path) for a in args]
    result = CliRunner().invoke(cli, args, env=env)
    assert result.exit_code == status, result.output
    assert message in result.output
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    error_lines = [line for line in result.output.splitlines() if line.startswith("Error")]
    assert len(error_lines) == 1, result.output
    assert snapshot(tmp_path) == before


def test_a_run_the_device_cannot_hold_fails_before_training(tiny_scene, tmp_path, monkeypatch):
    from radfoam_cl.device import Device

    monkeypatch.setattr(Device, "global_memory", property(lambda self: 2**20))
    result = CliRunner().invoke(cli, ["train", str(tiny_scene), "--out", str(tmp_path / "run")])
    assert result.exit_code == 1, result.output
    assert "needs about" in result.output and "GiB of device memory" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "run").exists()
    monkeypatch.setattr(Device, "global_memory", property(lambda self: 2**40))
    monkeypatch.setattr(Device, "max_allocation", property(lambda self: 2**10))
    result = CliRunner().invoke(cli, ["train", str(tiny_scene), "--out", str(tmp_path / "run")])
    assert result.exit_code == 1 and "allocates at most" in result.output


def test_intrinsics_as_instant_ngp_and_nerfstudio_write_them(tiny_scene, tmp_path):
    """fl_x / fl_y / cx / cy / w / h at the top level or per frame give the cameras
    that camera_angle_x gives."""
    reference = load_dataset(tiny_scene, "train")
    camera = reference.cameras[0]
    for per_frame in (False, True):
        data = tmp_path / f"ngp_{per_frame}"
        shutil.copytree(tiny_scene, data)
        meta = _transforms(data)
        del meta["camera_angle_x"]
        fields = {"fl_x": camera.fx, "fl_y": camera.fy, "cx": camera.cx, "cy": camera.cy,
                  "w": camera.width, "h": camera.height}  # fmt: skip
        if per_frame:
            for frame in meta["frames"]:
                frame.update(fields)
        else:
            meta.update(fields)
        _write_transforms(data, meta)
        loaded = load_dataset(data, "train")
        for a, b in zip(loaded.cameras, reference.cameras, strict=True):
            assert (a.fx, a.fy, a.cx, a.cy) == pytest.approx((b.fx, b.fy, b.cx, b.cy))
            np.testing.assert_allclose(a.c2w, b.c2w)
    meta["frames"][0]["w"] = 99
    _write_transforms(data, meta)
    with pytest.raises(DatasetError, match="image is 32x32 but the transforms say w=99"):
        load_dataset(data, "train")


def test_colmap_points_with_nan_are_dropped_and_counted(tmp_path):
    import pycolmap
    from test_colmap import write_colmap

    write_colmap(tmp_path, n_images=4)
    sparse = tmp_path / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(sparse))
    rec.add_point3D(np.array([np.nan, 0.0, 0.0]), pycolmap.Track(), np.zeros(3, np.uint8))
    rec.write_binary(str(sparse))
    data = load_dataset(tmp_path, "train")
    assert np.isfinite(data.points).all() and len(data.points) == 50
    assert data.notes == [f"{sparse}: dropped 1 of 51 points3D with non-finite coordinates"]


LIBRARY_CASES = [
    ("points-overflow", lambda p: rf.Foam(p * 1e39, *_values(p)), "coordinates must lie within"),
    ("points-huge", lambda p: rf.Foam(p * 1e15, *_values(p)),
     "reach 9.98e+14: coordinates must lie within +-1e+10"),
    ("points-tiny", lambda p: rf.Foam(p * 1e-20, *_values(p)), "a foam must be at least 1e-10"),
    ("points-nan", lambda p: rf.Foam(np.where(np.arange(len(p))[:, None] == 3, np.nan, p),
                                     *_values(p)), "1 point(s) have non-finite coordinates"),
    ("points-duplicate", lambda p: rf.Foam(np.vstack([p, p[:1]]), *_values(np.vstack([p, p[:1]]))),
     "1 duplicate point(s)"),
    ("points-coplanar", lambda p: rf.Foam(p * [1, 1, 0], *_values(p)), "coplanar"),
    ("points-too-few", lambda p: rf.Foam(p[:3], *_values(p[:3])), "at least 4 points"),
    ("rays-zero-direction", lambda p: rf.render_rays(
        rf.Foam(p, *_values(p)), np.zeros((2, 3)), np.array([[0, 0, 1.0], [0, 0, 0]])),
     "1 ray direction(s) have zero length"),
    ("rays-none", lambda p: rf.trace(rf.Foam(p, *_values(p)), np.zeros((0, 3)),
                                           np.zeros((0, 3))), "no rays to trace"),
    ("rays-far-origin", lambda p: rf.render_rays(rf.Foam(p, *_values(p)), [[1e12, 0, 0]],
                                                 [[1.0, 0, 0]]), "ray origins reach 1e+12"),
]  # fmt: skip


def _values(points):
    n = len(points)
    return np.zeros(n), np.zeros((n, 1, 3))


@pytest.mark.parametrize(
    "call, message", [c[1:] for c in LIBRARY_CASES], ids=[c[0] for c in LIBRARY_CASES]
)
def test_bad_library_input_is_a_clear_value_error(call, message, device):
    points = np.random.default_rng(5).uniform(-1, 1, (40, 3))
    with pytest.raises(ValueError, match=re.escape(message)):
        call(points)


@pytest.mark.parametrize("scale", [1e-9, 1e9])
def test_foams_at_the_edges_of_the_admitted_range_render_exactly(scale, device):
    """A foam scaled by s, with densities scaled by 1/s (same optical depths), gives the
    same image: the range check above does not reject what the kernels render right."""
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, (200, 3))
    raw = rng.normal(0, 1.5, 200)
    sh = rng.normal(0, 0.3, (200, 4, 3))
    origins = rng.normal(size=(128, 3))
    origins *= 3 / np.linalg.norm(origins, axis=1, keepdims=True)
    directions = rng.uniform(-0.6, 0.6, (128, 3)) - origins
    base = rf.render_rays(rf.Foam(points, raw, sh), origins, directions, device=device)
    sigma = np.logaddexp(0, raw) / scale
    raw_scaled = np.where(sigma > 20, sigma, np.log(np.expm1(np.minimum(sigma, 20))))
    out = rf.render_rays(
        rf.Foam(points * scale, raw_scaled, sh), origins * scale, directions, device=device
    )
    np.testing.assert_allclose(out.rgb, base.rgb, atol=2e-6)
    np.testing.assert_allclose(out.depth / scale, base.depth, rtol=1e-4, atol=1e-5)


def test_downsample_of_a_read_only_dataset_goes_to_our_cache(tmp_path, monkeypatch):
    from test_colmap import write_colmap

    from radfoam_cl.data import colmap

    write_colmap(tmp_path / "data", n_images=4)
    monkeypatch.setenv("RADFOAM_CL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(colmap, "_writable", lambda folder: False)  # tests run as root
    before = snapshot(tmp_path / "data")
    dataset = load_dataset(tmp_path / "data", "train", downsample=2)
    assert snapshot(tmp_path / "data") == before
    assert dataset.cameras[0].width == 20
    assert len(dataset.notes) == 1 and "is read-only: images_2 is in" in dataset.notes[0]
    assert list((tmp_path / "cache" / "radfoam_cl" / "downsampled").glob("data-*/images_2"))
