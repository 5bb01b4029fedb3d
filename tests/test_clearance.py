"""Free space in front of the training cameras (TrainConfig.camera_clearance): which
points the cameras' views along their graph clear, and the trainer keeping them
capped and frozen."""

import numpy as np
import pytest
from conftest import tiny_config

from radfoam_cl.camera import Camera, focus_point, look_at
from radfoam_cl.clearance import LONGEST_SEGMENT, CameraClearance, camera_graph, view_frusta
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.train import Trainer, density_cap


@pytest.fixture(scope="module")
def dataset(tiny_scene):
    return load_dataset(tiny_scene, "train")


def ring(n: int, radius: float = 1.0) -> np.ndarray:
    angle = np.arange(n) * 2 * np.pi / n
    return radius * np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], axis=1)


def ring_cameras(n: int = 12, fov_deg: float = 60.0) -> list:
    """n square pinhole cameras on the unit circle, looking at its centre."""
    size = 16
    f = 0.5 * size / np.tan(np.radians(fov_deg) / 2)
    return [
        Camera.pinhole(size, size, f, f, size / 2, size / 2, look_at(eye, (0.0, 0.0, 0.0)))
        for eye in ring(n)
    ]


def test_graph_points_cover_each_segment_to_a_near_camera():
    centres = ring(12)
    spacing = 0.05
    positions, ends = camera_graph(centres, spacing)
    step = np.linalg.norm(centres[1] - centres[0])
    # Every point of the chord between neighbours lies within spacing / 2 of one.
    along = centres[3] + np.linspace(0, 1, 101)[:, None] * (centres[4] - centres[3])
    gaps = np.linalg.norm(along[:, None] - positions[None], axis=2).min(axis=1)
    assert gaps.max() <= spacing / 2 + 1e-12
    # The cameras come first, each its own end; a segment's points lie between its ends.
    np.testing.assert_array_equal(positions[:12], centres)
    np.testing.assert_array_equal(ends[:12], np.repeat(np.arange(12)[:, None], 2, axis=1))
    a, b = centres[ends[12:, 0]], centres[ends[12:, 1]]
    offset = np.cross(positions[12:] - a, b - a)
    np.testing.assert_allclose(offset, 0.0, atol=1e-12)
    # Nothing across the ring: a long chord is not a segment of the graph.
    assert np.linalg.norm(positions, axis=1).min() > 1.0 - LONGEST_SEGMENT * step


def test_view_frusta_are_the_image_rectangle_or_a_cone():
    pinhole = ring_cameras(4, fov_deg=60.0)[0]
    panorama = Camera.equirect(32, 16, pinhole.c2w)
    rotations, bounds, cosines = view_frusta([pinhole, panorama])
    np.testing.assert_allclose(rotations[0] @ pinhole.c2w[:3, 2], [0, 0, 1], atol=1e-12)
    # Pixel centres of a 16-pixel-wide 60 degree image: 7.5 pixels of 8 from the axis.
    edge = np.tan(np.radians(30)) * 7.5 / 8
    np.testing.assert_allclose(bounds[0], [-edge, edge, -edge, edge], rtol=1e-9)
    np.testing.assert_allclose(cosines[0], np.cos(np.arctan(np.sqrt(2) * edge)), rtol=1e-9)
    assert np.isnan(bounds[1]).all() and cosines[1] < -0.99  # sees all around


def test_clearance_is_the_views_along_the_graph_and_a_ball():
    cameras = ring_cameras(48, fov_deg=60.0)
    centres = np.array([c.centre for c in cameras])
    depth = 0.1
    midpoint = 0.5 * (centres[0] + centres[1])
    inward = -midpoint / np.linalg.norm(midpoint)
    up = np.array([0.0, 0.0, 1.0])

    def toward(degrees_up):  # from camera 5, up from its axis by that angle
        angle = np.radians(degrees_up)
        return centres[5] + 0.5 * depth * (-centres[5] * np.cos(angle) + up * np.sin(angle))

    points = np.array([
        midpoint + 0.9 * depth * inward,  # in front of a camera between two: cleared
        midpoint + 1.3 * depth * inward,  # deeper than the depth
        midpoint - 0.5 * depth * inward,  # behind the cameras, beyond the ball
        midpoint - 0.2 * depth * inward,  # behind, within the ball
        centres[5] + 0.5 * depth * up,  # above a camera, out of its view
        toward(25.0),  # in its image
        toward(35.0),  # above its image (a cone of its corners would take it)
        np.zeros(3),  # the scene
    ])  # fmt: skip
    np.testing.assert_array_equal(
        CameraClearance(cameras, depth).mask(points),
        [True, False, False, True, False, True, False, False],
    )
    # A panorama sees all around: the whole ball of the depth is clear.
    panoramas = [Camera.equirect(32, 16, c.c2w) for c in cameras]
    np.testing.assert_array_equal(
        CameraClearance(panoramas, depth).mask(points),
        [True, False, True, True, True, True, True, False],
    )
    assert not CameraClearance(cameras, 0.0).mask(points).any()
    assert CameraClearance(cameras, depth).mask(np.zeros((0, 3))).shape == (0,)


def test_cleared_points_stay_capped_and_frozen(device, dataset):
    """With camera_clearance, the inner points in front of the cameras start capped (a cell of
    their spacing at most density_reset_alpha opaque) and keep that density through
    training steps and rebuilds, while the other points train."""
    config = tiny_config(
        iterations=20, densify=False, init_density=2.0, camera_clearance=0.3,
        rebuild_every=10, density_reset_alpha=0.1,
    )  # fmt: skip
    trainer = Trainer(config, dataset, device)
    state = trainer.state
    n_inner = state.foam.n_points - state.n_shell
    assert trainer.cleared_points > 0, "the case must clear something"

    def cleared_and_density():
        state.foam.download(device)
        inner = state.mesh_points[:n_inner].astype(np.float64)
        depth = 0.3 * focus_point(dataset.cameras)[1]
        near = np.nonzero(CameraClearance(dataset.cameras, depth).mask(inner))[0]
        return inner, near, state.foam.density_raw.copy()

    inner, near, start = cleared_and_density()
    assert len(near) == trainer.cleared_points
    cap = density_cap(inner, near, 0.1)
    np.testing.assert_allclose(start[near], np.minimum(2.0, cap), rtol=1e-6)
    for _ in range(9):
        trainer.step()
    _, near_now, after = cleared_and_density()
    np.testing.assert_array_equal(after[near], start[near])
    others = np.setdiff1d(np.arange(n_inner), near)
    assert (after[others] != start[others]).mean() > 0.5
    trainer.train(progress=False)  # on through a rebuild: the new mesh's zone is capped
    inner, near, final = cleared_and_density()
    assert (final[near] <= density_cap(inner, near, 0.1) + 1e-5).all()
    assert np.isfinite(final).all()
