"""train / eval / render through CliRunner, and the one-line errors users see."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import tiny_config
from radfoam_cl.cli.main import cli

from radfoam_cl.data.images import read_image


@pytest.fixture(scope="module")
def trained_run(tiny_scene, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "run"
    config = tmp_path_factory.mktemp("cfg") / "config.json"
    config.write_text(tiny_config(iterations=20, densify=False).to_json())
    result = CliRunner().invoke(
        cli, ["train", str(tiny_scene), "--out", str(run), "--config", str(config), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    assert "training PSNR" in result.output
    assert f"curves: {run / 'curves.png'}" in result.output
    return run


def test_train_writes_the_run(trained_run):
    assert (trained_run / "checkpoint.h5").is_file()
    saved = json.loads((trained_run / "config.json").read_text())
    assert saved["iterations"] == 20 and saved["init_points"] == 1500
    log = [json.loads(line) for line in (trained_run / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log] == [10, 20]
    curves = read_image(trained_run / "curves.png")
    assert curves.shape[1] > curves.shape[0] > 100 and curves.std() > 0.01


def test_train_refuses_to_overwrite_and_resume_extends(trained_run, tiny_scene):
    runner = CliRunner()
    result = runner.invoke(cli, ["train", str(tiny_scene), "--out", str(trained_run)])
    assert result.exit_code == 1 and "--resume" in result.output
    result = runner.invoke(
        cli,
        [
            "train",
            str(tiny_scene),
            "--out",
            str(trained_run),
            "--resume",
            "--iterations",
            "30",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "iteration 30/30" in result.output


def test_train_preset_sets_the_budget_from_the_data(tiny_scene, tmp_path):
    """Without --config, --preset derives iterations and points from the training
    pixels; an option given on the command line still wins."""
    from radfoam_cl.data.dataset import load_dataset
    from radfoam_cl.presets import preset_values

    run = tmp_path / "run"
    args = ["train", str(tiny_scene), "--out", str(run), "--preset", "quick"]
    result = CliRunner().invoke(cli, [*args, "--iterations", "3", "--quiet"])
    assert result.exit_code == 0, result.output
    saved = json.loads((run / "config.json").read_text())
    expected = preset_values(load_dataset(tiny_scene, "train"), "quick", saved["crop_size"])
    assert saved["iterations"] == 3
    assert saved["target_points"] == expected["target_points"]
    assert saved["init_points"] == expected["init_points"]
    result = CliRunner().invoke(cli, [*args[:-1], "best"])
    assert result.exit_code == 2 and "best" in result.output


def test_train_field_voronoi_then_eval_and_render_follow_it(tiny_scene, tmp_path):
    run = tmp_path / "run"
    args = ["train", str(tiny_scene), "--out", str(run), "--preset", "quick", "--field"]
    result = CliRunner().invoke(cli, [*args, "voronoi", "--iterations", "20", "--quiet"])
    assert result.exit_code == 0, result.output
    assert json.loads((run / "config.json").read_text())["field"] == "voronoi"
    result = CliRunner().invoke(cli, ["eval", str(run), "--json"])
    assert result.exit_code == 0, result.output
    assert np.isfinite(json.loads(result.stdout)["psnr"])
    result = CliRunner().invoke(cli, [*args, "cubes"])
    assert result.exit_code == 2 and "cubes" in result.output


def test_eval_json(trained_run):
    result = CliRunner().invoke(cli, ["eval", str(trained_run), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert set(report) >= {"psnr", "ssim", "ssim_skimage", "fps", "n_images", "device", "per_image"}
    assert report["n_images"] == 2 and len(report["per_image"]) == 2
    assert np.isfinite(report["psnr"]) and 0 < report["ssim"] <= 1
    assert 0 <= report["alpha_mean"] <= 1 and 0 <= report["alpha_below_099"] <= 1
    assert report["lpips_note"] is None and np.isfinite(report["lpips"]) and report["lpips"] > 0
    assert all(np.isfinite(image["lpips"]) for image in report["per_image"])
    # Ground truth | render | error map, 4 px apart, per test image.
    assert report["pictures"] == str(trained_run / "eval" / "test")
    names = sorted(p.name for p in (trained_run / "eval" / "test").iterdir())
    assert names == ["r_0.png", "r_1.png"]
    picture = read_image(trained_run / "eval" / "test" / "r_0.png")
    assert picture.shape == (32, 3 * 32 + 8, 3)
    from radfoam_cl.data.dataset import load_dataset

    truth = load_dataset(tiny_scene_path(trained_run), "test").images[0]
    assert np.abs(picture[:, :32] - truth).max() <= 1 / 255 + 1e-6
    assert report["curves"] == str(trained_run / "curves.png")


def tiny_scene_path(run):
    return json.loads((run / "run.json").read_text())["data"]


def test_eval_without_pictures_or_lpips_weights(trained_run, monkeypatch, tmp_path):
    from radfoam_cl import perceptual

    monkeypatch.setenv(perceptual.WEIGHTS_ENV, str(tmp_path / "missing.ckpt"))
    perceptual.load_weights.cache_clear()
    try:
        args = ["eval", str(trained_run), "--split", "train", "--no-pictures"]
        result = CliRunner().invoke(cli, args)
        assert result.exit_code == 0, result.output
        assert "LPIPS not computed: cannot read the LPIPS weights" in result.output
        report = json.loads(CliRunner().invoke(cli, [*args, "--json"]).stdout)
        assert report["lpips"] is None and "missing.ckpt" in report["lpips_note"]
        assert report["pictures"] is None
        assert not (trained_run / "eval" / "train").exists()
    finally:
        monkeypatch.delenv(perceptual.WEIGHTS_ENV)
        perceptual.load_weights.cache_clear()


def test_eval_and_render_with_several_rays_per_pixel(trained_run, tmp_path):
    runner = CliRunner()
    one = json.loads(runner.invoke(cli, ["eval", str(trained_run), "--json"]).stdout)
    result = runner.invoke(cli, ["eval", str(trained_run), "--json", "--samples", "2"])
    assert result.exit_code == 0, result.output
    four = json.loads(result.stdout)
    assert four["samples"] == 2 and np.isfinite(four["psnr"]) and four["psnr"] != one["psnr"]
    out = tmp_path / "aa"
    result = runner.invoke(
        cli, ["render", str(trained_run), "--orbit", "2", "--out", str(out), "--samples", "2"]
    )
    assert result.exit_code == 0, result.output
    assert read_image(out / "orbit_000.png").shape == (32, 32, 3)


def test_eval_text(trained_run):
    result = CliRunner().invoke(cli, ["eval", str(trained_run), "--split", "train"])
    assert result.exit_code == 0, result.output
    assert "mean over 8 train images" in result.output and "FPS" in result.output
    assert "LPIPS" in result.output
    assert f"pictures (ground truth | render | error) in {trained_run / 'eval' / 'train'}/" in (
        result.output
    )
    assert len(list((trained_run / "eval" / "train").glob("*.png"))) == 8


def test_render_split_with_depth_and_orbit(trained_run, tmp_path):
    runner = CliRunner()
    result = runner.invoke(
        cli,
        ["render", str(trained_run), "--split", "test", "--depth", "--out", str(tmp_path / "test")],
    )
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in (tmp_path / "test").iterdir())
    assert names == ["r_0.png", "r_0_depth.exr", "r_1.png", "r_1_depth.exr"]
    assert read_image(tmp_path / "test" / "r_0.png").shape == (32, 32, 3)
    depth = read_image(tmp_path / "test" / "r_0_depth.exr")
    assert depth.shape == (32, 32, 1) and np.isfinite(depth).all() and depth.max() > 0
    result = runner.invoke(
        cli, ["render", str(trained_run), "--orbit", "3", "--out", str(tmp_path / "orbit")]
    )
    assert result.exit_code == 0, result.output
    assert len(list((tmp_path / "orbit").glob("orbit_*.png"))) == 3


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "{missing}", "--out", "{tmp}/r"], "no such folder"),
        (["train", "{tmp}", "--out", "{tmp}/r"], "unknown dataset format"),
        (["train", "{scene}", "--out", "{tmp}/r", "--iterations", "0"], "Invalid value"),
        (
            ["train", "{scene}", "--out", "{tmp}/r", "--config", "{tmp}/bad.json"],
            "unknown config option(s): nope",
        ),
        (["eval", "{tmp}"], "checkpoint.h5: no checkpoint in this run"),
        (["render", "{tmp}", "--out", "{tmp}/o"], "exactly one of --split or --orbit"),
        (["train", "{tmp}/colmap", "--out", "{tmp}/r"], "sparse: no COLMAP model"),
        (["train", "{scene}", "--out", "{tmp}/r", "--downsample", "2"], "COLMAP datasets only"),
        (["ingest", "{tmp}/colmap", "--out", "{tmp}/d"], "colmap: no photos"),
    ],
    ids=[
        "missing",
        "unknown-format",
        "bad-iterations",
        "bad-config",
        "not-a-run",
        "render-needs-source",
        "colmap-without-model",
        "downsample-blender",
        "ingest-empty",
    ],
)
def test_user_errors_are_one_line(args, message, tiny_scene, tmp_path):
    (tmp_path / "bad.json").write_text('{"nope": 1}')
    (tmp_path / "colmap" / "sparse").mkdir(parents=True)
    args = [a.format(missing=tmp_path / "missing", tmp=tmp_path, scene=tiny_scene) for a in args]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code in (1, 2), result.output
    assert message in result.output
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
