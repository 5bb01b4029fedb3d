"""A non-editable install, used from outside the source tree, finds its kernels and
commands (radfoam_cl.kernels and radfoam_cl.cli are mapped from cl/ and cli/)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

TINY_RENDER = """
import numpy as np, radfoam_cl as rf
print(rf.__file__)
rng = np.random.default_rng(0)
foam = rf.Foam(rng.uniform(-1, 1, (60, 3)), rng.normal(0, 1, 60), rng.normal(0, .3, (60, 1, 3)))
cam = rf.Camera.pinhole(8, 8, 8.0, 8.0, 4.0, 4.0, rf.look_at([0, -3, 0], [0, 0, 0]))
img = rf.render(foam, cam)
assert np.isfinite(img.rgb).all() and img.alpha.max() > 0
print("render ok", img.rgb.shape)
"""


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    work = tmp_path_factory.mktemp("install")
    wheel_dir, target = work / "wheels", work / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheel_dir),
            str(ROOT),
        ],
        check=True,
        cwd=work,
    )
    wheel = next(wheel_dir.glob("radfoam_cl-*.whl"))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(target),
            str(wheel),
        ],
        check=True,
        cwd=work,
    )
    env = dict(os.environ, PYTHONPATH=str(target))
    return work, target, env


def test_wheel_contains_kernels_and_commands(installed):
    _, target, _ = installed
    # The editable install of this venv would serve a package the wheel left out, so
    # compare the wheel with the source tree rather than only importing from it.
    for init in sorted((ROOT / "radfoam_cl").rglob("__init__.py")):
        package = init.parent.relative_to(ROOT)
        assert (target / package / "__init__.py").is_file(), f"wheel lacks {package}"
    assert (target / "radfoam_cl" / "kernels" / "tet_trace.cl").is_file()
    assert (target / "radfoam_cl" / "kernels" / "common.h").is_file()
    assert (target / "radfoam_cl" / "cli" / "main.py").is_file()


def test_installed_package_renders_from_another_directory(installed):
    work, target, env = installed
    result = subprocess.run(
        [sys.executable, "-c", TINY_RENDER],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert result.stdout.splitlines()[0].startswith(str(target))
    assert "render ok (8, 8, 3)" in result.stdout


def test_installed_devices_command(installed):
    work, target, env = installed
    script = target / "bin" / "radfoam"
    assert script.is_file(), "the console script must be installed"
    result = subprocess.run(
        [str(script), "devices"], cwd=work, env=env, capture_output=True, text=True, check=True
    )
    assert "* = chosen" in result.stdout


def test_gpu_benchmark_script_runs_at_a_tiny_size():
    """benchmarks/bench_gpu.sh (the figures issue 10 asks of a GPU) on PoCL, tiny."""
    env = {**os.environ, "PYTHON": sys.executable, "POINTS": "2000", "SIZE": "24",
           "TRAIN_SIZE": "24", "ITERATIONS": "2"}  # fmt: skip
    result = subprocess.run(
        ["bash", str(ROOT / "benchmarks" / "bench_gpu.sh")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "FPS" in result.stdout and "tet-steps/s" in result.stdout
    assert "ms/iteration" in result.stdout and "backward" in result.stdout
