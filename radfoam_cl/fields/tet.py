"""The tet field (DESIGN.md section 4): density and SH interpolated linearly in each
Delaunay tet; a ray walks tet to tet through faces (cl/tet_trace.cl). A ray from
outside the mesh enters it through a hull face (the ``hull_entry`` kernel)."""

from __future__ import annotations

import numpy as np

from .base import Field


class TetField(Field):
    name = "tet"
    stage = "tet_trace"
    supports_objects = True

    def upload_topology(self, mesh, upload) -> dict:
        hull = mesh.hull_faces if len(mesh.hull_faces) else np.zeros((1, 4), np.int32)
        # (the tets themselves are uploaded for every field: Foam.device_buffers)
        return {"neighbors": upload(mesh.neighbors), "hull_faces": upload(hull)}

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
        points = mesh.delaunay.points
        a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
        normal = np.cross(b - a, c - a)  # outward
        side = np.einsum("ij,ij->i", normal, eye - a)
        scale = np.linalg.norm(normal, axis=1) * (np.linalg.norm(eye - a, axis=1) + 1.0)
        return faces[side > -1e-6 * scale]

    def start(self, foam, device, buffers, rays, located_buf, hull_faces, timings):
        import pyopencl as cl

        origins_buf, dirs_buf, n_rays = rays
        ctx, mf = device.context, cl.mem_flags
        start_tet = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n_rays)
        start_face = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n_rays)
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
            start_tet,
            start_face,
        )
        timings["hull_entry"] = device.event_seconds(ev)
        return [start_tet, start_face]

    def split(self, foam, error, n_inner, count, rng, shell=False):
        """Points uniform in tets drawn by error x size, values interpolated
        (densify.split_points)."""
        from ..densify import split_points

        return split_points(
            foam.points, foam.density_raw, foam.sh, foam.mesh.tets, error, n_inner, count, rng,
            shell_tets=shell,
        )  # fmt: skip
