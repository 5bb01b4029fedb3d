"""Defaults that scale with the data: presets derived from the training pixels, schedules
as fractions of the run, initialization on what the cameras see, a shell beyond the
scene's extent, random training backgrounds for opaque data; and the validation suite's
dataset writers (benchmarks/scenes) read back by our loaders with the poses they wrote."""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_config

from radfoam_cl.camera import Camera, look_at
from radfoam_cl.data.dataset import Dataset, Normalization, load_dataset
from radfoam_cl.data.images import write_image
from radfoam_cl.presets import PRESETS, config_for_dataset, preset_values
from radfoam_cl.train import TrainConfig, Trainer, initial_foam, on_training_rays, scene_extent

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks" / "scenes"))
import render_scenes  # noqa: E402  (the suite's writers need no Mitsuba)


def orbit_dataset(n_views=12, size=40, radius=1.0, target=(0.0, 0.0, 0.0)) -> Dataset:
    cameras = []
    for i in range(n_views):
        angle = 2 * np.pi * i / n_views
        eye = radius * np.array([np.cos(angle), np.sin(angle), 0.3])
        cameras.append(
            Camera.pinhole(size, size, size, size, size / 2, size / 2, look_at(eye, target))
        )
    images = [np.full((size, size, 3), 0.5, np.float32) for _ in cameras]
    return Dataset(
        "orbit",
        Path("."),
        cameras,
        images,
        [f"{i}" for i in range(n_views)],
        Normalization(),
        (1.0, 1.0, 1.0),
    )


def test_presets_scale_with_training_pixels():
    small, large = orbit_dataset(n_views=10), orbit_dataset(n_views=40, size=80)
    for name in PRESETS:
        a, b = preset_values(small, name, 64), preset_values(large, name, 64)
        assert b["target_points"] >= a["target_points"] and b["iterations"] >= a["iterations"]
    # 40 views of 80x80 = 256,000 pixels: the default's 1 point per 100 pixels.
    assert preset_values(large, "default", 64)["target_points"] == 256_000 // 100
    quick, default, high = (preset_values(large, n, 64)["iterations"] for n in PRESETS)
    assert quick < default < high
    with pytest.raises(ValueError, match="unknown preset"):
        preset_values(large, "best", 64)


def test_config_overrides_win_over_the_preset():
    config = config_for_dataset(orbit_dataset(), "quick", {"iterations": 123, "seed": 4})
    assert config.iterations == 123 and config.seed == 4
    assert config.target_points == preset_values(orbit_dataset(), "quick", 64)["target_points"]


def test_densification_schedule_is_a_fraction_of_the_run():
    short = TrainConfig(iterations=1000, densify_from=0.1, densify_until=0.5, densify_every=0.1)
    long = dataclasses.replace(short, iterations=10_000)
    assert short.densify_steps() == [100, 200, 300, 400, 500]
    assert long.densify_steps() == [1000, 2000, 3000, 4000, 5000]
    with pytest.raises(ValueError, match=r"densify_until: must be > 0 and <= 1, got 1.5"):
        TrainConfig(densify_until=1.5)


def test_training_ray_points_lie_on_rays_between_near_and_far():
    dataset = orbit_dataset()
    rng = np.random.default_rng(0)
    points = on_training_rays(dataset.cameras, 2000, near=0.05, far_radius=3.0, rng=rng)
    assert np.linalg.norm(points, axis=1).max() <= 3.0 + 1e-9
    # Each point is in front of some camera, inside its field of view, beyond `near`.
    seen = np.zeros(len(points), bool)
    for camera in dataset.cameras:
        local = (points - camera.centre) @ camera.c2w[:3, :3]
        z = local[:, 2]
        u = camera.fx * local[:, 0] / np.maximum(z, 1e-9) + camera.cx
        v = camera.fy * local[:, 1] / np.maximum(z, 1e-9) + camera.cy
        inside = (z >= 0.05 - 1e-9) & (u >= 0) & (u <= camera.width) & (v >= 0)
        seen |= inside & (v <= camera.height)
    assert seen.all()
    # Log-uniform in distance: as many points in [0.05, 0.3] as in [0.3, 1.8].
    distance = np.min([np.linalg.norm(points - c.centre, axis=1) for c in dataset.cameras], 0)
    near, mid = np.mean(distance < 0.3), np.mean((distance >= 0.3) & (distance < 1.8))
    assert 0.3 < near / mid < 3.0


def test_shell_scales_with_what_the_cameras_look_at():
    """Forward-facing cameras (a small cluster looking far ahead) get a shell beyond
    their focus, not one at 4x their own tiny bounding radius."""
    orbit = orbit_dataset()
    forward_cams = [
        Camera.pinhole(40, 40, 40, 40, 20, 20, look_at([x, -1.0, 0.0], [0.0, 8.0, 0.0]))
        for x in np.linspace(-1, 1, 6)
    ]
    forward = dataclasses.replace(orbit, cameras=forward_cams, images=orbit.images[:6])
    assert scene_extent(orbit) == pytest.approx(1.0, abs=0.05)
    assert scene_extent(forward) > 8.0
    config = TrainConfig(init_points=500, shell_points=100)
    foam = initial_foam(config, forward, np.random.default_rng(0))
    shell = foam.points[-100:]
    assert np.linalg.norm(shell, axis=1).min() > 4 * 8.0
    assert np.linalg.norm(foam.points[:-100], axis=1).max() < np.linalg.norm(shell, axis=1).min()


def test_random_background_only_for_opaque_data(device, tiny_scene):
    """RGBA data is composited on the config's background, so it must be trained on
    that one; opaque data gets a random background each iteration (different runs)."""
    dataset = load_dataset(tiny_scene, "train")
    assert dataset.opaque  # the built-in scene's images have no alpha
    used = []

    class Recording(Trainer):
        def trace_window(self, camera, window, background=None):
            used.append(background)
            return super().trace_window(camera, window, background)

    Recording(tiny_config(iterations=3), dataset, device).train(progress=False)
    assert all(b is not None for b in used) and len({tuple(b) for b in used}) == 3
    used.clear()
    rgba = dataclasses.replace(dataset, opaque=False)
    Recording(tiny_config(iterations=3), rgba, device).train(progress=False)
    assert used == [None] * 3


def test_transparency_is_detected_when_loading(tmp_path):
    root = tmp_path / "rgba"
    (root / "images").mkdir(parents=True)
    frames = []
    for i in range(2):
        pixels = np.ones((8, 8, 4), np.float32)
        pixels[:2, :2, 3] = 0.0 if i else 1.0
        write_image(root / "images" / f"{i}.png", pixels)
        c2w = look_at([2.0, 0.0, 0.5 * i], [0, 0, 0]) @ np.diag([1.0, -1.0, -1.0, 1.0])
        frames.append({"file_path": f"./images/{i}", "transform_matrix": c2w.tolist()})
    meta = {"camera_angle_x": 0.8, "frames": frames}
    (root / "transforms_train.json").write_text(json.dumps(meta))
    assert not load_dataset(root, "train").opaque
    meta["frames"] = frames[:1]
    (root / "transforms_train.json").write_text(json.dumps(meta))
    assert load_dataset(root, "train").opaque


@pytest.mark.parametrize("layout", ["blender", "colmap"])
def test_suite_layouts_load_with_the_poses_they_were_written_with(tmp_path, layout):
    """The validation suite writes the same views in both layouts; both loaders must see
    the rays Mitsuba traced (OpenCV c2w, fx from the horizontal field of view)."""
    definition = render_scenes.SceneDef("t", "test", 24, 16, 50.0, 4, 2)
    rng = np.random.default_rng(1)
    poses = render_scenes.orbit_cap(6, 4.0, (10.0, 50.0), (0.0, 0.0, 0.5), rng)
    names = [f"r_{i:03d}.png" for i in range(6)]
    split_of = ["train", "test", "train", "train", "test", "train"]
    root = tmp_path / layout
    (root / "images").mkdir(parents=True)
    for name in names:
        write_image(root / "images" / name, rng.uniform(0, 1, (16, 24, 3)))
    if layout == "blender":
        render_scenes.write_blender(root, definition, names, poses, split_of)
    else:
        points = rng.uniform(-1, 1, (30, 3))
        render_scenes.write_colmap_text(
            root, definition, names, poses, split_of, points, rng.uniform(0, 1, (30, 3))
        )
    train = load_dataset(root, "train")
    test = load_dataset(root, "test", normalization=train.normalization)
    assert len(train) == 4 and len(test) == 2
    fx = 0.5 * 24 / np.tan(0.5 * np.radians(50.0))
    expected = [p for p, s in zip(poses, split_of, strict=True) if s == "train"]
    for camera, c2w in zip(train.cameras, expected, strict=True):
        assert camera.fx == pytest.approx(fx) and camera.cx == pytest.approx(12.0)
        np.testing.assert_allclose(camera.c2w[:3, :3], c2w[:3, :3], atol=1e-9)
        np.testing.assert_allclose(
            train.normalization.undo_points(camera.centre[None])[0], c2w[:3, 3], atol=1e-9
        )
    if layout == "colmap":
        loaded = train.normalization.undo_points(train.points)  # COLMAP keeps no order
        np.testing.assert_allclose(
            loaded[np.argsort(loaded[:, 0])], points[np.argsort(points[:, 0])], atol=1e-9
        )


def test_renamed_options_still_load():
    """Config files and checkpoints written before an option's rename keep loading."""
    from radfoam_cl.config import RENAMED_OPTIONS, TrainConfig

    config = TrainConfig.from_dict({"split_shell_tets": True})
    assert config.split_shell_cells is True
    assert set(RENAMED_OPTIONS.values()) <= set(TrainConfig.__dataclass_fields__)


def test_train_help_states_each_presets_epochs_and_pixels_per_point():
    from click.testing import CliRunner
    from radfoam_cl.cli.main import cli

    result = CliRunner().invoke(cli, ["train", "--help"])
    text = " ".join(result.output.split())
    for name, preset in PRESETS.items():
        assert f"{name} {preset.epochs:g}" in text, name
    quick, default, high = (f"{preset.pixels_per_point:g}" for preset in PRESETS.values())
    assert f"training pixels / {quick}, {default} or {high}" in text
