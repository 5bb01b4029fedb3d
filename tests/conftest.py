"""Tests run on an explicitly chosen OpenCL device: PoCL on the CPU unless
RADFOAM_TEST_DEVICE names another (same syntax as RADFOAM_CL_DEVICE)."""

import os

import numpy as np
import pytest

import radfoam_cl as rf

TEST_DEVICE = os.environ.get("RADFOAM_TEST_DEVICE", "pocl")


@pytest.fixture(scope="session")
def device():
    return rf.get_device(TEST_DEVICE)


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def random_foam(rng, n_points=200, sh_degree=1, density_mean=0.0, density_std=1.5, sh_std=0.3):
    points = rng.uniform(-1.0, 1.0, (n_points, 3))
    density_raw = rng.normal(density_mean, density_std, n_points)
    sh = rng.normal(0.0, sh_std, (n_points, (sh_degree + 1) ** 2, 3))
    return rf.Foam(points, density_raw, sh)


def inside_rays(rng, n, extent=0.7):
    return rng.uniform(-extent, extent, (n, 3)), rng.normal(size=(n, 3))


def outside_rays(rng, n, distance=3.0):
    """Rays from a sphere of radius ``distance`` aimed at points near the centre."""
    origins = rng.normal(size=(n, 3))
    origins *= distance / np.linalg.norm(origins, axis=1, keepdims=True)
    targets = rng.uniform(-0.6, 0.6, (n, 3))
    return origins, targets - origins


def assert_finite(*arrays):
    for array in arrays:
        assert np.isfinite(array).all(), "non-finite values in a kernel output"


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory):
    """The built-in scene at 32x32: 8 training and 2 test views."""
    from radfoam_cl.data.synthetic import SceneSpec, write_scene

    return write_scene(
        tmp_path_factory.mktemp("data") / "scene",
        SceneSpec(n_train=8, n_test=2, width=32, height=32),
    )


def tiny_config(**overrides):
    from radfoam_cl.train import TrainConfig

    values = dict(
        iterations=40,
        init_points=1500,
        shell_points=200,
        crop_size=24,
        check_every=10,
        rebuild_every=20,
        # A scheduled rebuild every rebuild_every iterations: by the rate (the default)
        # a 40-iteration cosine decay would leave these short runs one or none.
        rebuild_by_rate=False,
        # Random initial points, as before stereo init (the default) existed: these
        # tests' scenes and budgets were chosen with them; tests/test_stereo.py covers it.
        init_stereo=False,
        sh_degree=1,
        # TrainConfig's 12,000 would grow a 32x32 scene's foam eightfold within a few
        # checks, and every check's rebuild with it.
        target_points=3000,
    )
    values.update(overrides)
    return TrainConfig(**values)


def assert_packet_sums(got, want, name):
    """The packet backward's gradients against the scalar kernel's: its table sums each
    vertex's contributions in float before the fixed-point add (cl/tet_trace.cl), so
    they agree to float rounding of those sums, not bit for bit."""
    import numpy as np

    assert np.isfinite(got).all(), name
    scale = np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * scale, err_msg=name)
