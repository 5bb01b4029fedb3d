"""COLMAP datasets: models written with pycolmap (binary and text, several camera
models) read back with rays that reproject onto their own pixels; downsampling, split,
SfM points; every bad-input case is one clear error naming the file."""

import numpy as np
import pytest

from radfoam_cl.data.colmap import load_colmap
from radfoam_cl.data.dataset import DatasetError, load_dataset
from radfoam_cl.data.images import write_image

WIDTH, HEIGHT = 40, 30
# (model, params) at WIDTH x HEIGHT; distortion strong enough to matter at the corners.
CAMERA_MODELS = [
    ("PINHOLE", [36.0, 38.0, 20.5, 14.5]),
    ("SIMPLE_RADIAL", [35.0, 20.0, 15.0, -0.15]),
    ("OPENCV", [36.0, 37.0, 19.5, 15.5, -0.1, 0.03, 0.002, -0.001]),
    ("OPENCV_FISHEYE", [30.0, 30.0, 20.0, 15.0, 0.05, -0.02, 0.0, 0.0]),
]


def look_at_cam_from_world(eye, target=(0.0, 0.0, 0.0)):
    import pycolmap

    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])  # rows: camera axes in the world
    return pycolmap.Rigid3d(np.concatenate([rotation, -rotation @ eye[:, None]], axis=1))


def write_colmap(root, models=CAMERA_MODELS, n_images=10, binary=True, rng=None):
    """A COLMAP dataset: one camera per model, cameras on a circle looking at the
    origin, random images, 50 SfM points."""
    import pycolmap

    rng = rng or np.random.default_rng(0)
    rec = pycolmap.Reconstruction()
    for camera_id, (model, params) in enumerate(models, start=1):
        camera = pycolmap.Camera.create_from_model_name(camera_id, model, 1.0, WIDTH, HEIGHT)
        camera.params = params
        rec.add_camera_with_trivial_rig(camera)
    (root / "images").mkdir(parents=True)
    for image_id in range(1, n_images + 1):
        angle = 2 * np.pi * image_id / n_images
        eye = np.array([4 * np.cos(angle), 4 * np.sin(angle), 1.0 + 0.1 * image_id])
        camera_id = 1 + (image_id - 1) % len(models)
        image = pycolmap.Image(
            name=f"img_{image_id:03d}.png", camera_id=camera_id, image_id=image_id
        )
        rec.add_image_with_trivial_frame(image, look_at_cam_from_world(eye))
        write_image(root / "images" / image.name, rng.uniform(0, 1, (HEIGHT, WIDTH, 3)))
    for _ in range(50):
        rec.add_point3D(
            rng.uniform(-1, 1, 3), pycolmap.Track(), rng.integers(0, 256, 3).astype(np.uint8)
        )
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    (rec.write_binary if binary else rec.write_text)(str(sparse))
    return rec


def reprojection_errors(dataset, rec):
    """Pixel error of points on our rays projected by pycolmap, per camera."""
    by_name = {image.name: image for image in rec.images.values()}
    errors = []
    for camera, name in zip(dataset.cameras, dataset.image_names, strict=True):
        origins, directions = camera.rays()
        world = dataset.normalization.undo_points(origins + 0.7 * directions)
        image = by_name[name]
        cam_points = world @ image.cam_from_world().matrix()[:, :3].T
        cam_points += image.cam_from_world().matrix()[:, 3]
        pixels = np.asarray(rec.cameras[image.camera_id].img_from_cam(cam_points))
        cols, rows = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
        expected = np.stack([cols.reshape(-1) + 0.5, rows.reshape(-1) + 0.5], axis=1)
        scale = rec.cameras[image.camera_id].width / camera.width
        errors.append(np.abs(pixels / scale - expected).max())
    return errors


@pytest.mark.parametrize("binary", [True, False], ids=["bin", "txt"])
def test_rays_reproject_onto_their_pixels(tmp_path, binary):
    rec = write_colmap(tmp_path, binary=binary)
    train = load_colmap(tmp_path, "train")
    test = load_colmap(tmp_path, "test", normalization=train.normalization)
    # Mip-NeRF 360 protocol: every 8th name in sorted order is a test image.
    assert test.image_names == ["img_001.png", "img_009.png"]
    assert len(train) == 8
    models = {camera.model for camera in train.cameras}
    assert models == {"pinhole", "simple_radial", "opencv", "opencv_fisheye"}
    assert max(reprojection_errors(train, rec)) < 2e-3
    assert max(reprojection_errors(test, rec)) < 2e-3
    assert train.points.shape == (50, 3) and (train.point_colours <= 1).all()
    # Camera centres are normalized into the unit sphere.
    centres = np.array([c.centre for c in train.cameras])
    assert np.linalg.norm(centres, axis=1).max() <= 1.0 + 1e-9


def test_downsample_builds_pyramid_and_rescales(tmp_path):
    rec = write_colmap(tmp_path, n_images=4)
    data = load_dataset(tmp_path, "train", downsample=2)
    assert (tmp_path / "images_2").is_dir()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no temporary folder"
    assert all(im.shape == (HEIGHT // 2, WIDTH // 2, 3) for im in data.images)
    assert max(reprojection_errors(data, rec)) < 2e-3
    first = load_colmap(tmp_path, "train")
    assert first.cameras[0].width == WIDTH


def test_test_list_overrides_the_split(tmp_path):
    write_colmap(tmp_path, n_images=6)
    (tmp_path / "test_list.txt").write_text("img_002.png\nimg_005.png\n")
    assert load_colmap(tmp_path, "test").image_names == ["img_002.png", "img_005.png"]
    (tmp_path / "test_list.txt").write_text("nope.png\n")
    with pytest.raises(DatasetError, match=r"test_list\.txt.*nope\.png"):
        load_colmap(tmp_path, "test")


def test_grey_16bit_and_rgba_images_load(tmp_path):
    import OpenImageIO as oiio

    write_colmap(tmp_path, models=CAMERA_MODELS[:1], n_images=3)
    images = tmp_path / "images"
    rgba = np.zeros((HEIGHT, WIDTH, 4), np.float32)
    rgba[..., 0] = 1.0
    rgba[..., 3] = 0.25
    write_image(images / "img_002.png", rgba)
    grey = np.linspace(0, 1, HEIGHT * WIDTH).reshape(HEIGHT, WIDTH, 1)
    out = oiio.ImageOutput.create(str(images / "img_003.png"))
    out.open(str(images / "img_003.png"), oiio.ImageSpec(WIDTH, HEIGHT, 1, oiio.UINT16))
    out.write_image((grey * 65535).astype(np.uint16))
    out.close()
    data = load_colmap(tmp_path, "train", background=(0.0, 0.0, 1.0))
    by_name = dict(zip(data.image_names, data.images, strict=True))
    np.testing.assert_allclose(by_name["img_002.png"][0, 0], [0.25, 0.0, 0.75], atol=2e-3)
    np.testing.assert_allclose(by_name["img_003.png"][..., 1], grey[..., 0], atol=1e-4)


def test_bad_inputs_are_one_clear_error(tmp_path):
    write_colmap(tmp_path / "a", n_images=3)
    (tmp_path / "a" / "images" / "img_002.png").unlink()
    with pytest.raises(DatasetError, match=r"img_002\.png: image referenced by the model"):
        load_colmap(tmp_path / "a", "train")

    write_colmap(tmp_path / "b", n_images=3)
    (tmp_path / "b" / "images" / "img_002.png").write_bytes(b"not a png at all")
    with pytest.raises(DatasetError, match=r"img_002\.png: corrupt or not an image"):
        load_colmap(tmp_path / "b", "train")

    write_colmap(tmp_path / "c", n_images=3)
    write_image(tmp_path / "c" / "images" / "img_003.png", np.zeros((10, 12, 3)))
    with pytest.raises(DatasetError, match=r"img_003\.png: image is 12x10 but COLMAP camera"):
        load_colmap(tmp_path / "c", "train")

    write_colmap(tmp_path / "d", n_images=3)
    for f in (tmp_path / "d" / "sparse" / "0").iterdir():
        f.write_bytes(b"\x00garbage")
    with pytest.raises(DatasetError, match=r"sparse/0: cannot read the COLMAP model"):
        load_colmap(tmp_path / "d", "train")

    (tmp_path / "e" / "sparse").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"sparse: no COLMAP model"):
        load_dataset(tmp_path / "e", "train")


def test_sfm_points_initialize_the_foam(tmp_path):
    from radfoam_cl.train import TrainConfig, initial_foam

    write_colmap(tmp_path, n_images=6)
    data = load_colmap(tmp_path, "train")
    config = TrainConfig(init_points=30, init_random_points=20, shell_points=100)
    foam = initial_foam(config, data, np.random.default_rng(0))
    assert foam.n_points == 30 + 20 + 100
    inner = foam.points[:50].astype(np.float64)
    distance = np.linalg.norm(inner[:, None] - data.points[None], axis=2)
    nearest = distance.argmin(axis=1)
    from_sfm = distance.min(axis=1) < 1e-2
    assert from_sfm.sum() == 30
    colour = 0.5 + 0.28209479 * foam.sh[:50, 0]
    error = np.abs(colour[from_sfm] - data.point_colours[nearest[from_sfm]])
    assert error.mean() < 0.05  # the colours, with the init's small SH noise


def test_train_command_reports_bad_colmap_data_in_one_line(tmp_path):
    from click.testing import CliRunner
    from radfoam_cl.cli.main import cli

    write_colmap(tmp_path / "data", n_images=3)
    (tmp_path / "data" / "images" / "img_003.png").unlink()
    run = tmp_path / "run"
    result = CliRunner().invoke(cli, ["train", str(tmp_path / "data"), "--out", str(run)])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert lines[-1].startswith("Error: ") and "img_003.png" in lines[-1]
    assert "Traceback" not in result.output and not run.exists()
