"""Render cameras beyond the pinhole: fisheye (equidistant, OpenCV), equirect
panorama, orthographic. Their rays are checked against the models' definitions, and
rf.render through each camera against tracing its camera.rays() directly."""

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import random_foam, tiny_config
from radfoam_cl.cli.main import cli

import radfoam_cl as rf
from radfoam_cl.camera import look_at, with_model
from radfoam_cl.data.images import read_image

C2W = look_at([0.2, -0.3, 0.1], [0.3, 1.0, 0.4])


def angle_to_axis(camera):
    _, d = camera.rays()
    return np.degrees(np.arccos(np.clip(d @ camera.c2w[:3, 2], -1, 1)))


def test_fisheye_angle_grows_linearly_to_half_the_fov_at_the_side_edges():
    camera = rf.Camera.fisheye(80, 60, 190.0, C2W)
    angles = angle_to_axis(camera).reshape(60, 80)
    # Row through the centre (pixel centres at +-0.5 px from it): 95 deg at the edges.
    edge = 95.0 * (40 - 0.5) / 40
    assert angles[29, 0] == pytest.approx(edge, abs=0.1) and angles[29, -1] == pytest.approx(
        edge, abs=0.1
    )
    r = np.hypot(np.arange(80) + 0.5 - 40, 29.5 - 30)
    assert np.allclose(angles[29], r * 95.0 / 40, atol=1e-6)
    assert camera.valid is None  # corners at ~118 deg: all within 180


def test_fisheye_beyond_180_degrees_leaves_corners_uncovered(device, rng):
    camera = rf.Camera.fisheye(40, 40, 360.0, C2W)
    assert camera.valid is not None and not camera.valid.reshape(40, 40)[0, 0]
    assert camera.valid.reshape(40, 40)[20, 20]
    out = rf.render(random_foam(rng), camera, background=(0.2, 0.4, 0.6), device=device)
    corner = out.rgb[0, 0]
    assert np.allclose(corner, [0.2, 0.4, 0.6]) and out.alpha[0, 0] == 0.0
    assert np.isfinite(out.rgb).all()


def test_opencv_fisheye_inverts_its_distortion():
    k = (0.05, -0.01, 0.002, 0.0)
    camera = rf.Camera.fisheye(64, 48, 200.0, C2W, model="opencv", distortion=k)
    theta = np.radians(angle_to_axis(camera))
    x, y = np.meshgrid(np.arange(64) + 0.5 - 32, np.arange(48) + 0.5 - 24)
    t2 = theta**2
    theta_d = theta * (1 + k[0] * t2 + k[1] * t2**2 + k[2] * t2**3 + k[3] * t2**4)
    assert np.allclose(camera.fx * theta_d, np.hypot(x, y).reshape(-1), atol=1e-6)
    plain = rf.Camera.fisheye(64, 48, 200.0, C2W, model="opencv")
    assert np.allclose(plain.ray_table, rf.Camera.fisheye(64, 48, 200.0, C2W).ray_table)


def test_equirect_axes():
    camera = rf.Camera.equirect(64, 32, np.eye(4))
    _, d = camera.rays()
    d = d.reshape(32, 64, 3)
    # Image centre: forward (+z); three quarters across: +x; top: -y; bottom: +y.
    assert np.allclose((d[15, 31] + d[16, 32]) / 2, [0, 0, 1], atol=0.05)
    assert np.allclose(d[15:17, 47:49].mean(axis=(0, 1)), [1, 0, 0], atol=0.05)
    assert d[0, :, 1].max() < -0.99 and d[-1, :, 1].min() > 0.99
    assert np.allclose(np.linalg.norm(d, axis=2), 1)


def test_orthographic_rays_are_parallel_and_span_the_extent():
    camera = rf.Camera.orthographic(40, 20, 4.0, 2.0, C2W)
    o, d = camera.rays()
    assert np.allclose(d, C2W[:3, 2])
    local = (o - C2W[:3, 3]) @ C2W[:3, :3]  # camera-frame origins
    assert np.allclose(local[:, 2], 0)
    assert local[:, 0].min() == pytest.approx(-2.0 + 0.05) and local[:, 0].max() == pytest.approx(
        2.0 - 0.05
    )
    assert local[:, 1].min() == pytest.approx(-1.0 + 0.05)
    with pytest.raises(ValueError, match="do not share an origin"):
        rf.trace_camera(random_foam(np.random.default_rng(0)), camera)


@pytest.mark.parametrize(
    "camera",
    [
        rf.Camera.fisheye(24, 16, 190.0, C2W),
        rf.Camera.fisheye(24, 16, 220.0, C2W, model="opencv", distortion=(0.02, 0, 0, 0)),
        rf.Camera.equirect(32, 16, C2W),
        rf.Camera.orthographic(24, 16, 1.5, 1.0, look_at([0, -3, 0.2], [0, 0, 0])),
    ],
    ids=["fisheye", "opencv-fisheye", "equirect", "orthographic"],
)
def test_render_traces_the_cameras_own_rays(camera, device, rng):
    foam = random_foam(rng, n_points=300)
    image = rf.render(foam, camera, device=device)
    direct = rf.render_rays(foam, *camera.rays(), device=device)
    assert image.rgb.shape == (camera.height, camera.width, 3)
    assert np.isfinite(image.rgb).all() and image.alpha.max() > 0.1
    assert np.abs(image.rgb.reshape(-1, 3) - direct.rgb).max() < 1e-5
    assert np.abs(image.depth.reshape(-1) - direct.depth).max() < 1e-4


def test_bad_camera_parameters_are_refused():
    with pytest.raises(ValueError, match="field of view"):
        rf.Camera.fisheye(8, 8, 400.0, C2W)
    with pytest.raises(ValueError, match="fisheye model"):
        rf.Camera.fisheye(8, 8, 90.0, C2W, model="kannala")
    with pytest.raises(ValueError, match="extent must be positive"):
        rf.Camera.orthographic(8, 8, 0.0, 1.0, C2W)
    with pytest.raises(ValueError, match="unknown camera model"):
        with_model(rf.Camera.equirect(8, 4, C2W), "spherical")


def test_render_command_with_each_camera(tiny_scene, tmp_path):
    run = tmp_path / "run"
    config = tmp_path / "config.json"
    config.write_text(tiny_config(iterations=10, densify=False).to_json())
    args = ["train", str(tiny_scene), "--out", str(run), "--config", str(config), "--quiet"]
    assert CliRunner().invoke(cli, args).exit_code == 0
    for model, extra, shape in [
        ("fisheye", ["--fov", "190"], (32, 32, 3)),
        ("equirect", [], (32, 64, 3)),
        ("orthographic", ["--size", "40", "20"], (20, 40, 3)),
    ]:
        out = tmp_path / model
        result = CliRunner().invoke(
            cli,
            ["render", str(run), "--orbit", "1", "--camera", model, *extra, "--out", str(out),
             "--depth", "--quiet"],
        )  # fmt: skip
        assert result.exit_code == 0, result.output
        assert read_image(out / "orbit_000.png").shape == shape
        depth = read_image(out / "orbit_000_depth.exr")
        assert np.isfinite(depth).all() and depth.max() > 0
    result = CliRunner().invoke(
        cli,
        ["render", str(run), "--orbit", "1", "--camera", "equirect", "--samples", "2", "--out",
         str(tmp_path / "x")],
    )  # fmt: skip
    assert result.exit_code == 2 and "--samples above 1 needs --camera pinhole" in result.output


@pytest.mark.parametrize(
    "camera",
    [
        rf.Camera.fisheye(64, 48, 190.0, C2W),
        rf.Camera.fisheye(64, 48, 250.0, C2W, model="opencv", distortion=(0.03, -0.004, 0, 0)),
        rf.Camera.equirect(64, 32, C2W),
        rf.Camera.pinhole(40, 30, 35.0, 36.0, 19.0, 16.0, C2W),
    ],
    ids=["fisheye", "opencv-fisheye", "equirect", "pinhole"],
)
def test_pixel_to_ray_to_pixel_round_trip(camera):
    _, d = camera.rays()
    d_cam = d @ camera.c2w[:3, :3]  # world -> camera frame
    cols, rows = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    pixels = np.stack([cols.reshape(-1), rows.reshape(-1)], axis=1)
    keep = np.ones(len(pixels), bool) if camera.valid is None else camera.valid
    if camera.model == "equirect":  # longitude wraps at the left and right edges
        keep &= (pixels[:, 0] > 1) & (pixels[:, 0] < camera.width - 1)
    error = np.abs(camera.project(d_cam[keep]) - pixels[keep]).max()
    assert error < 1e-3, error
