"""The field seam: what a field (a way of turning the points' values into density and
colour along a ray) tells the rest of radfoam_cl. Both fields live on the points'
Delaunay tetrahedralization (radfoam_cl/fields/delaunay.py); they differ in which of its tables
the kernels walk, where a ray starts and how it starts there.

The renderer asks a Field for its kernels' stage, the topology arguments they take
after the points' own buffers, the start cell of each ray (and the kernels' start
arguments), and which topology arrays to upload. Nothing outside ``fields/`` decides
by a field's name."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class Field(ABC):
    #: the name users choose it by (TrainConfig.field, rf.Foam(..., field=...))
    name: str
    #: its kernels: cl/<stage>.cl holds <stage>_forward and <stage>_backward
    stage: str
    #: whether cl/<stage>.cl has <stage>_forward_objects (inserted mirrors and glass)
    supports_objects: bool = False
    #: whether cl/<stage>.cl has <stage>_forward_packet (LANES rays per work-item in
    #: vector lanes, built with -DLANES: the forward on CPU devices, Device.packet_lanes)
    supports_packets: bool = False

    def upload_mesh(self, mesh, upload) -> dict:
        """The Delaunay mesh itself, for every field: training checks its tets for
        inversions (the mesh, and the adjacency built from it, are then stale)."""
        return {"tets": upload(mesh.tets)}

    def count_inverted(self, foam, device, tolerance: float, counter) -> int:
        """How many of the mesh's tets the points' moves have inverted (below
        -tolerance x its rms edge^3); ``counter``: an int32 device buffer to count in."""
        import pyopencl as cl

        cl.enqueue_fill_buffer(device.queue, counter, np.int32(0), 0, 4)
        self._inversion_pass("count_inverted_tets", foam, device, tolerance, counter)
        count = np.zeros(1, dtype=np.int32)
        cl.enqueue_copy(device.queue, count, counter)
        return int(count[0])

    def mark_inverted(self, foam, device, tolerance: float, marked) -> None:
        """Set marked[i] = 1 (an int32 device buffer per point, not cleared here) for
        the vertices of the mesh's inverted tets (as count_inverted counts them)."""
        self._inversion_pass("mark_inverted_vertices", foam, device, tolerance, marked)

    @staticmethod
    def _inversion_pass(kernel: str, foam, device, tolerance: float, out) -> None:
        """cl/mesh.cl's ``kernel`` over the mesh's tets with the current positions."""
        buffers = foam.device_buffers(device)
        device.launch(
            device.kernel("mesh", kernel),
            foam.mesh.n_tets,
            np.int32(foam.mesh.n_tets),
            buffers["points"],
            buffers["tets"],
            np.float32(tolerance),
            out,
        )

    def describe(self, mesh) -> str:
        """What the foam's cells are, for repr: e.g. "81173 tets"."""
        return f"{mesh.n_tets} tets"

    @abstractmethod
    def upload_topology(self, mesh, upload) -> dict:
        """The device buffers of the topology the kernels walk: ``upload(array)``
        makes one; returns {name: buffer}, kept with the foam's buffers."""

    def packet_topology(self, mesh, upload) -> dict:
        """Topology buffers only the packet kernels read (FoamOnDevice.packet_buffers
        uploads them when a packet kernel first needs them); none by default."""
        return {}

    def packet_arguments(self, buffers: dict) -> list:
        """The packet_topology buffers, as the packet kernels take them after the
        vertex rows (rendering.TracedRays._packet_or_scalar)."""
        return []

    @abstractmethod
    def walk_arguments(self, buffers: dict) -> list:
        """The topology buffers the forward and backward kernels take after points,
        sigma and SH (in the kernels' order)."""

    @abstractmethod
    def locate(self, mesh, positions: np.ndarray) -> np.ndarray:
        """(P,) int32: per position, the cell a ray from there starts in (-1 where a
        ray must first enter the field from outside)."""

    def locate_on_device(self, foam, device, position: np.ndarray, allocate):
        """A device int32 [1] buffer that will hold the cell rays from ``position`` start
        in (-1 outside), found by a kernel queued now, so a training step neither waits
        nor works on the host for it; ``allocate(name, nbytes)`` as in Field.start.
        None where the field has no such kernel (the host's locate serves)."""
        return None

    def outside(self, located: int) -> bool:
        """Whether a camera located in ``located`` sees the field from outside."""
        return located < 0

    def entry_faces(self, mesh, eye: np.ndarray):
        """Where rays from ``eye``, outside the field, may enter it (a subset that
        Field.start searches; None: anywhere)."""
        return None

    @abstractmethod
    def start(
        self,
        foam,
        device,
        buffers: dict,
        rays,
        located_buf,
        entry_faces,
        timings,
        allocate=None,
        located_stride: int = 1,
    ):
        """The kernels' start arguments for rays (origins_buf, dirs_buf, n_rays) whose
        origins were located in ``located_buf`` (device int32 per ray; with
        ``located_stride`` 0 one for all of them, from locate_on_device): a list of
        buffers, [start cell] or [start cell, entry face]. ``entry_faces``: from
        entry_faces, or None; ``timings``: kernel seconds are added to it;
        ``allocate(name, nbytes)``: where new buffers come from (Device.scratch), None
        for fresh ones."""

    @abstractmethod
    def split(self, foam, error, n_inner: int, count: int, rng, shell: bool = False):
        """Densification's new points: ``count`` of them where ``error`` (per point) is
        large, each with density and SH for this field: (points [M, 3], density_raw
        [M], sh [M, K, 3]), float64. ``shell``: the cells touching the background shell
        may be split too (where the field has such a choice)."""
