"""Training: PSNR rises, runs are reproducible and resumable, mesh rebuilds keep every
parameter and moment with its point, checkpoints round-trip and fail clearly."""

from dataclasses import replace

import h5py
import numpy as np
import pyopencl as cl
import pytest
from conftest import tiny_config

from radfoam_cl.checkpoint import CheckpointError, load_foam, save_checkpoint
from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.train import (
    MeshJob,
    StageTimes,
    TrainConfig,
    Trainer,
    load_train_state,
    spacing_scale,
)


@pytest.fixture(scope="module")
def dataset(tiny_scene):
    return load_dataset(tiny_scene, "train")


def test_training_raises_psnr(device, dataset):
    """Whole training images, before and after (a single crop's PSNR is too noisy,
    with a random background each iteration all the more)."""
    from radfoam_cl.evaluate import evaluate

    trainer = Trainer(tiny_config(iterations=150, densify=False), dataset, device)
    before = evaluate(trainer.state.foam, dataset, device)["psnr"]
    state = trainer.train(progress=False)
    psnrs = [record["psnr"] for record in state.log]
    assert len(psnrs) == 15 and np.isfinite(psnrs).all()
    after = evaluate(state.foam, dataset, device)["psnr"]
    assert after > before + 3.0, (before, after)  # measured 6.1 -> 11.3 dB
    assert np.isfinite(state.foam.points).all() and np.isfinite(state.foam.sh).all()


def test_patches_of_many_views_train(device, dataset):
    """patch_size: each step's rays come from several views, each patch's target
    gathered beside it; training on them raises PSNR like crops do."""
    from radfoam_cl.evaluate import evaluate

    config = tiny_config(iterations=150, densify=False, patch_size=8, coarse_until=0.5)
    trainer = Trainer(config, dataset, device)
    assert trainer._patch_side(trainer._level()) == 8
    before = evaluate(trainer.state.foam, dataset, device)["psnr"]
    traced, target, views, windows = trainer._trace_patches(trainer.full, 8, None)
    assert len(views) == 9 and traced.n_rays == 9 * 64  # crop 24^2 = 9 patches of 8^2
    # Distinct views while there are enough of them.
    assert len(set(views.tolist())) == min(9, len(dataset))
    stacked = np.empty((9 * 64, 4), np.float32)
    cl.enqueue_copy(device.queue, stacked, target)
    want = [
        dataset.images[i][y : y + 8, x : x + 8]
        for i, (x, y, _, _) in zip(views, windows, strict=True)
    ]
    np.testing.assert_array_equal(stacked[:, :3], np.concatenate(want).reshape(-1, 3))
    state = trainer.train(progress=False)
    after = evaluate(state.foam, dataset, device)["psnr"]
    assert after > before + 3.0, (before, after)
    assert np.isfinite(state.foam.points).all() and np.isfinite(state.foam.sh).all()


def test_voronoi_field_trains_and_its_checkpoint_renders_it(device, dataset, tmp_path):
    """field="voronoi": the same trainer (densification, rebuilds, patches) on the
    Voronoi kernels; the checkpoint keeps the field, so what loads renders the same."""
    from radfoam_cl.evaluate import evaluate
    from radfoam_cl.rendering import render

    config = tiny_config(iterations=150, field="voronoi", rebuild_every=50)
    trainer = Trainer(config, dataset, device)
    assert trainer.state.foam.field == "voronoi"
    before = evaluate(trainer.state.foam, dataset, device)["psnr"]
    state = trainer.train(progress=False)
    assert state.foam.field == "voronoi" and any(r["added"] for r in state.log)
    after = evaluate(state.foam, dataset, device)["psnr"]
    assert after > before + 3.0, (before, after)
    path = save_checkpoint(tmp_path / "checkpoint.h5", state, config, dataset.normalization)
    foam, meta = load_foam(path)
    assert foam.field == meta["field"] == "voronoi"
    camera = dataset.cameras[0]
    np.testing.assert_array_equal(
        render(foam, camera, device=device).rgb, render(state.foam, camera, device=device).rgb
    )
    with pytest.raises(ValueError, match="field: expected one of"):
        tiny_config(field="cubes")


def test_profiling_hook_times_every_stage_and_changes_nothing(device, dataset):
    config = tiny_config(iterations=20)
    plain = Trainer(config, dataset, device).train(progress=False)
    for drain in (False, True):
        profile = StageTimes(device, drain=drain)
        profiled = Trainer(config, dataset, device, profiler=profile).train(progress=False)
        np.testing.assert_array_equal(profiled.foam.points, plain.foam.points)
        np.testing.assert_array_equal(profiled.foam.sh, plain.foam.sh)
        assert {profile.calls[k] for k in ("forward", "loss", "backward", "adam")} == {20}
        assert profile.calls["rebuild"] >= 1 and profile.host_seconds() > 0
        assert 0 < profile.rays <= 20 * 24 * 24  # crops, smaller at coarse levels


def test_same_seed_same_run(device, dataset):
    runs = [
        Trainer(tiny_config(iterations=20), dataset, device).train(progress=False) for _ in range(2)
    ]
    np.testing.assert_array_equal(runs[0].foam.points, runs[1].foam.points)
    np.testing.assert_array_equal(runs[0].foam.sh, runs[1].foam.sh)
    other = Trainer(tiny_config(iterations=20, seed=1), dataset, device).train(progress=False)
    assert not np.array_equal(other.foam.points, runs[0].foam.points)


@pytest.mark.parametrize(
    "options",
    [
        {"camera_clearance": 0.0},
        {"position_step_by_spacing": True},
        {"camera_clearance": 0.3},
        {"stereo_free_space": True},
    ],
    ids=["plain", "by_spacing", "clearance", "stereo_free_space"],
)
def test_resume_equals_uninterrupted(device, dataset, tmp_path, options):
    """N + N iterations with a checkpoint and resume in between equal 2N without one,
    with densification before and after the resume (its statistics are checkpointed).
    Gradients are summed in fixed point, so the runs agree bit for bit. With position
    steps by spacing the scales, and with a camera clearance or the stereo free space
    the cleared points, are found again from the checkpointed mesh points (the sweep
    is run again)."""
    config = tiny_config(
        iterations=40, densify_from=0.25, densify_every=0.5, densify_until=0.75,
        target_points=2000, **options,
    )  # fmt: skip
    straight = Trainer(config, dataset, device).train(progress=False)
    assert [r["iteration"] for r in straight.log if r["added"]] == [10, 30]

    first = Trainer(config, dataset, device)
    first.train(until=20, progress=False)
    save_checkpoint(tmp_path / "checkpoint.h5", first.state, config, dataset.normalization)
    state, stored, _ = load_train_state(tmp_path / "checkpoint.h5", device)
    assert stored == config and state.iteration == 20
    assert state.point_stats is not None and state.point_stats[:, 1].any()
    resumed = Trainer(stored, dataset, device, state).train(progress=False)
    for name in ("points", "density_raw", "sh"):
        np.testing.assert_array_equal(
            getattr(resumed.foam, name), getattr(straight.foam, name), err_msg=name
        )


def test_freeze_iteration_is_the_first_check_at_or_after_the_fraction():
    assert tiny_config(iterations=100, freeze_positions=0.9).freeze_iteration() == 90
    assert tiny_config(iterations=100, freeze_positions=0.85).freeze_iteration() == 90
    assert tiny_config(iterations=100, freeze_positions=0.0).freeze_iteration() == 10
    assert tiny_config(iterations=100, freeze_positions=1.0).freeze_iteration() == 101
    with pytest.raises(ValueError, match="freeze_positions"):
        tiny_config(freeze_positions=1.5)


def test_rebuilds_follow_the_position_rate():
    """rebuild_by_rate (the default): a scheduled rebuild once the position rates summed
    since the last reach rebuild_every steps at the initial rate; off, every
    rebuild_every."""
    common = dict(iterations=1000, rebuild_every=100, check_every=10, warmup=0)
    assert TrainConfig().rebuild_by_rate
    fixed = tiny_config(**common, rebuild_by_rate=False).rebuild_iterations()
    assert fixed == frozenset(range(100, 1001, 100))
    constant = tiny_config(**common, rebuild_by_rate=True, lr_decay="constant")
    assert constant.rebuild_iterations() == fixed
    cosine = tiny_config(**common, rebuild_by_rate=True, lr_decay="cosine",
                         lr_positions=(2e-4, 1e-5))  # fmt: skip
    scheduled = sorted(cosine.rebuild_iterations())
    assert scheduled[0] == 110 and all(it % 10 == 0 for it in scheduled)  # rate < start
    gaps = np.diff(scheduled)
    assert (gaps[1:] >= gaps[:-1]).all() and gaps[-1] > 300
    # The rates summed between two rebuilds: at least the budget, less than a check more.
    rate = cosine.schedules()["positions"]
    for start, end in zip([0, *scheduled[:-1]], scheduled, strict=True):
        moved = sum(rate(it) for it in range(start, end))
        assert 100 * 2e-4 * (1 - 1e-9) <= moved < 110 * 2e-4


def test_a_run_rebuilds_at_the_scheduled_checks_by_rate(device, dataset):
    """With rebuild_by_rate the scheduled rebuilds are those of rebuild_iterations()
    (no densification, no inversion rebuilds here)."""
    config = tiny_config(iterations=120, warmup=0, densify=False, rebuild_by_rate=True,
                         rebuild_on_inversion=False, rebuild_lag=0)  # fmt: skip
    state = Trainer(config, dataset, device).train(progress=False)
    rebuilt = {r["iteration"] for r in state.log if r["rebuilt"]}
    assert rebuilt == set(config.rebuild_iterations()) and len(rebuilt) >= 2
    assert rebuilt != set(range(20, 121, 20))  # the rate decays: fewer, later


def test_frozen_points_stay_on_the_mesh_built_at_the_freeze(device, dataset, tmp_path):
    """freeze_positions: one rebuild at the freeze, then no position steps and no mesh
    work, while density and colour still train; a resume after the freeze continues the
    run bit for bit."""
    config = tiny_config(iterations=60, freeze_positions=0.5, densify=False, rebuild_every=20)
    trainer = Trainer(config, dataset, device)
    trainer.train(until=30, progress=False)
    trainer.sync_host()
    frozen = trainer.state.foam.points.copy()
    np.testing.assert_array_equal(trainer.state.mesh_points, frozen)  # rebuilt at 30
    sh_at_freeze = trainer.state.foam.sh.copy()
    save_checkpoint(tmp_path / "checkpoint.h5", trainer.state, config, dataset.normalization)
    state = trainer.train(progress=False)
    np.testing.assert_array_equal(state.foam.points, frozen)
    assert not np.array_equal(state.foam.sh, sh_at_freeze)
    after = [r for r in state.log if r["iteration"] >= 30]
    assert [r["rebuilt"] for r in after] == [True, False, False, False]
    assert [r["iteration"] for r in state.log if r["rebuilt"]][-1] == 30
    assert all(r["inverted"] == 0 for r in after)

    loaded, stored, _ = load_train_state(tmp_path / "checkpoint.h5", device)
    resumed = Trainer(stored, dataset, device, loaded).train(progress=False)
    for name in ("points", "density_raw", "sh"):
        np.testing.assert_array_equal(
            getattr(resumed.foam, name), getattr(state.foam, name), err_msg=name
        )


def test_spacing_scale_is_the_nearest_neighbour_distance_over_the_median():
    grid = np.stack(np.meshgrid(*[np.arange(4.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    points = np.concatenate([grid * 0.1, [[5.0, 5.0, 5.0]], [[20.0, 0.0, 0.0]]])
    scale = spacing_scale(points, len(grid) + 1, 0.1, 10.0)  # the last point: shell
    assert scale.shape == (len(grid) + 1,) and scale.dtype == np.float32
    np.testing.assert_allclose(scale[:-1], 1.0, rtol=1e-6)  # spacing 0.1 = the median
    assert scale[-1] == 10.0  # 5.2 / 0.1 = 52, clipped
    with pytest.raises(ValueError, match="position_step_clip"):
        tiny_config(position_step_clip=(2.0, 1.0))


def test_position_steps_by_spacing_move_sparse_points_farther(device, dataset):
    """One step from the same state: with the option, each point's move over its move
    without it is its spacing scale (Adam's first step is lr * sign(g) per coordinate)."""
    moves = {}
    for by_spacing in (False, True):
        trainer = Trainer(tiny_config(iterations=5, warmup=0, position_step_by_spacing=by_spacing),
                          dataset, device)  # fmt: skip
        before = trainer.state.foam.points.copy()
        trainer.step()
        trainer.sync_host()
        moves[by_spacing] = np.abs(trainer.state.foam.points - before).max(axis=1)
    n_inner = len(moves[True]) - trainer.state.n_shell
    scale = spacing_scale(trainer.state.mesh_points, n_inner, 0.1, 10.0)
    moved = moves[False][:n_inner] > 0
    assert moved.sum() > 50 and scale.min() < 0.9 and scale.max() > 1.5
    np.testing.assert_allclose(moves[True][:n_inner][moved] / moves[False][:n_inner][moved],
                               scale[moved], rtol=2e-2)  # fmt: skip


def test_periodic_checkpoints_see_current_parameters(device, dataset):
    """Between rebuilds the parameters change only on the device: a checkpoint taken
    mid-run must read them back first."""
    config = tiny_config(
        iterations=20, checkpoint_every=10, rebuild_every=1000, rebuild_on_inversion=False
    )
    trainer = Trainer(config, dataset, device)
    seen = []

    def on_checkpoint(state):
        on_device = np.empty((state.foam.n_points, 4), np.float32)
        cl.enqueue_copy(device.queue, on_device, state.foam.device_buffers(device)["points"])
        np.testing.assert_array_equal(state.foam.points, on_device[:, :3])
        seen.append(state.iteration)

    trainer.train(progress=False, on_checkpoint=on_checkpoint)
    assert seen == [10]


def test_rebuild_moves_parameters_and_moments_with_points(device, dataset):
    trainer = Trainer(tiny_config(iterations=10), dataset, device)
    trainer.train(progress=False)
    state = trainer.state
    before = state.foam
    before.download(device)
    moments = state.adam.state().moments
    n_inner = before.n_points - state.n_shell
    trainer.rebuild_mesh()
    after = state.foam
    after.download(device)
    new_moments = state.adam.state().moments
    index = {tuple(p): i for i, p in enumerate(before.points)}
    source = np.array([index[tuple(p)] for p in after.points])
    np.testing.assert_array_equal(after.density_raw, before.density_raw[source])
    np.testing.assert_array_equal(after.sh, before.sh[source])
    k3 = before.sh.shape[1] * 3
    np.testing.assert_array_equal(
        new_moments["sh"][0].reshape(-1, k3), moments["sh"][0].reshape(-1, k3)[source]
    )
    inner_source = source[:n_inner]
    np.testing.assert_array_equal(
        new_moments["points"][1].reshape(-1, 4), moments["points"][1].reshape(-1, 4)[inner_source]
    )
    assert (source[n_inner:] == np.arange(n_inner, before.n_points)).all(), "shell stays last"
    v = after.points[after.mesh.tets].astype(np.float64)
    assert (np.linalg.det(v[:, 1:] - v[:, :1]) > 0).all()


def _foam_and_moments(trainer, device):
    state = trainer.state
    state.foam.download(device)
    moments = state.adam.state().moments
    return state.foam, {name: tuple(np.array(a) for a in pair) for name, pair in moments.items()}


def test_a_background_rebuild_is_the_immediate_one_of_the_snapshot(device, dataset):
    """Adopted without steps in between, a rebuild on the host thread leaves the very
    foam, mesh and moments of rebuild_mesh; with steps in between, the points keep the
    positions they moved to, over the mesh of the snapshot (now mesh_points)."""
    runs = []
    for background in (False, True):
        trainer = Trainer(tiny_config(iterations=10), dataset, device)
        trainer.train(progress=False)
        if background:
            assert trainer.mesh_thread_seconds == 0.0  # no scheduled rebuild yet
            trainer.start_rebuild()
            assert trainer.state.pending_rebuild.started == 10
            trainer.adopt_rebuild()
            assert trainer.state.pending_rebuild is None
            assert trainer.mesh_thread_seconds > 0.0  # the triangulation's CPU time
        else:
            trainer.rebuild_mesh()
        runs.append((trainer, *_foam_and_moments(trainer, device)))
    (immediate, foam_a, moments_a), (_, foam_b, moments_b) = runs
    for name in ("points", "density_raw", "sh"):
        np.testing.assert_array_equal(getattr(foam_b, name), getattr(foam_a, name), err_msg=name)
    np.testing.assert_array_equal(foam_b.mesh.tets, foam_a.mesh.tets)
    for name in moments_a:
        for a, b in zip(moments_a[name], moments_b[name], strict=True):
            np.testing.assert_array_equal(b, a, err_msg=name)

    trainer = immediate
    trainer.start_rebuild()
    snapshot = trainer.state.pending_rebuild.points.copy()
    for _ in range(3):
        trainer.step()
    trainer.state.foam.download(device)
    moved = trainer.state.foam.points.copy()
    assert not np.array_equal(moved, snapshot)
    trainer.adopt_rebuild()
    after = trainer.state
    after.foam.download(device)
    order = {tuple(p): i for i, p in enumerate(snapshot)}
    source = np.array([order[tuple(p)] for p in after.mesh_points.astype(np.float32)])
    np.testing.assert_array_equal(after.foam.points, moved[source])
    assert np.array_equal(after.foam.mesh.points, after.mesh_points)
    # A rebuild in between makes the pending one's order stale: it is dropped. Its
    # thread runs to its end all the same, and its CPU time counts.
    counted = trainer.mesh_thread_seconds
    trainer.start_rebuild()
    dropped = trainer._mesh_job
    trainer.rebuild_mesh()
    assert trainer.state.pending_rebuild is None and trainer._mesh_job is None
    dropped.result()
    assert trainer.mesh_thread_seconds == counted + dropped.cpu_seconds > counted


def test_scheduled_rebuilds_are_adopted_a_lag_later_and_resume_bit_for_bit(
    device, dataset, tmp_path
):
    """With rebuild_lag, the mesh scheduled at 20 replaces the old one at 30; a run
    checkpointed meanwhile (the snapshot saved with it) resumes to the parameters of
    the uninterrupted run; the last schedule (40, the end) rebuilds at once."""
    config = tiny_config(
        iterations=40, densify_from=0.25, densify_every=0.5, densify_until=0.25,
        rebuild_lag=10, rebuild_on_inversion=False, rebuild_by_rate=False,
    )  # fmt: skip
    straight = Trainer(config, dataset, device).train(progress=False)
    rebuilt = [r["iteration"] for r in straight.log if r["rebuilt"]]
    assert rebuilt == [10, 30, 40], rebuilt
    assert straight.pending_rebuild is None

    first = Trainer(config, dataset, device)
    first.train(until=25, progress=False)
    assert first.state.pending_rebuild.started == 20
    save_checkpoint(tmp_path / "checkpoint.h5", first.state, config, dataset.normalization)
    state, stored, _ = load_train_state(tmp_path / "checkpoint.h5", device)
    np.testing.assert_array_equal(state.pending_rebuild.points, first.state.pending_rebuild.points)
    resumed = Trainer(stored, dataset, device, state).train(progress=False)
    for name in ("points", "density_raw", "sh"):
        np.testing.assert_array_equal(
            getattr(resumed.foam, name), getattr(straight.foam, name), err_msg=name
        )

    at_once = Trainer(replace(config, rebuild_lag=0), dataset, device).train(progress=False)
    assert [r["iteration"] for r in at_once.log if r["rebuilt"]] == [10, 20, 40]


def test_a_failed_background_triangulation_is_raised_where_it_is_adopted():
    job = MeshJob(np.zeros((2, 3)), np.ones((1, 3)))
    with pytest.raises(ValueError, match="at least 4 points"):
        job.result()


def test_checkpoint_round_trip_and_errors(device, dataset, tmp_path):
    config = tiny_config(iterations=10)
    trainer = Trainer(config, dataset, device)
    trainer.train(progress=False)
    path = save_checkpoint(
        tmp_path / "run" / "checkpoint.h5", trainer.state, config, dataset.normalization
    )
    assert not list(path.parent.glob(".*tmp")), "no temporary file left behind"
    foam, meta = load_foam(path)
    np.testing.assert_array_equal(foam.points, trainer.state.foam.points)
    np.testing.assert_array_equal(foam.mesh.tets, trainer.state.foam.mesh.tets)
    assert meta["iteration"] == 10 and meta["field"] == "tet"
    np.testing.assert_allclose(meta["normalization"].centre, dataset.normalization.centre)

    with h5py.File(tmp_path / "future.h5", "w") as f:
        f.attrs["radfoam_cl_format"] = 99
    with pytest.raises(CheckpointError, match=r"future\.h5.*version 99"):
        load_foam(tmp_path / "future.h5")
    with h5py.File(tmp_path / "foreign.h5", "w") as f:
        f["points"] = np.zeros((4, 3))
    with pytest.raises(CheckpointError, match=r"foreign\.h5: not a radfoam_cl checkpoint"):
        load_foam(tmp_path / "foreign.h5")
    broken = tmp_path / "broken.h5"
    broken.write_bytes(path.read_bytes())
    with h5py.File(broken, "a") as f:
        del f["sh"]
    with pytest.raises(CheckpointError, match=r"broken\.h5: missing dataset\(s\) sh"):
        load_foam(broken)
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(CheckpointError, match=r"text\.h5: not an HDF5 file"):
        load_foam(tmp_path / "text.h5")


def test_checkpoints_with_the_tets_in_another_order_load_in_their_order(device, dataset, tmp_path):
    """A checkpoint written before session 26 holds qhull's tet order: the same tets,
    which load in the stored order (a resumed run sums as the saved one did); other
    tets are still refused."""
    config = tiny_config(iterations=10)
    trainer = Trainer(config, dataset, device)
    trainer.train(progress=False)
    path = save_checkpoint(tmp_path / "c.h5", trainer.state, config, dataset.normalization)
    tets, neighbors = trainer.state.foam.mesh.tets, trainer.state.foam.mesh.neighbors
    order = np.random.default_rng(0).permutation(len(tets))
    position = np.empty_like(order)
    position[order] = np.arange(len(order))
    moved = neighbors[order]
    # Each tet's vertices swapped in pairs (an even permutation: still positive), the
    # neighbours likewise, then the tets shuffled.
    swap = [1, 0, 3, 2]
    stored_tets = tets[order][:, swap]
    stored_neighbors = np.where(moved >= 0, position[np.maximum(moved, 0)], -1)[:, swap]
    reordered = tmp_path / "reordered.h5"
    reordered.write_bytes(path.read_bytes())
    with h5py.File(reordered, "a") as f:
        f["tets"][...] = stored_tets
        f["neighbors"][...] = stored_neighbors
    foam, _ = load_foam(reordered)
    np.testing.assert_array_equal(foam.mesh.tets, stored_tets)
    np.testing.assert_array_equal(foam.mesh.neighbors, stored_neighbors)
    outside = np.setdiff1d(np.arange(foam.n_points), stored_tets[0])[0]
    with h5py.File(reordered, "a") as f:
        f["tets"][0, 0] = outside  # a tet this mesh does not have
    with pytest.raises(CheckpointError, match="does not match its points"):
        load_foam(reordered)


def test_interrupted_checkpoint_write_leaves_nothing(device, dataset, tmp_path, monkeypatch):
    config = tiny_config(iterations=5)
    trainer = Trainer(config, dataset, device)
    trainer.train(progress=False)
    target = tmp_path / "checkpoint.h5"
    save_checkpoint(target, trainer.state, config, dataset.normalization)
    good = target.read_bytes()

    def fail(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(trainer.state.adam, "state", fail)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(target, trainer.state, config, dataset.normalization)
    assert target.read_bytes() == good, "the previous checkpoint must survive"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.h5"]


def test_half_resolution_keeps_pixel_centres_on_the_same_rays(rng):
    """A half-resolution pixel is the mean of its 2x2 block, and its centre ray is the
    ray through the block's centre (the corner the four old pixels share)."""
    from radfoam_cl.camera import Camera, look_at
    from radfoam_cl.train import half_resolution

    camera = Camera.pinhole(9, 6, 7.0, 8.0, 4.3, 2.9, look_at([1.0, 2.0, 3.0], [0, 0, 0]))
    image = rng.uniform(0, 1, (6, 9, 3)).astype(np.float32)
    half, small = half_resolution(camera, image)
    assert (half.width, half.height) == (4, 3) and small.shape == (3, 4, 3)
    np.testing.assert_allclose(small[1, 2], image[2:4, 4:6].mean(axis=(0, 1)), rtol=1e-6)
    _, d_half = half.rays()
    col, row = 2, 1  # block corner at old pixel coordinates (2 col + 1, 2 row + 1)
    x = (2 * col + 1 - camera.cx) / camera.fx
    y = (2 * row + 1 - camera.cy) / camera.fy
    d = camera.c2w[:3, :3] @ np.array([x, y, 1.0])
    np.testing.assert_allclose(d_half[row * half.width + col], d / np.linalg.norm(d), atol=1e-12)


def test_coarse_phase_trains_on_reduced_resolution(device, dataset):
    config = tiny_config(iterations=20, coarse_until=0.5, coarse_levels=2)
    trainer = Trainer(config, dataset, device)
    width = dataset.cameras[0].width
    assert trainer._level().cameras[0].width == width // 4
    trainer.train(until=5, progress=False)
    assert trainer._level().cameras[0].width == width // 2
    trainer.train(until=10, progress=False)
    assert trainer._level().cameras is dataset.cameras
    state = trainer.train(progress=False)
    assert np.isfinite(state.foam.points).all() and np.isfinite(state.foam.sh).all()


def test_runs_saved_before_coarse_to_fine_resume_at_full_resolution(device, dataset, tmp_path):
    import json

    trainer = Trainer(tiny_config(iterations=20), dataset, device)
    trainer.train(until=5, progress=False)
    path = tmp_path / "checkpoint.h5"
    save_checkpoint(path, trainer.state, trainer.config, dataset.normalization)
    with h5py.File(path, "r+") as f:
        values = json.loads(f.attrs["config"])
        assert values["coarse_until"] > 0
        del values["coarse_until"], values["coarse_levels"]
        f.attrs["config"] = json.dumps(values)
    _, stored, _ = load_train_state(path, device)
    assert stored.coarse_until == 0.0


def test_half_resolution_of_a_distorted_camera_averages_its_rays(rng):
    from radfoam_cl.camera import Camera, look_at
    from radfoam_cl.train import half_resolution

    base = Camera.pinhole(6, 4, 5.0, 5.0, 3.0, 2.0, look_at([0.0, -2.0, 0.5], [0, 0, 0]))
    table = rng.normal(0, 0.05, (24, 3)) + [0.0, 0.0, 1.0]
    table /= np.linalg.norm(table, axis=1, keepdims=True)
    camera = Camera.with_ray_table(6, 4, 5.0, 5.0, 3.0, 2.0, base.c2w, "opencv", table)
    half, small = half_resolution(camera, rng.uniform(0, 1, (4, 6, 3)))
    assert (half.width, half.height, half.model) == (3, 2, "opencv") and small.shape == (2, 3, 3)
    block = table.reshape(4, 6, 3)[2:4, 2:4].reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(half.ray_table[1 * 3 + 1], block / np.linalg.norm(block))


def test_restoring_the_points_of_inverted_tets(device, dataset):
    """TrainConfig.restore_inverted: a point pushed through its neighbours inverts tets;
    restoring puts it (and only the points of inverted tets) back where the mesh was
    built, with zero position momentum, and the tets are positive again."""
    from radfoam_cl.device import as_float4

    trainer = Trainer(tiny_config(iterations=10, restore_inverted=True), dataset, device)
    trainer.train(progress=False)
    state = trainer.state
    foam = state.foam
    buffers = foam.device_buffers(device)
    n_inner = foam.n_points - state.n_shell
    moment1, _ = state.adam.moment_buffers("points", 4 * n_inner)
    cl.enqueue_fill_buffer(device.queue, moment1, np.float32(1.0), 0, 16 * n_inner)
    moved = state.mesh_points.astype(np.float32)
    victim = int(np.argmin(np.linalg.norm(moved[:n_inner], axis=1)))
    moved[victim] += 0.4  # far beyond its neighbours
    cl.enqueue_copy(device.queue, buffers["points"], as_float4(moved))
    assert trainer.count_inverted() > 0
    restored = trainer.restore_inverted()
    assert 0 < restored < n_inner // 10
    assert trainer.count_inverted() == 0
    points = np.empty((foam.n_points, 4), np.float32)
    cl.enqueue_copy(device.queue, points, buffers["points"])
    m = np.empty((n_inner, 4), np.float32)
    cl.enqueue_copy(device.queue, m, moment1)
    back = np.all(points[:, :3] == state.mesh_points.astype(np.float32), axis=1)
    assert back[victim] and back.sum() == foam.n_points  # the others had not moved
    assert (m == 0).all(axis=1).sum() == restored and not m[victim].any()
