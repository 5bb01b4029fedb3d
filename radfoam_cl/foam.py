"""The foam: points, their raw density and SH colour, and the mesh over them (host
arrays); its copy on a device lives in foam_device.FoamOnDevice."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .fields import DEFAULT_FIELD, Field, field_for
from .fields.delaunay import DelaunayMesh, build_mesh

if TYPE_CHECKING:
    from .foam_device import FoamOnDevice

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

    def __init__(
        self, points, density_raw, sh, field: str = DEFAULT_FIELD, mesh: DelaunayMesh | None = None
    ):
        """``mesh``: reuse these tables instead of triangulating (the caller vouches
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
        self.mesh: DelaunayMesh = build_mesh(points) if mesh is None else mesh
        self.points = np.ascontiguousarray(points, dtype=np.float32)
        self.density_raw = np.ascontiguousarray(density_raw, dtype=np.float32)
        self.sh = np.ascontiguousarray(sh, dtype=np.float32)
        self._device_state: dict[int, FoamOnDevice] = {}  # per context: on()

    @property
    def n_points(self) -> int:
        return len(self.points)

    def __repr__(self) -> str:
        return (
            f"Foam({self.n_points} points, {self.field_model.describe(self.mesh)}, "
            f"SH degree {self.sh_degree}, field={self.field!r})"
        )

    def on(self, device) -> FoamOnDevice:
        """This foam's state on ``device``'s context (uploaded on first use)."""
        from .foam_device import FoamOnDevice

        key = id(device.context)
        state = self._device_state.get(key)
        if state is None:
            state = FoamOnDevice(self, device)
            self._device_state[key] = state
        return state

    # The device state's parts, by the names the renderer and trainer use.
    def device_buffers(self, device) -> dict:
        """Device copies of the parameters and topology (FoamOnDevice.buffers)."""
        return self.on(device).buffers

    def gradient_buffers(self, device) -> dict:
        return self.on(device).gradient_buffers()

    def zero_gradients(self, device) -> None:
        self.on(device).zero_gradients()

    def check_gradient_status(self, device) -> None:
        self.on(device).check_gradient_status()

    def read_gradients(self, device) -> Gradients:
        return self.on(device).read_gradients()

    def download(self, device) -> None:
        """Refresh the host arrays from the device (after training steps)."""
        self.points, self.density_raw, self.sh = self.on(device).read_parameters()
