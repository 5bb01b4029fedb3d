"""The field seam (radfoam_cl/fields/): each field says which kernels, topology and
start the renderer uses; nothing else picks by a field's name."""

import numpy as np
import pytest
from conftest import random_foam

import radfoam_cl as rf
from radfoam_cl.fields import FIELD_NAMES, TetField, VoronoiField, field_for


def test_fields_are_found_by_name():
    assert FIELD_NAMES == ("tet", "voronoi")
    assert isinstance(field_for("tet"), TetField) and isinstance(field_for("voronoi"), VoronoiField)
    with pytest.raises(ValueError, match="unknown field 'cubes'; available: tet, voronoi"):
        field_for("cubes")


@pytest.mark.parametrize("name", FIELD_NAMES)
def test_each_field_uploads_what_its_kernels_walk(name, device, rng):
    foam = random_foam(rng, 120)
    foam = rf.Foam(foam.points, foam.density_raw, foam.sh, field=name)
    buffers = foam.device_buffers(device)
    walked = foam.field_model.walk_arguments(buffers)
    assert walked and all(any(b is v for v in buffers.values()) for b in walked)
    assert "tets" in buffers  # every field's mesh is checked for inversions


def test_only_the_tet_field_starts_outside(rng):
    foam = random_foam(rng, 120)
    eye = np.array([[5.0, 0.0, 0.0]])
    assert field_for("tet").locate(foam.mesh, eye)[0] == -1 and field_for("tet").outside(-1)
    nearest = field_for("voronoi").locate(foam.mesh, eye)[0]
    assert nearest >= 0 and not field_for("voronoi").outside(nearest)
    faces = field_for("tet").entry_faces(foam.mesh, eye[0])
    assert 0 < len(faces) < len(foam.mesh.hull_faces)
    assert field_for("voronoi").entry_faces(foam.mesh, eye[0]) is None
