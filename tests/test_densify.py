"""Adaptive density control: pruning and splitting decisions, the trainer keeping every
parameter and moment with its point through them, the count schedule, and the gain."""

import dataclasses

import numpy as np
import pytest
from conftest import tiny_config

from radfoam_cl.data.dataset import load_dataset
from radfoam_cl.densify import contribution_share, count_to_add, prune_mask
from radfoam_cl.fields.delaunay import build_mesh
from radfoam_cl.fields.tet import split_points
from radfoam_cl.fields.voronoi import cell_radii, split_cells
from radfoam_cl.train import Trainer, nearest_neighbour_distance, reset_density_cap


@pytest.fixture(scope="module")
def dataset(tiny_scene):
    return load_dataset(tiny_scene, "train")


def neighbours_of(mesh, i):
    return set(np.unique(mesh.tets[(mesh.tets == i).any(axis=1)])) - {i}


def test_prune_mask_needs_negligible_neighbours(rng):
    points = rng.uniform(-1, 1, (60, 3))
    mesh = build_mesh(points)
    share = rng.uniform(0, 1, 60)
    share[points[:, 0] > 0.0] = 0.001  # a negligible half-space
    n_inner = 55  # the last 5 rows play the shell
    keep = prune_mask(share, mesh.adjacency(), n_inner, threshold=0.01)
    for i in range(60):
        negligible = share[i] < 0.01 and all(share[j] < 0.01 for j in neighbours_of(mesh, i))
        assert keep[i] == (not negligible or i >= n_inner), i
    assert (~keep).sum() >= 3, "the case must prune something"


def test_split_goes_where_the_error_is(rng):
    points = rng.uniform(-1, 1, (80, 3))
    mesh = build_mesh(points)
    density = rng.normal(size=80)
    sh = rng.normal(size=(80, 4, 3))
    error = np.zeros(80)
    hot = 7
    error[hot] = 1.0
    incident = mesh.tets[(mesh.tets == hot).any(axis=1)]
    new_points, new_density, new_sh = split_points(
        points, density, sh, mesh.tets, error, 80, 5, rng
    )
    assert len(new_points) == 5 and new_sh.shape == (5, 4, 3)
    for p, d, s in zip(new_points, new_density, new_sh, strict=True):
        found = False
        for tet in incident:
            corners = points[tet]
            lam = np.linalg.solve(np.vstack([corners.T, np.ones(4)]), np.append(p, 1.0))
            if (lam >= -1e-9).all():
                np.testing.assert_allclose(d, lam @ density[tet])
                np.testing.assert_allclose(s, np.einsum("k,kcd->cd", lam, sh[tet]))
                found = True
        assert found, "new points lie in tets around the point with the error"
    # No error anywhere: nothing to split.
    assert len(split_points(points, density, sh, mesh.tets, np.zeros(80), 80, 5, rng)[0]) == 0


def test_split_depends_on_the_tets_not_on_their_order(rng):
    """Our triangulator and the qhull fallback write the same tets in different orders
    (rows and the vertices within them): the same seed must draw the same points."""
    points = rng.uniform(-1, 1, (80, 3))
    mesh = build_mesh(points)
    density = rng.normal(size=80)
    sh = rng.normal(size=(80, 4, 3))
    error = rng.uniform(0, 1, 80)
    shuffled = rng.permuted(mesh.tets[rng.permutation(len(mesh.tets))], axis=1)
    first, second = (
        split_points(points, density, sh, tets, error, 80, 12, np.random.default_rng(5))
        for tets in (mesh.tets, shuffled)
    )
    for a, b in zip(first, second, strict=True):
        assert a.shape[0] == 12
        np.testing.assert_array_equal(a, b)


def test_cell_radii_are_the_farthest_delaunay_neighbours(rng):
    points = rng.uniform(-1, 1, (50, 3))
    start, neighbours = build_mesh(points).adjacency()
    farthest, radius = cell_radii(points, start, neighbours)
    for i in range(50):
        mine = neighbours[start[i] : start[i + 1]]
        distances = np.linalg.norm(points[mine] - points[i], axis=1)
        assert radius[i] == pytest.approx(distances.max())
        assert farthest[i] == mine[np.argmax(distances)]


def test_voronoi_split_moves_a_quarter_towards_the_farthest_neighbour(rng):
    points = rng.uniform(-1, 1, (80, 3))
    start, neighbours = build_mesh(points).adjacency()
    density, sh = rng.normal(size=80), rng.normal(size=(80, 4, 3))
    error = np.zeros(80)
    error[[3, 11]] = 1.0
    new_points, new_density, new_sh = split_cells(
        points, density, sh, start, neighbours, error, 75, 5, rng
    )
    assert len(new_points) == 2  # only two cells have any error
    farthest, radius = cell_radii(points, start, neighbours)
    for cell in (3, 11):
        (row,) = np.nonzero(new_density == density[cell])[0]
        np.testing.assert_array_equal(new_sh[row], sh[cell])  # the cell's own values
        target = points[cell] + 0.25 * (points[farthest[cell]] - points[cell])
        assert np.linalg.norm(new_points[row] - target) <= 0.1 * 0.25 * radius[cell] + 1e-12
    error[76] = 5.0  # a shell cell (rows from n_inner = 75) is never split
    assert len(split_cells(points, density, sh, start, neighbours, error, 75, 5, rng)[0]) == 2


def test_count_to_add_is_linear():
    counts, current = [], 100
    for remaining in range(4, 0, -1):
        current += count_to_add(current, 500, remaining)
        counts.append(current)
    assert counts == [200, 300, 400, 500]


def test_densify_keeps_parameters_and_moments_with_points(device, dataset):
    config = tiny_config(iterations=30, densify=False, target_points=2000)
    trainer = Trainer(config, dataset, device)
    trainer.train(progress=False)
    state = trainer.state
    before = state.foam
    n_inner = before.n_points - state.n_shell
    moments = state.adam.state().moments
    # Known statistics: nothing seen beyond x > 0 (pruned unless next to a visible
    # point), the error all at one point (every new point goes next to it).
    stats = np.zeros((before.n_points, 4), np.float32)
    stats[:, 1] = np.where(before.points[:, 0] > 0.0, 0.0, 1.0)
    stats[:, 2] = 1.0
    hot = int(np.argmin(np.linalg.norm(before.points[:n_inner] + [0.2, 0.0, 0.0], axis=1)))
    stats[hot, 0] = 1.0
    trainer.stats.load(stats)
    trainer.densify_steps = [state.iteration]
    share = contribution_share(stats, n_inner)
    expected_keep = prune_mask(share, before.mesh.adjacency(), n_inner, config.prune_threshold)
    changes = trainer.densify()

    after = state.foam
    after.download(device)
    new_moments = state.adam.state().moments
    assert changes["pruned"] == (~expected_keep).sum() > 0
    assert after.n_points == before.n_points - changes["pruned"] + changes["added"]
    index = {tuple(p): i for i, p in enumerate(before.points)}
    source = np.array([index.get(tuple(p), -1) for p in after.points])
    kept = source >= 0
    assert set(source[kept]) == set(np.nonzero(expected_keep)[0])
    np.testing.assert_array_equal(after.density_raw[kept], before.density_raw[source[kept]])
    np.testing.assert_array_equal(after.sh[kept], before.sh[source[kept]])
    k3 = before.sh.shape[1] * 3
    sh_m = moments["sh"][0].reshape(-1, k3)
    np.testing.assert_array_equal(new_moments["sh"][0].reshape(-1, k3)[kept], sh_m[source[kept]])
    new_inner = after.n_points - state.n_shell
    points_v = moments["points"][1].reshape(-1, 4)
    inner_kept = kept[:new_inner]
    np.testing.assert_array_equal(
        new_moments["points"][1].reshape(-1, 4)[:new_inner][inner_kept],
        points_v[source[:new_inner][inner_kept]],
    )
    # New points: zero moments, close to the hot point, attributes finite.
    new = ~kept
    assert new.sum() == changes["added"] > 0
    assert not new_moments["sh"][0].reshape(-1, k3)[new].any()
    assert not new_moments["density"][1][new].any()
    hot_neighbours = neighbours_of(before.mesh, hot) | {hot}
    reach = max(np.linalg.norm(before.points[j] - before.points[hot]) for j in hot_neighbours)
    assert (np.linalg.norm(after.points[new] - before.points[hot], axis=1) <= reach).all()
    # Shell unchanged and last, mesh valid, statistics reset.
    np.testing.assert_array_equal(after.points[new_inner:], before.points[n_inner:])
    v = after.points[after.mesh.tets].astype(np.float64)
    assert (np.linalg.det(v[:, 1:] - v[:, :1]) > 0).all()
    assert not trainer.stats.read().any() and len(trainer.stats.read()) == after.n_points


def test_density_reset_caps_each_cells_opacity_and_zeroes_its_moments(device, dataset):
    """Every second densification caps the inner points' density so that a cell of the
    point's spacing is no more opaque than density_reset_alpha across, and zeroes the
    density moments; the first keeps densities and moments; the shell is untouched."""
    config = tiny_config(
        iterations=30, densify=False, target_points=2000, init_density=4.0,
        density_reset_every=2, density_reset_alpha=0.1,
    )  # fmt: skip
    trainer = Trainer(config, dataset, device)
    trainer.train(progress=False)
    state = trainer.state
    first_step = state.iteration
    trainer.densify_steps = [first_step, first_step + 5]
    trainer.densify()  # the first of two: no reset
    for _ in range(5):  # statistics again, for the second one's pruning
        trainer.step()
    first = state.foam
    first.download(device)
    assert state.adam.state().moments["density"][1].any()
    assert state.iteration == first_step + 5
    shell_density = first.density_raw[first.n_points - state.n_shell :].copy()
    trainer.densify()
    after = state.foam
    after.download(device)
    n_inner = after.n_points - state.n_shell
    cap = reset_density_cap(after.points[:n_inner], 0.1)
    inner = after.density_raw[:n_inner].astype(np.float64)
    assert (inner <= cap + 1e-5).all() and np.isclose(inner, cap, atol=1e-5).any()
    sigma = np.log1p(np.exp(cap))
    spacing = nearest_neighbour_distance(after.points[:n_inner].astype(np.float64), n_inner)
    alpha = 1 - np.exp(-sigma * spacing)
    np.testing.assert_allclose(alpha, 0.1, rtol=1e-6)
    np.testing.assert_array_equal(after.density_raw[n_inner:], shell_density)
    m, v = state.adam.state().moments["density"]
    assert not m.any() and not v.any()
    assert state.adam.state().moments["sh"][1].any()


def test_point_count_follows_the_schedule(device, dataset):
    config = tiny_config(
        iterations=60,
        init_points=500,
        densify_from=10 / 60,
        densify_every=10 / 60,
        densify_until=40 / 60,
        target_points=1300,
        prune_threshold=0.0,
    )
    state = Trainer(config, dataset, device).train(progress=False)
    counts = {
        r["iteration"]: r["points"] - state.n_shell for r in state.log if r["added"] or r["pruned"]
    }
    assert counts == {10: 700, 20: 900, 30: 1100, 40: 1300}
    assert all(r["pruned"] == 0 for r in state.log)


def test_densification_raises_psnr_over_the_same_budget(device, dataset):
    """A foam that starts too coarse for the scene: growing it where the error is beats
    keeping its point count, at the same number of iterations (training views)."""
    from radfoam_cl.evaluate import evaluate

    schedule = dict(densify_from=0.1, densify_every=0.1, densify_until=0.5, target_points=1200)
    results = {}
    for densify in (False, True):
        config = tiny_config(iterations=300, init_points=200, crop_size=32, densify=densify)
        config = dataclasses.replace(config, **schedule)
        state = Trainer(config, dataset, device).train(progress=False)
        results[densify] = (evaluate(state.foam, dataset, device)["psnr"], state.foam.n_points)
    (fixed, n_fixed), (grown, n_grown) = results[False], results[True]
    assert n_fixed == 200 + 200 and n_grown == 1200 + 200
    assert grown > fixed + 1.0, results


def test_points_on_rays_lie_on_training_rays_with_their_pixel_colour(device, dataset):
    """ray_insert_share: new points on training pixels' rays, at or behind where the
    foam now stops them, coloured like their pixels; the schedule's count still holds."""
    config = tiny_config(
        iterations=20,
        densify_from=0.5,
        densify_every=0.5,
        densify_until=0.5,
        target_points=2000,
        prune_threshold=0.0,
        ray_insert_share=1.0,
    )
    trainer = Trainer(config, dataset, device)
    trainer.train(until=9, progress=False)
    count = 300
    points, density, sh = trainer._points_on_rays(count)
    assert len(points) == count and np.isfinite(points).all()
    assert (np.linalg.norm(points, axis=1) < 0.9 * trainer.shell_radius).all()
    assert (density == config.init_density).all()
    colours = 0.5 + 0.28209479 * sh[:, 0]
    assert (colours >= -1e-6).all() and (colours <= 1 + 1e-6).all()
    state = trainer.train(progress=False)
    added = [r["added"] for r in state.log if r["added"]]
    assert added and 0 < added[0] <= 500
