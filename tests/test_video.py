"""Video ingestion: frame choice (data/video.py) on videos the tests encode, and
`radfoam ingest VIDEO` through SfM on an orbit of the built-in scene."""

import numpy as np
import pytest
from click.testing import CliRunner
from radfoam_cl.cli.main import cli

from radfoam_cl.camera import look_at
from radfoam_cl.data.images import read_image
from radfoam_cl.data.video import VideoError, extract_frames, sharpness


def encode(path, frames, rate, codec="h264"):
    """Encode RGB uint8 frames [H, W, 3] as a video at ``rate`` frames per second:
    h264 at high quality (as a phone records; libx264 ships in PyAV's wheels, else
    MPEG-4 part 2 at a high bit rate), or ``ffv1`` (lossless)."""
    import av

    options = {}
    if codec == "h264":
        codec, options = ("libx264", {"crf": "12"})
        if "libx264" not in av.codecs_available:
            codec = "mpeg4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=rate)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p" if codec != "ffv1" else "yuv444p"
        stream.options = options
        if codec == "mpeg4":
            stream.bit_rate = 20_000_000
        for rgb in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def textured(seed, size=64):
    return np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)


def box_blur(rgb, passes=3):
    out = rgb.astype(np.float32)
    for _ in range(passes):
        out = (out + np.roll(out, 1, 0) + np.roll(out, -1, 0) + np.roll(out, 1, 1)
               + np.roll(out, -1, 1)) / 5  # fmt: skip
    return out.astype(np.uint8)


def test_sharpness_prefers_the_sharp_image():
    image = textured(0)[..., 0]
    assert sharpness(image) > 5 * sharpness(box_blur(image[..., None])[..., 0])


def test_the_sharpest_frame_of_each_stretch_is_kept(tmp_path):
    """30 frames at 10 fps, kept at 2 per second: six stretches of five frames, each
    with one sharp frame (at a different place in each stretch) among blurred ones."""
    sharp_at = [2, 0, 4, 1, 3, 2]
    frames, originals = [], []
    for stretch, k in enumerate(sharp_at):
        sharp = textured(stretch)
        originals.append(sharp)
        frames += [sharp if i == k else box_blur(sharp) for i in range(5)]
    video = encode(tmp_path / "clip.mkv", frames, 10, codec="ffv1")  # lossless
    out = tmp_path / "frames"
    out.mkdir()
    names = extract_frames(video, out, fps=2)
    assert names == [f"frame_{i:05d}.png" for i in range(6)]
    for name, original in zip(names, originals, strict=True):
        kept = np.round(read_image(out / name) * 255)
        assert np.abs(kept - original).max() <= 2, name  # the sharp one, not a blurred one


def test_frames_are_spread_over_the_whole_video(tmp_path):
    frames = [np.full((32, 32, 3), 8 * i, np.uint8) for i in range(24)]
    video = encode(tmp_path / "ramp.mp4", frames, 12)
    out = tmp_path / "frames"
    out.mkdir()
    names = extract_frames(video, out, frames=4)
    assert len(names) == 4
    levels = [read_image(out / n).mean() * 255 / 8 for n in names]
    # One frame from each quarter of the video, in order.
    assert all(6 * q - 1 <= level <= 6 * q + 6 for q, level in enumerate(levels)), levels


def test_bad_videos_get_one_line(tmp_path):
    fake = tmp_path / "fake.mp4"
    fake.write_bytes(b"not a video at all")
    with pytest.raises(VideoError, match="not a video"):
        extract_frames(fake, tmp_path, fps=1)
    one = encode(tmp_path / "one.mp4", [textured(0)], 10)
    with pytest.raises(VideoError, match="SfM needs at least two"):
        extract_frames(one, tmp_path, fps=1)
    with pytest.raises(VideoError, match="not both"):
        extract_frames(one, tmp_path, fps=1, frames=3)
    result = CliRunner().invoke(cli, ["ingest", str(fake), "--out", str(tmp_path / "data")])
    assert result.exit_code == 1 and "not a video" in result.output
    assert not (tmp_path / "data").exists()
    assert not list(tmp_path.glob(".data.ingest.*"))
    photos = tmp_path / "photos"
    photos.mkdir()
    result = CliRunner().invoke(
        cli, ["ingest", str(photos), "--out", str(tmp_path / "d2"), "--fps", "2"]
    )
    assert result.exit_code == 1 and "apply to a video file" in result.output


def test_ingest_an_orbit_video_of_the_built_in_scene(tmp_path):
    """An orbit of the built-in scene, rendered and encoded here, becomes a dataset
    whose frames SfM registers."""
    import pycolmap

    from radfoam_cl.data.synthetic import SceneSpec, render_view

    spec = SceneSpec(width=ORBIT_SIZE, height=ORBIT_SIZE)
    frames, elevation = [], np.radians(30.0)
    for azimuth in np.linspace(0, 2 * np.pi, ORBIT_FRAMES, endpoint=False):
        ring = np.cos(elevation) * np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        eye = spec.radius * (ring + [0.0, 0.0, np.sin(elevation)])
        rgb = render_view(spec, look_at(eye, [0.0, 0.0, 0.35]))[..., :3]
        frames.append(np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    video = encode(tmp_path / "orbit.mp4", frames, 12)
    out = tmp_path / "data"
    args = ["ingest", str(video), "--out", str(out), "--frames", str(ORBIT_KEPT)]
    result = CliRunner().invoke(cli, [*args, "--sift-threshold", "0.001"])
    assert result.exit_code == 0, result.output
    assert f"kept {ORBIT_KEPT} frames" in result.output and "(sequential)" in result.output
    assert sorted(p.name for p in (out / "images").iterdir())[0] == "frame_00000.png"
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert model.num_reg_images() >= ORBIT_KEPT - 2, result.output


# 256 px and 7.5 degrees between frames (11 between kept ones): SfM on this scene loses
# frames from about 15 degrees apart or at lower resolution.
ORBIT_SIZE, ORBIT_FRAMES, ORBIT_KEPT = 256, 48, 32
