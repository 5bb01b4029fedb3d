"""The foam: points, their raw density and SH colour, and the mesh over them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .fields import Field, field_for
from .mesh import TetMesh, build_mesh

# Gradients are summed on the device in fixed point with this many units per 1.0
# (FIXED_POINT_SCALE in cl/common.h).
FIXED_POINT_SCALE = 2.0**30


@dataclass
class Gradients:
    """dL/d(parameter), shaped like the foam's arrays; and, per point, the compositing
    weight it received (each segment's weight T(1 - zeta) given to the points whose
    values the segment used, as the field weighs them; summed over the points it is the
    sum of the rays' alphas)."""

    points: np.ndarray  # (N, 3)
    density_raw: np.ndarray  # (N,)
    sh: np.ndarray  # (N, K, 3)
    contribution: np.ndarray  # (N,)

    @classmethod
    def zeros_like(cls, foam) -> Gradients:
        return cls(
            np.zeros_like(foam.points),
            np.zeros_like(foam.density_raw),
            np.zeros_like(foam.sh),
            np.zeros_like(foam.density_raw),
        )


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

    def __init__(self, points, density_raw, sh, field: str = "tet", mesh: TetMesh | None = None):
        """``mesh``: reuse these tables instead of tetrahedralizing (the caller vouches
        that they belong to ``points``)."""
        self.field_model: Field = field_for(field)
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
        self.mesh: TetMesh = build_mesh(points) if mesh is None else mesh
        self.points = np.ascontiguousarray(points, dtype=np.float32)
        self.density_raw = np.ascontiguousarray(density_raw, dtype=np.float32)
        self.sh = np.ascontiguousarray(sh, dtype=np.float32)
        self._device_state: dict[int, dict] = {}

    @property
    def n_points(self) -> int:
        return len(self.points)

    def __repr__(self) -> str:
        return (
            f"Foam({self.n_points} points, {self.field_model.describe(self.mesh)}, "
            f"SH degree {self.sh_degree}, field={self.field!r})"
        )

    def device_buffers(self, device) -> dict:
        """Read-only device copies of the foam, uploaded once per context."""
        import pyopencl as cl

        key = id(device.context)
        state = self._device_state.get(key)
        if state is None:
            from .device import as_float4

            # Read-write: training updates the parameters in place on the device.
            flags = cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR
            ctx = device.context

            def upload(array):
                return cl.Buffer(ctx, flags, hostbuf=np.ascontiguousarray(array))

            state = {
                "points": upload(as_float4(self.points)),
                "density_raw": upload(self.density_raw),
                "sh": upload(self.sh.reshape(self.n_points, -1)),
                "sigma": cl.Buffer(ctx, cl.mem_flags.READ_WRITE, size=4 * self.n_points),
                **self.field_model.upload_mesh(self.mesh, upload),
                **self.field_model.upload_topology(self.mesh, upload),
            }
            self._device_state[key] = state
        return state

    def gradient_buffers(self, device) -> dict:
        """Device buffers the backward pass accumulates into (fixed point) and the float
        gradients it finalizes them to, allocated once per context."""
        import pyopencl as cl

        state = self.device_buffers(device)
        grads = state.get("grads")
        if grads is None:
            ctx, rw = device.context, cl.mem_flags.READ_WRITE
            n, k3 = self.n_points, self.sh.shape[1] * 3
            grads = {
                "points_fx": cl.Buffer(ctx, rw, size=8 * 4 * n),
                "sigma_fx": cl.Buffer(ctx, rw, size=8 * n),
                "sh_fx": cl.Buffer(ctx, rw, size=8 * k3 * n),
                "status": cl.Buffer(ctx, rw, size=8),  # zeroed after every check
                "points": cl.Buffer(ctx, rw, size=16 * n),
                "density_raw": cl.Buffer(ctx, rw, size=4 * n),
                "sh": cl.Buffer(ctx, rw, size=4 * k3 * n),
                "contribution": cl.Buffer(ctx, rw, size=4 * n),
            }
            cl.enqueue_fill_buffer(device.queue, grads["status"], np.int32(0), 0, 8)
            state["grads"] = grads
        return grads

    def zero_gradients(self, device) -> None:
        import pyopencl as cl

        grads = self.gradient_buffers(device)
        for name in ("points_fx", "sigma_fx", "sh_fx"):
            cl.enqueue_fill_buffer(device.queue, grads[name], np.int32(0), 0, grads[name].size)

    def check_gradient_status(self, device) -> None:
        """Raise if the backward pass met a non-finite or out-of-range contribution."""
        import pyopencl as cl

        status_buf = self.gradient_buffers(device)["status"]
        status = np.empty(2, dtype=np.int32)
        cl.enqueue_copy(device.queue, status, status_buf)
        cl.enqueue_fill_buffer(device.queue, status_buf, np.int32(0), 0, status_buf.size)
        if status[0]:
            raise FloatingPointError(
                f"backward pass produced {status[0]} non-finite gradient contribution(s)"
            )
        if status[1]:
            raise FloatingPointError(
                f"backward pass: {status[1]} gradient contribution(s) exceeded the "
                "fixed-point range"
            )

    def read_gradients(self, device) -> Gradients:
        import pyopencl as cl

        grads = self.gradient_buffers(device)
        points = np.empty((self.n_points, 4), dtype=np.float32)
        density = np.empty(self.n_points, dtype=np.float32)
        sh = np.empty(self.sh.shape, dtype=np.float32)
        contribution = np.empty(self.n_points, dtype=np.float32)
        cl.enqueue_copy(device.queue, points, grads["points"])
        cl.enqueue_copy(device.queue, density, grads["density_raw"])
        cl.enqueue_copy(device.queue, sh, grads["sh"])
        cl.enqueue_copy(device.queue, contribution, grads["contribution"])
        device.queue.finish()
        result = Gradients(points[:, :3].copy(), density, sh, contribution)
        for name in ("points", "density_raw", "sh", "contribution"):
            if not np.isfinite(getattr(result, name)).all():
                raise FloatingPointError(f"non-finite gradient of {name}")
        return result

    def download(self, device) -> None:
        """Refresh the host arrays from the device (after training steps)."""
        import pyopencl as cl

        state = self.device_buffers(device)
        points = np.empty((self.n_points, 4), dtype=np.float32)
        cl.enqueue_copy(device.queue, points, state["points"])
        cl.enqueue_copy(device.queue, self.density_raw, state["density_raw"])
        sh = np.empty((self.n_points, self.sh.shape[1] * 3), dtype=np.float32)
        cl.enqueue_copy(device.queue, sh, state["sh"])
        device.queue.finish()
        self.points = points[:, :3].copy()
        self.sh = sh.reshape(self.sh.shape)
