"""Initial points triangulated from SIFT matches with a dataset's own poses
(radfoam_cl/data/triangulate.py): they lie on the scene's surfaces, the same dataset
gives the same points, and datasets it cannot handle fall back to random init."""

import dataclasses
import json

import numpy as np
import pytest
from conftest import tiny_config

from radfoam_cl.camera import Camera
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.data.synthetic import GROUND_RADIUS, SPHERES, SceneSpec, write_scene
from radfoam_cl.data.triangulate import neighbour_pairs, triangulate, triangulation_problem
from radfoam_cl.train import initial_points


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory):
    """The built-in scene at 160x160 from 16 views: enough texture for SIFT."""
    return write_scene(
        tmp_path_factory.mktemp("triangulate") / "scene",
        SceneSpec(n_train=16, n_test=1, width=160, height=160),
    )


@pytest.fixture(scope="module")
def scene(scene_root):
    return load_dataset(scene_root, "train")


# The built-in scene's value-noise textures are soft: SIFT's default contrast threshold
# finds a few dozen points in it, this one a few hundred.
PEAK_THRESHOLD = 0.001


@pytest.fixture(scope="module")
def triangulated(scene):
    return triangulate(scene, peak_threshold=PEAK_THRESHOLD)


def surface_distance(points: np.ndarray) -> np.ndarray:
    """Distance (scene units) from each point to the nearest surface of the built-in
    scene: its spheres and its ground disc at z = 0."""
    ground = np.where(
        np.linalg.norm(points[:, :2], axis=1) < GROUND_RADIUS, np.abs(points[:, 2]), np.inf
    )
    spheres = [
        np.abs(np.linalg.norm(points - np.asarray(centre), axis=1) - radius)
        for centre, radius, *_ in SPHERES
    ]
    return np.min([ground, *spheres], axis=0)


def test_triangulated_points_lie_on_the_scene_surfaces(scene, triangulated):
    points = scene.normalization.undo_points(triangulated.points)
    assert len(points) >= 100
    assert np.isfinite(points).all()
    distance = surface_distance(points)
    # The scene's cameras are 3.6 units out; SIFT keypoints are good to a pixel or so.
    assert np.median(distance) < 0.02
    assert np.mean(distance < 0.1) > 0.9
    assert triangulated.colours.shape == points.shape
    assert 0.0 <= triangulated.colours.min() and triangulated.colours.max() <= 1.0
    assert triangulated.colours.std() > 0.02  # the images' colours, not a constant


def test_the_same_dataset_gives_the_same_points(scene, triangulated):
    again = triangulate(scene, peak_threshold=PEAK_THRESHOLD)
    np.testing.assert_array_equal(again.points, triangulated.points)
    np.testing.assert_array_equal(again.colours, triangulated.colours)


def test_each_view_is_paired_with_its_nearest_views():
    from radfoam_cl.camera import look_at

    # Eight cameras on a circle looking at the centre: a view's nearest are its ring
    # neighbours.
    angles = np.arange(8) * 2 * np.pi / 8
    cameras = [
        Camera.pinhole(8, 8, 8, 8, 4, 4, look_at([np.cos(a), np.sin(a), 0.0], [0, 0, 0]))
        for a in angles
    ]
    pairs = neighbour_pairs(cameras, neighbours=2)
    assert pairs == sorted({(min(i, j), max(i, j)) for i in range(8) for j in ((i + 1) % 8,)})
    assert all(i < j for i, j in pairs)
    everything = neighbour_pairs(cameras, neighbours=100)
    assert everything == [(i, j) for i in range(8) for j in range(i + 1, 8)]


def test_cameras_it_cannot_handle_are_named(scene):
    assert triangulation_problem(scene) is None
    few = dataclasses.replace(scene, cameras=scene.cameras[:2], images=scene.images[:2])
    assert "2 training views" in triangulation_problem(few)
    fisheye = [Camera.fisheye(c.width, c.height, 180.0, c.c2w) for c in scene.cameras]
    problem = triangulation_problem(dataclasses.replace(scene, cameras=fisheye))
    assert "not pinhole" in problem
    with pytest.raises(ValueError, match="not pinhole"):
        triangulate(dataclasses.replace(scene, cameras=fisheye))


def test_training_starts_from_triangulated_points_only_when_it_should(scene):
    messages = []
    found = initial_points(tiny_config(init_triangulate=True), scene, messages.append)
    assert found is not None and len(found[0]) >= 10
    assert any("triangulated" in message for message in messages)
    assert initial_points(tiny_config(), scene) is None  # off by default
    with_sfm = dataclasses.replace(
        scene, points=np.zeros((20, 3)), point_colours=np.full((20, 3), 0.5)
    )
    assert initial_points(tiny_config(init_triangulate=True), with_sfm) is None  # its own win


def test_a_dataset_without_features_falls_back_to_random_init(scene):
    flat = dataclasses.replace(scene, images=[np.full_like(im, 0.5) for im in scene.images])
    messages = []
    assert initial_points(tiny_config(init_triangulate=True), flat, messages.append) is None
    assert any("random initial points" in message for message in messages)


def test_train_triangulate_says_what_it_found_and_stores_the_choice(scene_root, tmp_path):
    from click.testing import CliRunner
    from radfoam_cl.cli.main import cli

    run = tmp_path / "run"
    args = ["train", str(scene_root), "--out", str(run), "--preset", "quick"]
    result = CliRunner().invoke(cli, [*args, "--triangulate", "--iterations", "2"])
    assert result.exit_code == 0, result.output
    assert "triangulated" in result.output and "initial points" in result.output
    assert json.loads((run / "config.json").read_text())["init_triangulate"] is True
