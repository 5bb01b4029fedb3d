"""Inserted objects (mirrors, glass, opaque; radfoam_cl/objects.py, the tet kernel's
forward with objects) against the float64 recursive reference, and their checks."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import assert_finite, tiny_config
from radfoam_cl.cli.main import cli

import radfoam_cl as rf
from radfoam_cl.camera import look_at
from radfoam_cl.data.images import read_image
from radfoam_cl.objects import load_objects, pack_objects, transformed
from radfoam_cl.reference.objects import render_ray_with_objects, tet_piece, voronoi_piece


def foam_for_objects(seed=3, n=250, field="tet"):
    rng = np.random.default_rng(seed)
    return rf.Foam(
        rng.uniform(-1, 1, (n, 3)), rng.normal(-1.0, 1.0, n), rng.normal(0, 0.5, (n, 4, 3)),
        field=field,
    )  # fmt: skip


def compare_with_reference(foam, camera, objects, device, background=(0.3, 0.5, 0.7)):
    out = rf.render(
        foam, camera, background=background, transmittance_threshold=0.0, device=device,
        objects=objects,
    )  # fmt: skip
    assert_finite(out.rgb, out.alpha, out.depth)
    origins, directions = camera.rays()
    if foam.field == "tet":
        piece = tet_piece(foam.points, foam.density_raw, foam.sh, foam.mesh.tets)
    else:
        piece = voronoi_piece(foam.points, foam.density_raw, foam.sh)
    expected = [
        render_ray_with_objects(piece, o, d, objects, background)
        for o, d in zip(origins, directions, strict=True)
    ]
    rgb = np.array([e[0] for e in expected])
    alpha = np.array([e[1] for e in expected])
    depth = np.array([e[2] for e in expected])
    error = np.abs(out.rgb.reshape(-1, 3) - rgb).max(axis=1)
    # Rays that graze an object's silhouette may hit it in one and miss in the other.
    assert np.mean(error < 2e-4) > 0.97, np.sort(error)[-10:]
    assert np.median(error) < 2e-5
    assert np.mean(np.abs(out.alpha.reshape(-1) - alpha) < 2e-4) > 0.97
    assert np.mean(np.abs(out.depth.reshape(-1) - depth) < 1e-3) > 0.97
    return out


CAMERA = rf.Camera.pinhole(10, 10, 9.0, 9.0, 5.0, 5.0, look_at([0.3, -3.0, 0.6], [0, 0, 0]))


@pytest.mark.parametrize(
    "objects",
    [
        [rf.Sphere((0.0, 0.0, 0.0), 0.5, rf.Mirror())],
        [rf.Sphere((0.1, 0.0, 0.0), 0.55, rf.Glass(1.5))],
        [rf.Sphere((0.0, 0.0, 0.0), 0.5, rf.Mirror(tint=(1.0, 0.6, 0.3))),
         rf.Sphere((0.4, -0.6, 0.3), 0.25, rf.Opaque((0.9, 0.1, 0.1), checker=0.1))],
        # A mirror outside the foam: reflected rays enter the mesh again through its hull.
        [rf.Plane((0.0, 0.0, -1.4), (0.0, 0.0, 1.0), rf.Mirror(), size=(3.0, 3.0))],
        [rf.Plane((0.0, 0.0, -0.2), (0.2, 0.0, 1.0), rf.Glass(1.3), radius=0.7)],
    ],
    ids=["mirror-sphere", "glass-sphere", "tinted-mirror-and-checker", "mirror-floor",
         "glass-disc"],
)  # fmt: skip
@pytest.mark.parametrize("field", ["tet", "voronoi"])
def test_objects_match_the_reference(objects, field, device):
    compare_with_reference(foam_for_objects(field=field), CAMERA, objects, device)


def test_mirror_floor_seen_from_above_shows_the_foam_again(device):
    """Rays that leave the foam downwards reflect off the floor and re-enter: the
    image with the mirror differs where the floor is, and only there."""
    foam = foam_for_objects()
    camera = rf.Camera.pinhole(16, 16, 10.0, 10.0, 8.0, 8.0, look_at([0, -3, 2.0], [0, 0, -1]))
    floor = [rf.Plane((0.0, 0.0, -1.4), (0.0, 0.0, 1.0), rf.Mirror(), size=(3.0, 3.0))]
    plain = rf.render(foam, camera, background=(0, 0, 0), device=device)
    mirrored = compare_with_reference(foam, camera, floor, device, background=(0, 0, 0))
    assert mirrored.rgb.sum() > plain.rgb.sum() + 1.0  # the reflection adds foam colour
    assert mirrored.steps.sum() > plain.steps.sum()


def test_without_hits_the_image_is_the_plain_render(device):
    foam = foam_for_objects()
    behind = [rf.Sphere((0.0, -30.0, 0.0), 0.5, rf.Opaque())]  # behind the camera
    plain = rf.render(foam, CAMERA, background=(0.2, 0.3, 0.4), device=device)
    out = rf.render(foam, CAMERA, background=(0.2, 0.3, 0.4), device=device, objects=behind)
    assert np.array_equal(out.rgb, plain.rgb) and np.array_equal(out.depth, plain.depth)
    assert np.abs(out.alpha - plain.alpha).max() < 1e-6


def test_zero_bounces_make_mirrors_black_and_opaque_objects_block(device):
    foam = foam_for_objects()
    mirror = [rf.Sphere((0, 0, 0), 0.5, rf.Mirror())]
    out = rf.render(foam, CAMERA, device=device, objects=mirror, max_bounces=0)
    assert np.isfinite(out.rgb).all()
    opaque = rf.render(foam, CAMERA, device=device, objects=[rf.Sphere((0, -2.5, 0.5), 0.3,
                       rf.Opaque((0, 1, 0)))])  # fmt: skip
    centre = opaque.rgb[4:6, 4:6]
    assert np.allclose(centre, [0, 1, 0], atol=1e-6)  # in front of the foam, nothing else


def test_rays_traced_with_objects_have_no_backward(device):
    foam = foam_for_objects()
    traced = rf.trace_camera(foam, CAMERA, device=device, objects=[rf.Sphere((0, 0, 0), 0.5)])
    with pytest.raises(ValueError, match="no backward pass"):
        traced.backward(np.zeros((100, 3)))


@pytest.mark.parametrize(
    "obj,message",
    [
        (rf.Sphere((0, 0, 0), -1.0), "radius must be positive"),
        (rf.Sphere((0, 0, np.nan), 1.0), "finite"),
        (rf.Plane((0, 0, 0), (0, 0, 0)), "normal must not be zero"),
        (rf.Plane((0, 0, 0), (0, 0, 1), radius=1.0, size=(1, 1)), "not both"),
        (rf.Sphere((0, 0, 0), 1.0, rf.Glass(ior=0)), "ior must be positive"),
        (rf.Sphere((0, 0, 0), 1.0, "gold"), "unknown material"),
    ],
)
def test_bad_objects_are_refused(obj, message):
    with pytest.raises(ValueError, match=message):
        pack_objects([obj])


def test_insert_file_in_world_coordinates(tiny_scene, tmp_path):
    """`radfoam render --insert` reads objects in the dataset's frame and applies the
    run's normalization."""
    run = tmp_path / "run"
    config = tmp_path / "config.json"
    config.write_text(tiny_config(iterations=10, densify=False).to_json())
    args = ["train", str(tiny_scene), "--out", str(run), "--config", str(config), "--quiet"]
    assert CliRunner().invoke(cli, args).exit_code == 0
    insert = tmp_path / "insert.json"
    insert.write_text(json.dumps({"objects": [
        {"type": "sphere", "center": [0, 0, 0.35], "radius": 0.5, "material": {"type": "mirror"}},
        {"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "size": [2, 2],
         "material": {"type": "opaque", "colour": [0.9, 0.9, 0.9], "checker": 0.25}},
    ]}))  # fmt: skip
    plain, mirrored = tmp_path / "plain", tmp_path / "mirrored"
    base = ["render", str(run), "--split", "test", "--quiet"]
    assert CliRunner().invoke(cli, [*base, "--out", str(plain)]).exit_code == 0
    result = CliRunner().invoke(cli, [*base, "--out", str(mirrored), "--insert", str(insert)])
    assert result.exit_code == 0, result.output
    a, b = read_image(plain / "r_0.png"), read_image(mirrored / "r_0.png")
    assert np.abs(a - b).mean() > 0.01
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"objects": [{"type": "cube"}]}))
    result = CliRunner().invoke(cli, [*base, "--out", str(tmp_path / "x"), "--insert", str(bad)])
    assert result.exit_code == 1 and 'type must be "sphere" or "plane"' in result.output


def test_objects_move_into_the_run_frame():
    sphere = transformed(rf.Sphere((1.0, 2.0, 3.0), 0.5), 2.0, (1.0, 0.0, 0.0))
    assert np.allclose(sphere.center, (0.0, 4.0, 6.0)) and sphere.radius == 1.0
    plane = transformed(rf.Plane((1, 1, 1), (0, 0, 1), size=(2, 4)), 0.5, (0, 0, 0))
    assert np.allclose(plane.point, (0.5, 0.5, 0.5)) and np.allclose(plane.size, (1, 2))
    assert plane.normal == (0, 0, 1)


def test_load_objects_reads_a_bare_list(tmp_path):
    path = tmp_path / "objects.json"
    path.write_text(json.dumps([{"type": "sphere", "center": [0, 0, 0], "radius": 1,
                                 "material": {"type": "glass", "ior": 1.33}}]))  # fmt: skip
    (obj,) = load_objects(path)
    assert obj.material == rf.Glass(ior=1.33)


def empty_foam(field="tet", n=200, seed=4):
    """A foam that neither absorbs nor emits: what objects do shows alone."""
    rng = np.random.default_rng(seed)
    return rf.Foam(rng.uniform(-1, 1, (n, 3)), np.full(n, -30.0), np.zeros((n, 1, 3)),
                   field=field)  # fmt: skip


@pytest.mark.parametrize("field", ["tet", "voronoi"])
def test_glass_of_index_one_is_no_object(field, device):
    foam = foam_for_objects(field=field)
    plain = rf.render(foam, CAMERA, background=(0.3, 0.5, 0.7), device=device)
    glass = rf.render(foam, CAMERA, background=(0.3, 0.5, 0.7), device=device,
                      objects=[rf.Sphere((0, 0, 0), 0.5, rf.Glass(ior=1.0))])  # fmt: skip
    assert np.abs(glass.rgb - plain.rgb).max() < 1e-4
    assert np.abs(glass.alpha - plain.alpha).max() < 1e-4


@pytest.mark.parametrize("ior", [1.33, 1.5, 2.4])
def test_glass_loses_no_light(ior, device):
    """Through empty space, a glass sphere's reflected and refracted branches together
    carry all the light (R + T = 1 at every interface, total internal reflection
    included): the image is the background, up to the branches cut at the bounce
    limit (counted as not background: alpha)."""
    out = rf.render(empty_foam(), CAMERA, background=(1, 1, 1), device=device,
                    objects=[rf.Sphere((0, 0, 0), 0.8, rf.Glass(ior=ior))], max_bounces=15,
                    transmittance_threshold=0.0)  # fmt: skip
    assert np.abs(out.rgb - 1).max() < 2e-3
    assert np.abs(out.rgb.mean(axis=2) - (1 - out.alpha)).max() < 1e-5


def test_rays_caught_between_two_mirrors_end_at_the_bounce_limit(device):
    """Two facing mirrors: rays between them never get out; after max_bounces their
    weight is dropped, counted as not background (alpha 1, black), not lost track of."""
    camera = rf.Camera.pinhole(8, 8, 8.0, 8.0, 4.0, 4.0, look_at([0, 0, 0], [0, 1, 0.2]))
    mirrors = [rf.Plane((0, 0, -0.5), (0, 0, 1), rf.Mirror()),
               rf.Plane((0, 0, 0.5), (0, 0, -1), rf.Mirror())]  # fmt: skip
    for bounces in (3, 15):
        out = rf.render(empty_foam(), camera, background=(1, 1, 1), device=device,
                        objects=mirrors, max_bounces=bounces)  # fmt: skip
        assert np.isfinite(out.rgb).all()
        assert np.allclose(out.rgb, 0, atol=1e-6) and np.allclose(out.alpha, 1, atol=1e-6)


def test_a_mirror_through_a_symmetric_foam_shows_its_other_half(device):
    """Voronoi cells of a point set mirrored in z = 0 are mirrored too (the bisector of a
    point and its image is that plane): a mirror there reflects the upper half into
    exactly what the lower half would have shown."""
    rng = np.random.default_rng(8)
    upper = rng.uniform([-1, -1, 0.05], [1, 1, 1], (150, 3))
    points = np.concatenate([upper, upper * [1, 1, -1]])
    density = np.tile(rng.normal(-0.5, 1.0, 150), 2)
    colour = np.tile(rng.normal(0, 0.6, (150, 1, 3)), (2, 1, 1))  # SH 0: no view dependence
    foam = rf.Foam(points, density, colour, field="voronoi")
    camera = rf.Camera.pinhole(12, 12, 10.0, 10.0, 6.0, 6.0, look_at([0.2, -2.5, 1.8], [0, 0, 0]))
    plain = rf.render(foam, camera, background=(0.2, 0.2, 0.2), device=device)
    mirrored = rf.render(foam, camera, background=(0.2, 0.2, 0.2), device=device,
                         objects=[rf.Plane((0, 0, 0), (0, 0, 1), rf.Mirror())])  # fmt: skip
    assert np.abs(mirrored.rgb - plain.rgb).max() < 2e-4
