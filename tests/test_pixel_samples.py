"""Pixel footprints: several rays per pixel at sub-pixel offsets, averaged, in training
(TrainConfig.pixel_samples, pixel_jitter) and rendering (render(..., samples=K))."""

import numpy as np
import pytest
from conftest import random_foam, tiny_config

import radfoam_cl as rf
from radfoam_cl.camera import Camera, look_at
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.evaluate import evaluate
from radfoam_cl.train import StageTimes, Trainer


def test_shifted_camera_moves_each_ray_within_its_pixel():
    camera = Camera.pinhole(8, 6, 10.0, 11.0, 4.0, 3.0, look_at([3.0, 0, 0], [0, 0, 0]))
    _, centre = camera.rays()
    _, moved = camera.shifted(0.25, -0.5).rays()
    # The ray of pixel (x, y) shifted by (+0.25, -0.5) is the ray through image point
    # (x + 0.75, y): compare with a camera whose principal point moved the same way.
    _, expected = Camera.pinhole(8, 6, 10.0, 11.0, 3.75, 3.5, camera.c2w).rays()
    np.testing.assert_allclose(moved, expected, atol=1e-12)
    assert not np.allclose(moved, centre)


def test_supersampled_render_is_the_mean_of_shifted_renders(device, rng):
    foam = random_foam(rng, 300, sh_degree=1)
    camera = Camera.pinhole(12, 10, 14.0, 14.0, 6.0, 5.0, look_at([3.0, 0.4, 0.3], [0, 0, 0]))
    out = rf.render(foam, camera, device=device, samples=2)
    shifts = [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)]
    renders = [rf.render(foam, camera.shifted(*s), device=device) for s in shifts]
    np.testing.assert_allclose(out.rgb, np.mean([r.rgb for r in renders], axis=0), atol=1e-6)
    np.testing.assert_allclose(out.alpha, np.mean([r.alpha for r in renders], axis=0), atol=1e-6)
    assert out.rgb.shape == (10, 12, 3) and np.isfinite(out.rgb).all()


@pytest.fixture(scope="module")
def dataset(tiny_scene):
    return load_dataset(tiny_scene, "train")


def test_training_with_pixel_samples_is_seeded_and_learns(device, dataset):
    config = tiny_config(iterations=60, pixel_samples=2, pixel_jitter=True, densify=False)
    profile = StageTimes(device)
    trainer = Trainer(config, dataset, device, profiler=profile)
    before = evaluate(trainer.state.foam, dataset, device)["psnr"]
    runs = [trainer.train(progress=False), Trainer(config, dataset, device).train(progress=False)]
    np.testing.assert_array_equal(runs[0].foam.sh, runs[1].foam.sh)
    assert np.isfinite(runs[0].foam.sh).all() and np.isfinite(runs[0].foam.points).all()
    assert evaluate(runs[0].foam, dataset, device)["psnr"] > before + 0.5
    assert profile.calls["forward"] == 60 and profile.rays % 4 == 0  # 4 rays per pixel
    plain = Trainer(tiny_config(iterations=60, densify=False), dataset, device)
    assert not np.array_equal(plain.train(progress=False).foam.sh, runs[0].foam.sh)


def test_pixel_samples_refuse_what_they_do_not_support(device, dataset):
    with pytest.raises(ValueError, match="patch_size"):
        Trainer(tiny_config(pixel_samples=2, patch_size=8), dataset, device)
    with pytest.raises(ValueError, match="pixel_samples: must be >= 1 and <= 4"):
        tiny_config(pixel_samples=0)
