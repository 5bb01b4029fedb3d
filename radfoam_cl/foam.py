"""The foam: points, their raw density and SH colour, and the mesh over them."""

from __future__ import annotations

import numpy as np

from .mesh import TetMesh, build_mesh

FIELDS = ("tet",)


def sh_degree_for(n_coeffs: int) -> int:
    degree = {1: 0, 4: 1, 9: 2, 16: 3}.get(n_coeffs)
    if degree is None:
        raise ValueError(
            f"sh must have K = (deg+1)^2 in {{1, 4, 9, 16}} coefficients, got {n_coeffs}"
        )
    return degree


class Foam:
    """A volumetric foam over exactly the given points (no bounding shell is added).

    points: (N, 3); density_raw: (N,), sigma = softplus(density_raw);
    sh: (N, K, 3) with K = (deg+1)^2, deg in 0..3; colour = max(0, 0.5 + sum Y_k sh_k).
    """

    def __init__(self, points, density_raw, sh, field: str = "tet"):
        if field not in FIELDS:
            raise ValueError(f"unknown field {field!r}; available: {', '.join(FIELDS)}")
        points = np.asarray(points)
        density_raw = np.asarray(density_raw)
        sh = np.asarray(sh)
        n = len(points)
        if density_raw.shape != (n,):
            raise ValueError(f"density_raw must have shape ({n},), got {density_raw.shape}")
        if sh.ndim != 3 or sh.shape[0] != n or sh.shape[2] != 3:
            raise ValueError(f"sh must have shape ({n}, K, 3), got {sh.shape}")
        self.sh_degree = sh_degree_for(sh.shape[1])
        for name, values in (("density_raw", density_raw), ("sh", sh)):
            if not np.isfinite(values).all():
                raise ValueError(f"{name} has non-finite values")
        self.field = field
        self.mesh: TetMesh = build_mesh(points)
        self.points = np.ascontiguousarray(points, dtype=np.float32)
        self.density_raw = np.ascontiguousarray(density_raw, dtype=np.float32)
        self.sh = np.ascontiguousarray(sh, dtype=np.float32)
        self._device_state: dict[int, dict] = {}

    @property
    def n_points(self) -> int:
        return len(self.points)

    def __repr__(self) -> str:
        return (
            f"Foam({self.n_points} points, {self.mesh.n_tets} tets, "
            f"SH degree {self.sh_degree}, field={self.field!r})"
        )

    def device_buffers(self, device) -> dict:
        """Read-only device copies of the foam, uploaded once per context."""
        import pyopencl as cl

        key = id(device.context)
        state = self._device_state.get(key)
        if state is None:
            from .device import as_float4

            flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
            ctx = device.context

            def upload(array):
                return cl.Buffer(ctx, flags, hostbuf=np.ascontiguousarray(array))

            state = {
                "points": upload(as_float4(self.points)),
                "density_raw": upload(self.density_raw),
                "sh": upload(self.sh.reshape(self.n_points, -1)),
                "tets": upload(self.mesh.tets),
                "neighbors": upload(self.mesh.neighbors),
                "hull_faces": upload(
                    self.mesh.hull_faces
                    if len(self.mesh.hull_faces)
                    else np.zeros((1, 4), np.int32)
                ),
                "sigma": cl.Buffer(ctx, cl.mem_flags.READ_WRITE, size=4 * self.n_points),
            }
            self._device_state[key] = state
        return state
