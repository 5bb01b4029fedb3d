"""Free space in front of the training cameras (TrainConfig.camera_clearance): which
points the cameras' views along their graph clear, and the trainer keeping them
capped and frozen."""

import numpy as np
import pytest
from conftest import tiny_config

from radfoam_cl.camera import Camera, focus_point, look_at
from radfoam_cl.clearance import (
    LONGEST_SEGMENT,
    CameraClearance,
    StereoFreeSpace,
    camera_graph,
    view_frusta,
)
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.data.stereo import DepthView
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


def wall_view(centre_x: float, depth_of_wall: float = 5.0, size: int = 16) -> DepthView:
    """A 16x16 pinhole view at (centre_x, 0, 0) looking down +z (camera axes = world
    axes) at a wall z = depth_of_wall, every pixel's depth consistent, but for the left
    two columns (no consistent depth)."""
    depth = np.full((size, size), depth_of_wall)
    depth[:, :2] = np.nan
    return DepthView(8.0, 8.0, size / 2, size / 2, np.eye(3), np.array([centre_x, 0.0, 0.0]), depth)


def test_stereo_free_space_is_in_front_of_what_two_views_saw():
    """Points nearer than the wall both views saw, by more than the margin, are free;
    points at the wall, behind it, outside the views, where a view has no consistent
    depth or in front of one view only are not."""
    views = [wall_view(0.0), wall_view(-0.2)]
    step = 0.01  # margin 4 x 0.01 in inverse depth: free nearer than 1 / (0.2 + 0.04) = 4.17
    space = StereoFreeSpace(views, step)
    points = np.array(
        [
            [0.1, 0.0, 2.0],  # in front of the wall in both: free
            [0.1, 0.0, 4.0],  # nearer than 4.17: free
            [0.1, 0.0, 4.5],  # within the margin of the wall
            [0.1, 0.0, 5.0],  # on it
            [0.1, 0.0, 7.0],  # behind it
            [0.1, 0.0, -1.0],  # behind the cameras
            [30.0, 0.0, 2.0],  # outside both views
            [-1.0, 0.0, 1.2],  # in the first view's columns without depths, the second's with
            [0.1, 1.9, 2.0],  # at the edge of the frame: in view of both
        ]
    )
    np.testing.assert_array_equal(
        space.mask(points), [True, True, False, False, False, False, False, False, True]
    )
    one_vote = StereoFreeSpace(views, step, votes=1).mask(points)
    assert one_vote[7] and not one_vote[2]
    # A margin of 0.4 in inverse depth: free only nearer than 1.67, where one view sees.
    assert not StereoFreeSpace(views, step, planes=40.0).mask(points).any()
    assert StereoFreeSpace(views, step).mask(np.zeros((0, 3))).shape == (0,)


def test_stereo_free_space_keeps_the_silhouette_of_a_nearer_surface():
    """Beside a nearer surface's edge, the nearest depth within FREE_SPACE_RADIUS pixels
    is the one a point is compared with: a point just outside a near box's silhouette,
    in front of the far wall, is not carved through the wall behind it."""
    views = [wall_view(0.0), wall_view(0.0)]
    for view in views:
        view.depth[:, 10:] = 1.0  # a near box over the right six columns
    space = StereoFreeSpace(views, 0.01)
    # At depth 1.05 (behind the box's face by less than its pixel neighbourhood), one
    # pixel left of its edge (column 9: x / z in [0.125, 0.25)): kept.
    beside = np.array([[0.2 * 1.05, 0.0, 1.05]])
    assert not space.mask(beside).any()
    assert StereoFreeSpace(views, 0.01, radius=0).mask(beside).all()


def test_the_trainer_caps_the_stereo_free_space(device, dataset):
    """With stereo_free_space, the points the sweep saw through start capped (its one
    sweep also gives the stereo initial points), and a run without it caps none of them."""
    config = tiny_config(
        iterations=10, densify=False, init_density=2.0, camera_clearance=0.0,
        stereo_free_space=True, init_stereo=True, density_reset_alpha=0.1,
    )  # fmt: skip
    messages = []
    trainer = Trainer(config, dataset, device, tell=messages.append)
    assert sum(m.startswith("stereo: depth maps") for m in messages) == 1
    state = trainer.state
    n_inner = state.foam.n_points - state.n_shell
    inner = state.mesh_points[:n_inner].astype(np.float64)
    sweep = trainer.sweep
    carved = np.nonzero(StereoFreeSpace(sweep.depth_views, sweep.inverse_depth_step).mask(inner))[0]
    assert 0 < len(carved) == trainer.cleared_points < n_inner // 2
    state.foam.download(device)
    np.testing.assert_allclose(
        state.foam.density_raw[carved], np.minimum(2.0, density_cap(inner, carved, 0.1)), rtol=1e-6
    )
    plain_config = tiny_config(iterations=10, densify=False, camera_clearance=0.0)
    plain = Trainer(plain_config, dataset, device)
    assert plain.sweep is None and plain.cleared_points == 0
