"""The tet field (DESIGN.md section 4): density and SH interpolated linearly in each
Delaunay tet; a ray walks tet to tet through faces (cl/tet_trace.cl). A ray from
outside the mesh enters it through a hull face (the ``hull_entry`` kernel)."""

from __future__ import annotations

import numpy as np

from .base import Field
from .delaunay import canonical_tets

# locate_position's walk: steps before it gives up and tries every tet. A walk from the
# middle of a Delaunay mesh takes about the cube root of its tets times a few; one that
# circles (points moved since the build) is cut off here.
LOCATE_MAX_STEPS = 4096


class TetField(Field):
    name = "tet"
    stage = "tet_trace"
    supports_packets = True
    supports_objects = True

    def upload_topology(self, mesh, upload) -> dict:
        hull = mesh.hull_faces if len(mesh.hull_faces) else np.zeros((1, 4), np.int32)
        # (the tets themselves are uploaded for every field: Foam.device_buffers)
        return {"neighbors": upload(mesh.neighbors), "hull_faces": upload(hull)}

    def packet_topology(self, mesh, upload) -> dict:
        # One row per tet, its vertices then its neighbours: a packet step loads a lane's
        # row in one load where the two int4 arrays cost two and a lane-by-lane gather.
        rows = np.concatenate([mesh.tets, mesh.neighbors], axis=1).astype(np.int32)
        return {"tet_rows": upload(rows)}

    def packet_arguments(self, buffers: dict) -> list:
        return [buffers["tet_rows"]]

    def walk_arguments(self, buffers: dict) -> list:
        return [buffers["tets"], buffers["neighbors"]]

    def locate(self, mesh, positions: np.ndarray) -> np.ndarray:
        return mesh.locate(positions)

    def entry_faces(self, mesh, eye: np.ndarray) -> np.ndarray:
        """Hull faces a ray from ``eye`` (outside the hull) could enter: those whose
        outer side faces it. A margin keeps faces whose plane passes (nearly) through
        the eye. (A cube shows a camera at most three of its six sides, and the entry
        search's cost is per face.)"""
        faces = mesh.hull_faces
        points = mesh.points
        a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
        normal = np.cross(b - a, c - a)  # outward
        side = np.einsum("ij,ij->i", normal, eye - a)
        scale = np.linalg.norm(normal, axis=1) * (np.linalg.norm(eye - a, axis=1) + 1.0)
        return faces[side > -1e-6 * scale]

    def locate_on_device(self, foam, device, position, allocate):
        """cl/tet_trace.cl locate_position: a walk from the middle tet (a few hundred
        steps at most in a mesh of a million points), every tet tried where it fails."""
        import pyopencl as cl

        position = np.asarray(position, dtype=np.float64).reshape(3)
        buffers = foam.device_buffers(device)
        located = allocate("start.located", 4)
        n_tets = foam.mesh.n_tets
        device.launch(
            device.kernel(self.stage, "locate_position", SH_DEGREE=foam.sh_degree),
            1,
            cl.cltypes.make_float4(*position.astype(np.float32), 0.0),
            np.int32(n_tets // 2),
            np.int32(n_tets),
            np.int32(LOCATE_MAX_STEPS),
            buffers["points"],
            buffers["tets"],
            buffers["neighbors"],
            located,
            local_size=1,
        )
        return located

    def start(self, foam, device, buffers, rays, located_buf, hull_faces, timings, allocate=None,
              located_stride=1):  # fmt: skip
        import pyopencl as cl

        origins_buf, dirs_buf, n_rays = rays
        ctx, mf = device.context, cl.mem_flags
        if allocate is None:

            def allocate(name, nbytes):
                return cl.Buffer(ctx, mf.READ_WRITE, size=nbytes)

        start_tet = allocate("start.tet", 4 * n_rays)
        start_face = allocate("start.face", 4 * n_rays)
        if hull_faces is None:
            hull_buf, n_hull = buffers["hull_faces"], len(foam.mesh.hull_faces)
        else:
            n_hull = len(hull_faces)
            hull_buf = cl.Buffer(
                ctx,
                mf.READ_ONLY | mf.COPY_HOST_PTR,
                hostbuf=np.ascontiguousarray(hull_faces if n_hull else np.zeros((1, 4), np.int32)),
            )
        ev = device.launch(
            device.kernel(self.stage, "hull_entry", SH_DEGREE=foam.sh_degree),
            n_rays,
            np.int32(n_rays),
            np.int32(n_hull),
            buffers["points"],
            buffers["tets"],
            hull_buf,
            origins_buf,
            dirs_buf,
            located_buf,
            np.int32(located_stride),
            start_tet,
            start_face,
        )
        timings["hull_entry"] = device.event_seconds(ev)
        return [start_tet, start_face]

    def split(self, foam, error, n_inner, count, rng, shell=False):
        """Points uniform in tets drawn by error x size, values interpolated
        (split_points)."""
        return split_points(
            foam.points, foam.density_raw, foam.sh, foam.mesh.tets, error, n_inner, count, rng,
            shell_tets=shell,
        )  # fmt: skip


def split_points(
    points: np.ndarray,
    density_raw: np.ndarray,
    sh: np.ndarray,
    tets: np.ndarray,
    error: np.ndarray,
    n_inner: int,
    count: int,
    rng: np.random.Generator,
    shell_tets: bool = False,
):
    """``count`` new points, one each in distinct tets drawn with probability proportional
    to (mean vertex error) x (cell size, the cube root of its volume), at a uniformly
    random position in the tet; density and SH interpolated there. Tets touching the
    shell (the background) are split only with ``shell_tets``, their size counted as at
    most the largest inner tet's (they span the space out to the shell and would
    otherwise take every draw). The draw depends on the tets as a set (canonical_tets),
    not on their order."""
    k = sh.shape[1]
    empty = (np.zeros((0, 3)), np.zeros(0), np.zeros((0, k, 3)))
    if count <= 0 or len(tets) == 0:
        return empty
    tets = canonical_tets(tets)
    corners = points[tets].astype(np.float64)
    volume = np.abs(np.linalg.det(corners[:, 1:] - corners[:, :1])) / 6.0
    size = np.cbrt(volume)
    touches_shell = (tets >= n_inner).any(axis=1)
    if shell_tets:
        largest_inner = size[~touches_shell].max() if (~touches_shell).any() else size.max()
        size = np.minimum(size, largest_inner)
    else:
        size[touches_shell] = 0.0
    score = error[tets].mean(axis=1) * size
    candidates = np.nonzero(score > 0)[0]
    if len(candidates) == 0:
        return empty
    count = min(count, len(candidates))
    # Weighted sampling without replacement: the top-k of log(p) + Gumbel noise.
    keys = np.log(score[candidates]) + rng.gumbel(size=len(candidates))
    chosen = candidates[np.argpartition(-keys, count - 1)[:count]]
    chosen.sort()
    lam = rng.dirichlet(np.ones(4), size=count)
    ids = tets[chosen]
    new_points = np.einsum("nk,nkd->nd", lam, points[ids].astype(np.float64))
    new_density = np.einsum("nk,nk->n", lam, density_raw[ids].astype(np.float64))
    new_sh = np.einsum("nk,nkcd->ncd", lam, sh[ids].astype(np.float64))
    return new_points, new_density, new_sh
