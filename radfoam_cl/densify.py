"""Adaptive density control: statistics gathered on the device during training, and the
host's decisions from them: where to add points (split) and which to remove (prune).

Statistics per point, summed since the last densification (cl/tet_trace.cl,
``accumulate_point_stats``): the norm of its position gradient in each iteration (where
the model is wrong), the compositing weight it received (what it contributes) and the
number of iterations in which it received any.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class PointStats:
    """Per-point statistics on the device: float4 rows (error, weight, seen, 0)."""

    def __init__(self, device, n_points: int, values: np.ndarray | None = None):
        self.device = device
        self.load(np.zeros((n_points, 4), np.float32) if values is None else values)

    def load(self, values: np.ndarray) -> None:
        import pyopencl as cl

        values = np.ascontiguousarray(values, dtype=np.float32).reshape(-1, 4)
        self.n_points = len(values)
        flags = cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR
        host = values if len(values) else np.zeros((1, 4), np.float32)
        self.buffer = cl.Buffer(self.device.context, flags, hostbuf=host)

    def accumulate(self, foam) -> None:
        """Add the gradients of the last backward pass (the foam's gradient buffers)."""
        grads = foam.gradient_buffers(self.device)
        self.device.launch(
            self.device.kernel(
                "point_gradients", "accumulate_point_stats", SH_DEGREE=foam.sh_degree
            ),
            foam.n_points,
            np.int32(foam.n_points),
            grads["points"],
            grads["contribution"],
            self.buffer,
        )

    def read(self) -> np.ndarray:
        import pyopencl as cl

        values = np.empty((max(self.n_points, 1), 4), np.float32)
        cl.enqueue_copy(self.device.queue, values, self.buffer)
        self.device.queue.finish()
        return values[: self.n_points]

    def remap(self, source: np.ndarray) -> None:
        """Row i takes old row source[i] (-1: zeros)."""
        old = self.read()
        new = np.zeros((len(source), 4), np.float32)
        keep = source >= 0
        new[keep] = old[source[keep]]
        self.load(new)

    def reset(self, n_points: int) -> None:
        self.load(np.zeros((n_points, 4), np.float32))


@dataclass
class DensifyPlan:
    keep: np.ndarray  # (N,) bool over the current points
    new_points: np.ndarray  # (M, 3)
    new_density_raw: np.ndarray  # (M,)
    new_sh: np.ndarray  # (M, K, 3)

    @property
    def n_pruned(self) -> int:
        return int((~self.keep).sum())

    @property
    def n_added(self) -> int:
        return len(self.new_points)


def contribution_share(stats: np.ndarray, n_inner: int) -> np.ndarray:
    """Each point's received weight relative to the mean over the inner points."""
    weight = stats[:, 1].astype(np.float64)
    mean = weight[:n_inner].mean() if n_inner else 0.0
    return weight / mean if mean > 0 else np.zeros_like(weight)


def prune_mask(share: np.ndarray, adjacency, n_inner: int, threshold: float) -> np.ndarray:
    """True for points to keep. A point goes when its share and those of all its mesh
    neighbours (``adjacency``: CSR start, neighbours, DelaunayMesh.adjacency) are below
    ``threshold``: a negligible point next to a visible one may still shape the visible
    one's cells. The shell (rows from n_inner) always stays."""
    start, neighbours = adjacency
    low = share < threshold
    owner = np.repeat(np.arange(len(share)), np.diff(start))
    neighbour_max = np.zeros(len(share))
    np.maximum.at(neighbour_max, owner, share[neighbours])
    prune = low & (neighbour_max < threshold)
    prune[n_inner:] = False
    return ~prune


def count_to_add(current: int, target: int, remaining_steps: int) -> int:
    """Points to add now so that the inner count reaches ``target`` linearly over the
    remaining densification steps (this one included)."""
    return max(0, int(round((target - current) / max(remaining_steps, 1))))
