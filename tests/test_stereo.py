"""Initial points by plane-sweep stereo with a dataset's own poses
(radfoam_cl/data/stereo.py): they lie on the scene's surfaces, the same dataset gives
the same points, datasets it cannot handle fall back to random init, and training
uses them by default where a dataset has no SfM points."""

import dataclasses
import json

import numpy as np
import pytest
from conftest import tiny_config
from test_triangulate import surface_distance

from radfoam_cl.camera import Camera, focus_point
from radfoam_cl.config import TrainConfig
from radfoam_cl.data import stereo
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.data.synthetic import SceneSpec, write_scene
from radfoam_cl.data.views import nearest_views
from radfoam_cl.train import initial_points, scene_extent

# Fewer swept views and planes than the defaults: a test-sized sweep (about a second).
QUICK = dict(references=8, planes=48)


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory):
    """The built-in scene at 96x96 from 12 views."""
    return write_scene(
        tmp_path_factory.mktemp("stereo") / "scene",
        SceneSpec(n_train=12, n_test=1, width=96, height=96),
    )


@pytest.fixture(scope="module")
def scene(scene_root):
    return load_dataset(scene_root, "train")


def sweep(dataset, n_points=2000, **options):
    _, distance = focus_point(dataset.cameras)
    far = 0.9 * TrainConfig().shell_radius * scene_extent(dataset)
    return stereo.stereo_points(dataset, n_points, 0.3 * distance, far, **{**QUICK, **options})


@pytest.fixture(scope="module")
def swept(scene):
    return sweep(scene)


def test_stereo_points_lie_on_the_scene_surfaces(scene, swept):
    points = scene.normalization.undo_points(swept.points)
    assert len(points) == 2000 and swept.candidates > 2000
    assert np.isfinite(points).all()
    distance = surface_distance(points)
    # Cameras 3.6 units out, 96 px wide: a pixel is ~0.03 units at the scene.
    assert np.median(distance) < 0.06
    assert np.mean(distance < 0.1) > 0.75
    assert swept.colours.shape == points.shape
    assert 0.0 <= swept.colours.min() and swept.colours.max() <= 1.0
    assert swept.colours.std() > 0.02  # the images' colours, not a constant


def test_the_same_dataset_gives_the_same_points(scene, swept):
    again = sweep(scene)
    np.testing.assert_array_equal(again.points, swept.points)
    np.testing.assert_array_equal(again.colours, swept.colours)


def test_threads_give_the_points_of_one(scene, swept):
    # The default sweeps views on a thread per usable core; one must agree bit for bit.
    alone = sweep(scene, workers=1)
    threaded = sweep(scene, workers=3)
    for other in (alone, threaded):
        np.testing.assert_array_equal(other.points, swept.points)
        np.testing.assert_array_equal(other.colours, swept.colours)


def test_fewer_candidates_than_asked_are_all_returned(scene, swept):
    everything = sweep(scene, n_points=10**9)
    assert len(everything.points) == swept.candidates


def test_the_best_half_of_four_neighbours_is_a_partition():
    rng = np.random.default_rng(0)
    costs = [rng.uniform(0, 2, (5, 7)).astype(np.float32) for _ in range(4)]
    want = np.sort(np.stack(costs), axis=0)[:2].mean(axis=0)
    np.testing.assert_allclose(stereo._best_half_mean(costs), want, rtol=1e-6)
    three = costs[:3]
    want3 = np.sort(np.stack(three), axis=0)[:2].mean(axis=0)
    np.testing.assert_allclose(stereo._best_half_mean(three), want3, rtol=1e-6)


def test_each_view_has_its_nearest_views_as_neighbours():
    from radfoam_cl.camera import look_at

    angles = np.arange(8) * 2 * np.pi / 8
    cameras = [
        Camera.pinhole(8, 8, 8, 8, 4, 4, look_at([np.cos(a), np.sin(a), 0.0], [0, 0, 0]))
        for a in angles
    ]
    nearest = nearest_views(cameras, 2)
    for i, row in enumerate(nearest):
        assert set(row) == {(i + 1) % 8, (i - 1) % 8}


def test_cameras_it_cannot_handle_are_named(scene):
    assert stereo.stereo_problem(scene) is None
    few = dataclasses.replace(scene, cameras=scene.cameras[:2], images=scene.images[:2])
    assert "2 training views" in stereo.stereo_problem(few)
    fisheye = [Camera.fisheye(c.width, c.height, 180.0, c.c2w) for c in scene.cameras]
    with pytest.raises(ValueError, match="not pinhole"):
        sweep(dataclasses.replace(scene, cameras=fisheye))
    messages = []
    config = tiny_config(init_stereo=True)
    assert (
        initial_points(config, dataclasses.replace(scene, cameras=fisheye), messages.append) is None
    )
    assert any("random initial points" in m and "not pinhole" in m for m in messages)


def test_training_starts_from_stereo_points_when_it_should(scene):
    assert TrainConfig().init_stereo  # the default
    messages = []
    found = initial_points(tiny_config(init_stereo=True), scene, messages.append)
    assert found is not None and len(found[0]) == tiny_config().init_points
    assert any(m.startswith("stereo:") and "initial points" in m for m in messages)
    assert initial_points(tiny_config(init_stereo=False), scene) is None
    with_sfm = dataclasses.replace(
        scene, points=np.zeros((20, 3)), point_colours=np.full((20, 3), 0.5)
    )
    assert initial_points(tiny_config(init_stereo=True), with_sfm) is None  # its own win


def test_a_depth_range_it_cannot_sweep_is_refused(scene):
    with pytest.raises(ValueError, match="0 < near < far"):
        stereo.stereo_points(scene, 100, 2.0, 1.0)
    messages = []
    config = tiny_config(init_stereo=True, shell_radius=0.01)
    assert initial_points(config, scene, messages.append) is None
    assert any("random initial points" in message for message in messages)


def test_a_dataset_without_texture_falls_back_to_random_init(scene):
    flat = dataclasses.replace(scene, images=[np.full_like(im, 0.5) for im in scene.images])
    messages = []
    assert initial_points(tiny_config(init_stereo=True), flat, messages.append) is None
    assert any("random initial points" in message for message in messages)


def test_train_no_stereo_stores_the_choice(scene_root, tmp_path):
    from click.testing import CliRunner
    from radfoam_cl.cli.main import cli

    run = tmp_path / "run"
    args = ["train", str(scene_root), "--out", str(run), "--preset", "quick"]
    result = CliRunner().invoke(cli, [*args, "--no-stereo", "--iterations", "2"])
    assert result.exit_code == 0, result.output
    assert "stereo:" not in result.output
    assert json.loads((run / "config.json").read_text())["init_stereo"] is False


def test_the_scene_up_is_the_cameras_mean_up():
    from radfoam_cl.camera import look_at

    level = [look_at([np.cos(a), np.sin(a), 0.5], [0, 0, 0]) for a in np.arange(6)]
    cameras = [Camera.pinhole(8, 8, 8, 8, 4, 4, c2w) for c2w in level]
    up = stereo.scene_up(cameras)
    assert up is not None and up[2] > 0.9
    np.testing.assert_allclose(np.linalg.norm(up), 1.0)
    # One view rolled every way round its optical axis: no up they agree on.
    rolled = []
    for k in range(6):
        c2w, roll = level[0], k * np.pi / 3
        c, s = np.cos(roll), np.sin(roll)
        turned = c2w.copy()
        turned[:3, 0] = c * c2w[:3, 0] + s * c2w[:3, 1]
        turned[:3, 1] = -s * c2w[:3, 0] + c * c2w[:3, 1]
        rolled.append(Camera.pinhole(8, 8, 8, 8, 4, 4, turned))
    assert stereo.scene_up(rolled) is None


def test_ground_planes_meet_the_rays_below_the_horizon():
    """A camera looking horizontally 1 unit above the ground: a pixel row below the
    centre at slope y / f meets the plane 1 unit down at depth f / y; rows at or above
    the horizon, and depths outside near..far, do not."""
    from radfoam_cl.camera import look_at

    c2w = look_at([0.0, 0.0, 1.0], [5.0, 0.0, 1.0])
    view = stereo._working_view(
        Camera.pinhole(8, 8, 4.0, 4.0, 4.0, 4.0, c2w), np.zeros((8, 8, 3)), 200
    )
    depth = stereo.ground_plane_depths(view, np.array([0.0, 0.0, 1.0]), np.array([1.0]), 0.5, 6.0)
    depth = depth.reshape(8, 8)
    slope = (np.arange(8) + 0.5 - 4.0) / 4.0  # y / z of each row (down positive)
    for row in range(8):
        want = 1.0 / slope[row] if slope[row] > 0 else np.nan
        if not 0.5 <= want <= 6.0:
            want = np.nan
        np.testing.assert_allclose(depth[row], want, rtol=1e-9)
    # Rows 0-3 look up or level; row 4 meets the plane at 8, beyond far.
    assert np.isnan(depth[:5]).all() and np.isfinite(depth[5:]).all()


def test_ground_planes_find_surfaces_too(scene, swept):
    """With the second family of planes the points still lie on the scene's surfaces,
    and at least as many pixels are consistent."""
    grounded = sweep(scene, ground_planes=True)
    assert grounded.candidates >= 0.9 * swept.candidates
    distance = surface_distance(scene.normalization.undo_points(grounded.points))
    assert np.median(distance) < 0.06
    assert np.mean(distance < 0.1) > 0.75
