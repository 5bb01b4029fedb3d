"""`radfoam ingest`: SfM on renders of the built-in scene recovers the cameras; bad
photo folders fail in one line and leave nothing behind."""

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import tiny_config
from radfoam_cl.cli.main import cli

from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.data.images import write_image
from radfoam_cl.data.ingest import IngestError, ingest
from radfoam_cl.evaluate import evaluate
from radfoam_cl.train import Trainer

N_VIEWS = 24
SIZE = 256
CAMERA_RADIUS = 3.6  # SceneSpec.radius: the scene's camera sphere


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    from radfoam_cl.data.synthetic import SceneSpec, write_scene

    return write_scene(
        tmp_path_factory.mktemp("sfm") / "scene",
        SceneSpec(n_train=N_VIEWS, n_test=1, width=SIZE, height=SIZE, radius=CAMERA_RADIUS),
    )


@pytest.fixture(scope="module")
def ingested(renders, tmp_path_factory):
    out = tmp_path_factory.mktemp("ingested") / "data"
    result = CliRunner().invoke(
        cli, ["ingest", str(renders / "train"), "--out", str(out), "--sift-threshold", "0.001"]
    )
    assert result.exit_code == 0, result.output
    return out, result.output


def similarity_align(source, target):
    """Umeyama: scale, rotation, translation taking source points onto target."""
    ms, mt = source.mean(axis=0), target.mean(axis=0)
    a, b = source - ms, target - mt
    u, s, vt = np.linalg.svd(b.T @ a / len(source))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt))
    rotation = u @ d @ vt
    scale = np.trace(np.diag(s) @ d) / a.var(axis=0).sum()
    return scale, rotation, mt - scale * rotation @ ms


def test_ingest_recovers_the_cameras(renders, ingested):
    import pycolmap

    out, output = ingested
    assert "registered" in output
    assert {"images", "sparse", "images_2", "images_4", "images_8"} <= {
        p.name for p in out.iterdir()
    }
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    frames = json.loads((renders / "transforms_train.json").read_text())["frames"]
    truth = {
        f["file_path"].split("/")[-1] + ".png": np.asarray(f["transform_matrix"])[:3, 3]
        for f in frames
    }
    names = [im.name for im in model.images.values() if im.has_pose]
    assert len(names) >= 0.9 * N_VIEWS, f"only {len(names)} of {N_VIEWS} registered"
    estimated = np.array([model.find_image_with_name(n).projection_center() for n in names])
    true = np.array([truth[n] for n in names])
    scale, rotation, shift = similarity_align(estimated, true)
    error = np.linalg.norm(scale * estimated @ rotation.T + shift - true, axis=1)
    assert error.max() < 0.02 * CAMERA_RADIUS, f"worst camera error {error.max():.4f}"


def test_training_on_the_ingested_dataset(device, ingested):
    out, _ = ingested
    data = load_dataset(out, "train", downsample=4)
    assert data.points is not None and len(data.points) > 100
    assert data.cameras[0].model == "simple_radial" and data.cameras[0].width == SIZE // 4
    # SfM-point initialization, distorted (ray-table) cameras and densification together;
    # PSNR of whole renders of four training views (single-crop PSNRs are too noisy).
    config = tiny_config(
        iterations=120,
        crop_size=32,
        init_points=1000,
        densify_from=20 / 120,
        densify_every=20 / 120,
        densify_until=40 / 120,
        target_points=2600,  # from ~900 SfM + 1000 random points
    )
    views = dataclasses.replace(
        data, cameras=data.cameras[:4], images=data.images[:4], image_names=data.image_names[:4]
    )
    trainer = Trainer(config, data, device)
    before = evaluate(trainer.state.foam, views, device)["psnr"]
    state = trainer.train(progress=False)
    after = evaluate(state.foam, views, device)["psnr"]
    assert np.isfinite(after) and after > before + 1.0, (before, after)
    assert sum(record["added"] for record in state.log) > 0


def test_bad_photo_folders(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(IngestError, match=r"empty: no photos"):
        ingest(empty, tmp_path / "out")
    with pytest.raises(IngestError, match=r"missing: no such folder"):
        ingest(tmp_path / "missing", tmp_path / "out")

    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    write_image(corrupt / "a.png", np.zeros((32, 32, 3)))
    (corrupt / "b.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    with pytest.raises(IngestError, match=r"b\.jpg: corrupt or not an image"):
        ingest(corrupt, tmp_path / "out")

    # Unrelated noise images: nothing matches, nothing registers, nothing is written.
    noise = tmp_path / "noise"
    noise.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        write_image(noise / f"{i}.png", rng.uniform(0, 1, (64, 64, 3)))
    result = CliRunner().invoke(cli, ["ingest", str(noise), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1
    assert "SfM registered no images" in result.output and "Traceback" not in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["corrupt", "empty", "noise"]

    existing = tmp_path / "noise"
    with pytest.raises(IngestError, match=r"noise: already exists"):
        ingest(corrupt, existing)


def test_too_few_registered_photos_fail_and_leave_nothing(tmp_path, monkeypatch):
    """A model of fewer than MIN_REGISTERED photos is no dataset: one line, no folder."""
    import radfoam_cl.data.ingest as ingest_module

    class TwoPhotoModel:
        def num_reg_images(self):
            return 2

    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(1)
    for i in range(4):
        write_image(photos / f"{i}.png", rng.uniform(0, 1, (64, 64, 3)))
    monkeypatch.setattr(ingest_module, "_map", lambda *args: {0: TwoPhotoModel()})
    result = CliRunner().invoke(cli, ["ingest", str(photos), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1
    assert "SfM registered only 2 of 4 photos" in result.output
    assert "Traceback" not in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]


def test_ingest_warns_when_many_photos_are_left_unposed(tmp_path, monkeypatch):
    from radfoam_cl.data.ingest import WARN_REGISTERED_SHARE, IngestResult

    def result(registered, photos=100):
        return IngestResult(tmp_path / "out", photos, registered, 500, {})

    assert result(100).registration_warning() is None
    assert result(int(WARN_REGISTERED_SHARE * 100)).registration_warning() is None
    warning = result(57).registration_warning()
    assert "posed only 57 of 100 photos" in warning and "43 are left out" in warning
    assert "--sift-threshold" in warning

    import radfoam_cl.cli.ingest as ingest_command

    monkeypatch.setattr(ingest_command, "run_ingest", lambda *args, **kwargs: result(57))
    (tmp_path / "photos").mkdir()
    output = CliRunner().invoke(
        cli, ["ingest", str(tmp_path / "photos"), "--out", str(tmp_path / "out"), "--quiet"]
    )
    assert output.exit_code == 0, output.output
    assert "registered 57 of 100 images" in output.output
    assert "warning: SfM posed only 57 of 100 photos" in output.output
