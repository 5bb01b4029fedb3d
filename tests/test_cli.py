"""The click commands, through CliRunner."""

import numpy as np
from click.testing import CliRunner
from radfoam_cl.cli.main import cli

from radfoam_cl.data.images import read_image


def test_help_lists_commands():
    result = CliRunner().invoke(cli, ["--help"])
    assert result.exit_code == 0
    for command in ("devices", "demo", "view", "export", "import-ply"):
        assert command in result.output
    assert "RADFOAM_CL_DEVICE" in result.output


def test_devices_marks_the_choice():
    result = CliRunner().invoke(cli, ["devices"])
    assert result.exit_code == 0, result.output
    assert result.output.count("*") >= 2 and "chosen" in result.output


def test_bad_device_spec_is_one_line_error():
    result = CliRunner().invoke(cli, ["devices"], env={"RADFOAM_CL_DEVICE": "no-such-device"})
    assert result.exit_code == 1
    assert "Error: RADFOAM_CL_DEVICE=no-such-device" in result.output
    assert "Traceback" not in result.output


def test_demo_runs_the_whole_pipeline(tmp_path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(
        cli,
        [
            "demo",
            "--out",
            str(out),
            "--iterations",
            "20",
            "--size",
            "16",
            "--views",
            "6",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "test PSNR" in result.output
    assert (out / "run" / "checkpoint.h5").is_file()
    assert sorted(p.name for p in (out / "orbit").iterdir())[:2] == [
        "orbit_000.png",
        "orbit_001.png",
    ]
    assert len(list((out / "orbit").iterdir())) == 8
    # What a ray tracer adds: inserted mirror and glass spheres, and a panorama.
    assert len(list((out / "mirror").glob("orbit_*.png"))) == 8
    # (after 20 iterations the foam is a fog around the spheres: they show faintly)
    difference = max(
        np.abs(read_image(out / "mirror" / n) - read_image(out / "orbit" / n)).max()
        for n in (f"orbit_{i:03d}.png" for i in range(8))
    )
    assert difference > 3 / 255  # more than 8-bit rounding
    assert read_image(out / "panorama" / "orbit_000.png").shape == (32, 64, 3)


def test_demo_rejects_bad_options():
    result = CliRunner().invoke(cli, ["demo", "--views", "0"])
    assert result.exit_code == 2 and "Invalid value" in result.output
