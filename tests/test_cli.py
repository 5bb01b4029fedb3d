"""The click commands, through CliRunner."""

from click.testing import CliRunner
from radfoam_cl.cli.main import cli


def test_help_lists_commands():
    result = CliRunner().invoke(cli, ["--help"])
    assert result.exit_code == 0
    for command in ("devices", "demo"):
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


def test_demo_rejects_bad_options():
    result = CliRunner().invoke(cli, ["demo", "--views", "0"])
    assert result.exit_code == 2 and "Invalid value" in result.output
