"""Adam on the device (cl/adam.cl) with one learning-rate schedule per parameter group.

Groups: positions, density, SH DC, SH rest. Moments live next to the parameters on
the device; ``permute`` moves them with the points when a mesh rebuild reorders them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GROUPS = ("positions", "density", "sh_dc", "sh_rest")


@dataclass(frozen=True)
class Schedule:
    """Learning rate over iterations: linear warm-up from 0 over ``warmup`` iterations,
    then ``decay`` ("exponential", "cosine" or "constant") from ``start`` to ``end`` by
    iteration ``total``."""

    start: float
    end: float | None = None
    decay: str = "exponential"
    warmup: int = 0
    total: int = 1

    def __post_init__(self):
        if self.decay not in ("exponential", "cosine", "constant"):
            raise ValueError(f"unknown decay {self.decay!r}")
        if self.start < 0 or (self.end is not None and self.end < 0):
            raise ValueError("learning rates must be non-negative")
        if (
            self.decay == "exponential"
            and (self.end or self.start) > 0
            and (self.start == 0 or (self.end is not None and self.end == 0))
        ):
            raise ValueError("exponential decay needs positive start and end rates")

    def __call__(self, iteration: int) -> float:
        end = self.start if self.end is None else self.end
        fraction = min(max(iteration / max(self.total, 1), 0.0), 1.0)
        if self.decay == "constant" or self.start == end:
            lr = self.start
        elif self.decay == "cosine":
            lr = end + 0.5 * (self.start - end) * (1.0 + math.cos(math.pi * fraction))
        else:
            lr = self.start * (end / self.start) ** fraction
        if self.warmup > 0 and iteration < self.warmup:
            lr *= (iteration + 1) / self.warmup
        return float(lr)


@dataclass
class AdamState:
    """Host copy of the moments (for checkpoints and permutations)."""

    step: int
    moments: dict  # group buffer name -> (m, v) NumPy arrays


class Adam:
    """Adam over named device buffers: ``params`` maps a name to (param_buf, grad_buf,
    n_floats, row_length, head_length, head_group, tail_group[, relative_above[, decay[,
    row_scale]]]); ``relative_above`` > 0 scales the rate by max(1, param /
    relative_above), ``decay`` > 0 subtracts rate x decay per step beside the Adam step,
    ``row_scale`` (a device buffer of one float per row, or None) multiplies each row's
    rate (cl/adam.cl)."""

    def __init__(self, device, beta1: float = 0.9, beta2: float = 0.999, eps: float = 1e-15):
        self.device, self.beta1, self.beta2, self.eps = device, beta1, beta2, eps
        self.step_count = 0
        self._moments: dict[str, tuple] = {}

    def _moment_buffers(self, name: str, n_floats: int):
        import pyopencl as cl

        buffers = self._moments.get(name)
        if buffers is None or buffers[0].size != 4 * n_floats:
            ctx, rw = self.device.context, cl.mem_flags.READ_WRITE
            buffers = (cl.Buffer(ctx, rw, size=4 * n_floats), cl.Buffer(ctx, rw, size=4 * n_floats))
            for b in buffers:
                cl.enqueue_fill_buffer(self.device.queue, b, np.float32(0), 0, b.size)
            self._moments[name] = buffers
        return buffers

    def step(self, params: dict, learning_rates: dict[str, float]) -> None:
        self.step_count += 1
        t = self.step_count
        bias1 = 1.0 - self.beta1**t
        bias2 = 1.0 - self.beta2**t
        kernel = self.device.kernel("adam", "adam_step")
        for name, group in params.items():
            param, grad, n, row, head, head_group, tail_group = group[:7]
            relative_above = group[7] if len(group) > 7 else 0.0
            decay = group[8] if len(group) > 8 else 0.0
            row_scale = group[9] if len(group) > 9 else None
            if n >= 2**31:
                raise ValueError(f"{name}: {n} floats, more than a 32-bit index reaches")
            m, v = self._moment_buffers(name, n)
            self.device.launch(
                kernel,
                n,
                np.int32(n),
                np.int32(row),
                np.int32(head),
                param,
                grad,
                m,
                v,
                np.float32(learning_rates[head_group]),
                np.float32(learning_rates[tail_group]),
                np.float32(self.beta1),
                np.float32(self.beta2),
                np.float32(1.0 - self.beta1),
                np.float32(1.0 - self.beta2),
                np.float32(self.eps),
                np.float32(bias1),
                np.float32(bias2),
                np.float32(relative_above),
                np.float32(decay),
                np.uint32(0 if row == 1 else -(-(2**32) // row)),
                row_scale,
            )

    def moment_buffers(self, name: str, n_floats: int):
        """The (m, v) device buffers of parameter group ``name`` (made, zero, if new)."""
        return self._moment_buffers(name, n_floats)

    def state(self) -> AdamState:
        import pyopencl as cl

        moments = {}
        for name, (m_buf, v_buf) in self._moments.items():
            m = np.empty(m_buf.size // 4, dtype=np.float32)
            v = np.empty_like(m)
            cl.enqueue_copy(self.device.queue, m, m_buf)
            cl.enqueue_copy(self.device.queue, v, v_buf)
            moments[name] = (m, v)
        return AdamState(self.step_count, moments)

    def load_state(self, state: AdamState) -> None:
        import pyopencl as cl

        self.step_count = int(state.step)
        ctx, flags = self.device.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR
        self._moments = {
            name: (
                cl.Buffer(ctx, flags, hostbuf=np.ascontiguousarray(m, np.float32)),
                cl.Buffer(ctx, flags, hostbuf=np.ascontiguousarray(v, np.float32)),
            )
            for name, (m, v) in state.moments.items()
        }

    def remap(self, source_rows: dict[str, tuple[np.ndarray, int]]) -> None:
        """Move every moment row with its point: ``source_rows[name] = (index, row)``
        where new row i takes old row index[i] (-1: a new point, zero moments)."""
        state = self.state()
        for name, (m, v) in list(state.moments.items()):
            index, row = source_rows[name]
            state.moments[name] = (remap_rows(m, index, row), remap_rows(v, index, row))
        self.load_state(state)


def remap_rows(flat: np.ndarray, index: np.ndarray, row: int) -> np.ndarray:
    rows = flat.reshape(-1, row)
    out = np.zeros((len(index), row), dtype=flat.dtype)
    keep = index >= 0
    out[keep] = rows[index[keep]]
    return out.reshape(-1)
