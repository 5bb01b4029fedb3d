"""NeRF-synthetic loading (frames, intrinsics, RGBA compositing) and the built-in scene."""

import json

import numpy as np
import pytest

from radfoam_cl.camera import GL_TO_CV
from radfoam_cl.data.blender import load_blender
from radfoam_cl.data.dataset import DatasetError
from radfoam_cl.data.images import read_image, write_image
from radfoam_cl.data.synthetic import SceneSpec, render_view, write_scene


def write_blender(root, images, angle=0.8):
    root.mkdir(parents=True, exist_ok=True)
    frames = []
    for i, image in enumerate(images):
        write_image(root / f"r_{i}.png", image)
        c2w = np.eye(4)
        c2w[:3, 3] = [0.0, -4.0 + i, 0.5]
        frames.append({"file_path": f"./r_{i}", "transform_matrix": c2w.tolist()})
    for split in ("train", "test"):
        (root / f"transforms_{split}.json").write_text(
            json.dumps({"camera_angle_x": angle, "frames": frames})
        )


def test_rgba_is_composited_on_the_background(tmp_path):
    rgba = np.zeros((4, 6, 4))
    rgba[..., 0] = 1.0
    rgba[:, :3, 3] = 1.0  # left half opaque red, right half transparent
    write_blender(tmp_path / "d", [rgba, rgba])
    data = load_blender(tmp_path / "d", "train", background=(0.0, 0.0, 1.0))
    image = data.images[0]
    np.testing.assert_allclose(image[:, :3], np.broadcast_to([1, 0, 0], (4, 3, 3)), atol=1e-6)
    np.testing.assert_allclose(image[:, 3:], np.broadcast_to([0, 0, 1], (4, 3, 3)), atol=1e-6)
    camera = data.cameras[0]
    assert camera.fx == pytest.approx(0.5 * 6 / np.tan(0.4)) and camera.cx == 3.0
    # OpenGL -> OpenCV: the camera looks along -z of the GL matrix (world -z here).
    np.testing.assert_allclose(camera.c2w[:3, 2], [0, 0, -1])
    assert (GL_TO_CV == np.diag([1, -1, -1, 1])).all()


def test_grey_images_become_rgb(tmp_path):
    grey = np.linspace(0, 1, 20).reshape(4, 5, 1)
    write_blender(tmp_path / "g", [grey])
    image = load_blender(tmp_path / "g", "train").images[0]
    assert image.shape == (4, 5, 3)
    np.testing.assert_allclose(image[..., 0], image[..., 2])


def test_missing_and_corrupt_images_name_the_file(tmp_path):
    write_blender(tmp_path / "m", [np.zeros((4, 4, 3))] * 2)
    (tmp_path / "m" / "r_1.png").unlink()
    with pytest.raises(DatasetError, match=r"r_1: image listed .* is missing"):
        load_blender(tmp_path / "m", "train")
    (tmp_path / "m" / "r_1.png").write_text("not an image")
    with pytest.raises(DatasetError, match="r_1.png"):
        load_blender(tmp_path / "m", "train")
    (tmp_path / "m" / "transforms_train.json").write_text("{}")
    with pytest.raises(DatasetError, match="not a NeRF-synthetic transforms file"):
        load_blender(tmp_path / "m", "train")


def test_builtin_scene_layout_and_determinism(tmp_path):
    spec = SceneSpec(n_train=3, n_test=1, width=24, height=16)
    root = write_scene(tmp_path / "s", spec)
    meta = json.loads((root / "transforms_train.json").read_text())
    assert len(meta["frames"]) == 3
    image = read_image(root / "train" / "r_0.png")
    assert image.shape == (16, 24, 3)
    c2w = np.asarray(meta["frames"][0]["transform_matrix"]) @ GL_TO_CV
    np.testing.assert_allclose(render_view(spec, c2w), image, atol=1 / 255 + 1e-6)
    assert image.std() > 0.05, "the scene must be textured"
    with pytest.raises(FileExistsError):
        write_scene(root, spec)
