"""Forward and backward launches: ray generation, where rays start, and the traversal
kernels of the foam's field (radfoam_cl/fields/ says which kernels and arguments)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .camera import Camera
from .device import Device, as_float4, get_device
from .fields.delaunay import check_coordinate_range
from .foam import FIXED_POINT_SCALE, Foam, Gradients

DEFAULT_MAX_STEPS = 100_000
# Work-items (packets of Device.packet_lanes rays) per work-group of the packet kernels.
# One: PoCL's pthread device hands each core a work-group at a time, and a training
# crop's few hundred packets in groups of 8 left a core idle at the end of each launch
# (rays differ in cost); session 28 (benchmarks/README.md, backward history item 14)
# measured one against 8 on a Zen 5: forward -7 to -10% (16 and 8 lanes), backward -8%
# at 16 lanes, -4% at 8.
PACKET_LOCAL_SIZE = 1
# Rays per work-item of the packet backward, as LANES-wide packets walked one after
# another: neighbouring packets share one gradient table, so the vertices their rays
# have in common are written out (64-bit atomic adds) once. 32 until session 28, when
# groups of 8 made longer items idle a core; in groups of one, 128 took another 7%
# off the backward at 16 lanes (15% with the group size) and 4% at 8 lanes (7%).
BACKWARD_RAYS_PER_ITEM = 128


def pass_seconds(kernel_seconds: dict, direction: str) -> float:
    """A pass's kernel time from kernel_seconds: the trace ("forward") or backward
    kernel, with the vertex rows packed before it on devices that walk packets
    (TracedRays._vertex_rows)."""
    kernel = "trace" if direction == "forward" else direction
    return kernel_seconds[kernel] + kernel_seconds.get(f"{direction}_vertex_rows", 0.0)


@dataclass(frozen=True)
class RenderConfig:
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    transmittance_threshold: float = 1e-4
    max_steps: int = DEFAULT_MAX_STEPS
    near: float = 0.0  # distance along each ray from which the field is composited

    def __post_init__(self):
        if len(self.background) != 3 or not np.isfinite(self.background).all():
            raise ValueError(f"background must be three finite numbers, got {self.background}")
        if not 0.0 <= self.transmittance_threshold < 1.0:
            raise ValueError("transmittance_threshold must be in [0, 1)")
        if self.max_steps < 1:
            raise ValueError("max_steps must be >= 1")
        if not (np.isfinite(self.near) and self.near >= 0.0):
            raise ValueError("near must be finite and >= 0")


@dataclass
class RenderOutput:
    rgb: np.ndarray  # (R, 3) or (H, W, 3)
    alpha: np.ndarray  # (R,) or (H, W)
    depth: np.ndarray  # (R,) or (H, W), expected termination distance (not / alpha)
    steps: np.ndarray  # (R,) or (H, W) int32, cells visited
    kernel_seconds: dict[str, float] = field(default_factory=dict)
    total_seconds: float = 0.0
    # (R,) or (H, W): sum_i T_i int w t^2, the second moment of the termination
    # distance (not / alpha); with depth, the spread the distortion regularizer measures.
    depth_sq: np.ndarray | None = None
    # (R, 2) or (H, W, 2), traced with depth quantiles only: the distances at which the
    # transmittance fell to the two levels asked for; NaN where the ray did not get there.
    quantile_depth: np.ndarray | None = None

    def reshape(self, height: int, width: int) -> RenderOutput:
        return RenderOutput(
            self.rgb.reshape(height, width, 3),
            self.alpha.reshape(height, width),
            self.depth.reshape(height, width),
            self.steps.reshape(height, width),
            self.kernel_seconds,
            self.total_seconds,
            None if self.depth_sq is None else self.depth_sq.reshape(height, width),
            None if self.quantile_depth is None else self.quantile_depth.reshape(height, width, 2),
        )


class TracedRays:
    """Rays traced on the device, with what the backward pass needs kept there.

    ``output()`` reads the forward result back; ``backward(grad_rgb, grad_alpha,
    grad_depth)`` returns the gradients of the loss with respect to the foam's
    parameters (see Gradients)."""

    def __init__(
        self,
        foam: Foam,
        device: Device,
        origins_buf,
        dirs_buf,
        start_args: list,
        n_rays: int,
        config: RenderConfig,
        timings: dict,
        scratch: bool = False,
    ):
        """``start_args``: where each ray's walk starts, the buffers the field's kernels
        take for it (Field.start). ``scratch``: the outputs live in the device's scratch
        buffers (Device.scratch), valid until the next scratch trace."""
        self.foam, self.device, self.config, self.n_rays = foam, device, config, n_rays
        self.origins_buf, self.dirs_buf = origins_buf, dirs_buf
        self.start_args = start_args
        self.kernel_seconds = timings
        self._scratch = scratch
        n = max(n_rays, 1)
        self.colour_buf = _buffer(device, "trace.colour", 16 * n, scratch)
        self.depth_buf = _buffer(device, "trace.depth", 4 * n, scratch)
        self.depth_sq_buf = _buffer(device, "trace.depth_sq", 4 * n, scratch)
        self.steps_buf = _buffer(device, "trace.steps", 4 * n, scratch)
        self._zero_bufs = {}  # made on first use (_zeros)
        self.with_objects = False  # traced with inserted objects: no backward pass
        # Traced with depth quantiles (forward(quantile_levels=...)): the levels [R]
        # float2 and the forward's D0, D1, sigma(D0), sigma(D1) [R] float4.
        self.quantile_levels_buf = None
        self.quantiles_buf = None
        # > 0: the rays are the pixels of windows this wide, row-major, whole bands of
        # TILE_ROWS rows of them (any rows after the last band in order): packet kernels
        # then walk TILE_ROWS x 4 tiles of pixels rather than runs of one row, and the
        # columns past the last whole tile after them (cl/tet_trace.cl packet_ray).
        # 0: any rays, in order.
        self.tile_width = 0

    def _zeros(self, floats_per_ray: int = 1):
        """Zero floats per ray (made once per width)."""
        import pyopencl as cl

        if floats_per_ray not in self._zero_bufs:
            size = 4 * floats_per_ray * max(self.n_rays, 1)
            buf = cl.Buffer(self.device.context, cl.mem_flags.READ_WRITE, size=size)
            cl.enqueue_fill_buffer(self.device.queue, buf, np.float32(0), 0, size)
            self._zero_bufs[floats_per_ray] = buf
        return self._zero_bufs[floats_per_ray]

    def _defines(self):
        defines = {"SH_DEGREE": self.foam.sh_degree}
        if self.quantile_levels_buf is not None:
            defines["DEPTH_QUANTILES"] = 1
        return defines

    def _use_quantile_levels(self, levels) -> None:
        """Trace the depth quantiles at ``levels``: (R, 2) transmittance levels in
        (0, 1), or a device buffer of R float2 (each pair is sorted, descending)."""
        import pyopencl as cl

        if not isinstance(levels, cl.Buffer):
            levels = np.asarray(levels, dtype=np.float64)
            if levels.shape != (self.n_rays, 2):
                raise ValueError(
                    f"depth_quantiles must have shape ({self.n_rays}, 2), got {levels.shape}"
                )
            if not (np.isfinite(levels).all() and (levels > 0).all() and (levels < 1).all()):
                raise ValueError("depth_quantiles must be transmittance levels in (0, 1)")
            host = np.ascontiguousarray(-np.sort(-levels, axis=1), dtype=np.float32)
            levels = cl.Buffer(
                self.device.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                hostbuf=host,
            )  # fmt: skip
        self.quantile_levels_buf = levels
        self.quantiles_buf = _buffer(
            self.device, "trace.quantiles", 16 * max(self.n_rays, 1), self._scratch
        )

    def _kernel(self, direction: str):
        stage = self.foam.field_model.stage
        return self.device.kernel(stage, f"{stage}_{direction}", **self._defines())

    def _foam_args(self):
        b = self.foam.device_buffers(self.device)
        return [b["points"], b["sigma"], b["sh"], *self.foam.field_model.walk_arguments(b)]

    def _start_args(self):
        """Where each ray starts, as the field's kernels take it (fields/)."""
        return self.start_args

    def forward_with_objects(self, objects, max_bounces: int = 8):
        """The forward pass with analytic objects inserted (radfoam_cl/objects.py): rays
        reflect off mirrors and split at glass, walking on from the cell of each hit.
        Render time only: such rays have no backward pass."""
        import pyopencl as cl

        from .objects import MAX_BOUNCES_LIMIT, pack_objects

        field = self.foam.field_model
        if not field.supports_objects:
            raise ValueError(f"the {field.name} field cannot render inserted objects")
        if not 0 <= int(max_bounces) <= MAX_BOUNCES_LIMIT:
            raise ValueError(f"max_bounces must be 0..{MAX_BOUNCES_LIMIT}, got {max_bounces}")
        packed = pack_objects(objects)
        device, foam = self.device, self.foam
        buffers = foam.device_buffers(device)
        objects_buf = cl.Buffer(
            device.context,
            cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
            hostbuf=packed if len(packed) else np.zeros((1, 4), np.float32),
        )
        extent = float(np.ptp(foam.points, axis=0).max()) if foam.n_points else 1.0
        ev = device.launch(
            device.kernel(
                field.stage, f"{field.stage}_forward_objects", WITH_OBJECTS=1, **self._defines()
            ),  # fmt: skip
            self.n_rays,
            *self._forward_inputs(),
            np.int32(len(foam.mesh.hull_faces) if "hull_faces" in buffers else 0),
            buffers.get("hull_faces", objects_buf),  # (a field without a hull ignores it)
            np.int32(len(objects)),
            objects_buf,
            np.int32(max_bounces),
            np.float32(1e-5 * max(extent, 1e-6)),
            *self._forward_outputs(),
        )
        self.kernel_seconds["trace"] = device.event_seconds(ev)
        self.with_objects = True

    def _forward_inputs(self) -> list:
        """The arguments both forward kernels start with (rays, foam, start, config)."""
        return [
            np.int32(self.n_rays),
            *self._foam_args(),
            self.origins_buf,
            self.dirs_buf,
            *self._start_args(),
            np.array([*self.config.background, 0.0], dtype=np.float32),
            np.float32(self.config.transmittance_threshold),
            np.int32(self.config.max_steps),
            np.float32(self.config.near),
        ]

    def _forward_outputs(self) -> list:
        return [self.colour_buf, self.depth_buf, self.depth_sq_buf, self.steps_buf]

    def forward(self, objects=None, max_bounces: int = 8, quantile_levels=None):
        """The forward pass; with ``objects`` (a non-empty list of rf.Sphere / rf.Plane),
        forward_with_objects. ``quantile_levels``: also find where each ray's
        transmittance falls to two levels (see _use_quantile_levels; output's
        quantile_depth), for the depth-quantile regularizer."""
        if objects:
            if quantile_levels is not None:
                raise ValueError("depth quantiles are not traced with inserted objects")
            return self.forward_with_objects(objects, max_bounces)
        quantile_args = []
        if quantile_levels is not None:
            self._use_quantile_levels(quantile_levels)
            quantile_args = [self.quantile_levels_buf, self.quantiles_buf]
        kernel, n_items, local_size, packet_args = self._packet_or_scalar("forward")
        ev = self.device.launch(
            kernel,
            n_items,
            *self._forward_inputs(),
            *self._forward_outputs(),
            *quantile_args,
            *packet_args,
            local_size=local_size,
        )
        self.kernel_seconds["trace"] = self.device.event_seconds(ev)

    def _packet_or_scalar(self, direction: str):
        """The kernel for ``direction``, its work-item count and work-group size: on a
        device that walks packets (Device.packet_lanes > 1) and a field that has them,
        LANES rays per work-item (<stage>_<direction>_packet; the backward's work-items
        walk BACKWARD_RAYS_PER_ITEM rays, a packet at a time) in work-groups of
        PACKET_LOCAL_SIZE (a training step's few thousand rays make only a few hundred
        packets, and larger groups leave a core idle at the end); the depth quantiles
        are traced by the scalar kernels only. The last item: the packet kernels' extra
        arguments (the vertex rows, _vertex_rows, the field's packet_arguments and the
        tile width, ``tile_width``)."""
        lanes = self.device.packet_lanes
        field = self.foam.field_model
        if lanes > 1 and field.supports_packets and self.quantile_levels_buf is None:
            per_item = max(1, BACKWARD_RAYS_PER_ITEM // lanes) if direction == "backward" else 1
            defines = {"LANES": lanes, **self._defines()}
            if per_item > 1:
                defines["BACKWARD_PACKETS"] = per_item
            kernel = self.device.kernel(field.stage, f"{field.stage}_{direction}_packet", **defines)
            local_size = self.device.local_size(kernel, PACKET_LOCAL_SIZE)
            extra = [
                self._vertex_rows(lanes, f"{direction}_vertex_rows"),
                *field.packet_arguments(self.foam.on(self.device).packet_buffers()),
                np.int32(self.tile_width),
            ]
            return kernel, -(-self.n_rays // (lanes * per_item)), local_size, extra
        return self._kernel(direction), self.n_rays, None, []

    def _vertex_rows(self, lanes: int, timing: str):
        """The foam's points, densities and SH coefficients packed into one row per point
        (cl/tet_trace.cl pack_vertex_rows) for the packet kernels' vertex loads, its
        kernel time under ``timing`` in kernel_seconds. Packed again before every
        packet launch (64 B per point at SH 1, 256 B at SH 3: ~1% of a launch in
        benchmarks/README.md's runs), so the row buffer is never stale and may be
        shared."""
        foam, device = self.foam, self.device
        values = 4 + 3 * (foam.sh_degree + 1) ** 2
        row = -(-values // lanes) * lanes
        rows = device.scratch("trace.vertex_rows", max(4 * row * foam.n_points, 4))
        b = foam.device_buffers(device)
        stage = foam.field_model.stage
        ev = device.launch(
            device.kernel(stage, "pack_vertex_rows", LANES=lanes, **self._defines()),
            foam.n_points,
            np.int32(foam.n_points),
            b["points"],
            b["sigma"],
            b["sh"],
            rows,
        )
        self.kernel_seconds[timing] = device.event_seconds(ev)
        return rows

    def output(self) -> RenderOutput:
        import pyopencl as cl

        queue = self.device.queue
        colour = np.empty((self.n_rays, 4), dtype=np.float32)
        depth = np.empty(self.n_rays, dtype=np.float32)
        depth_sq = np.empty(self.n_rays, dtype=np.float32)
        steps = np.empty(self.n_rays, dtype=np.int32)
        cl.enqueue_copy(queue, colour, self.colour_buf)
        cl.enqueue_copy(queue, depth, self.depth_buf)
        cl.enqueue_copy(queue, depth_sq, self.depth_sq_buf)
        cl.enqueue_copy(queue, steps, self.steps_buf)
        quantile_depth = None
        if self.quantiles_buf is not None:
            quantiles = np.empty((self.n_rays, 4), dtype=np.float32)
            cl.enqueue_copy(queue, quantiles, self.quantiles_buf)
            quantile_depth = np.where(quantiles[:, :2] < 0, np.nan, quantiles[:, :2])
        queue.finish()
        return RenderOutput(
            colour[:, :3].copy(),
            1.0 - colour[:, 3],
            depth,
            steps,
            dict(self.kernel_seconds),
            depth_sq=depth_sq,
            quantile_depth=quantile_depth,
        )

    def backward_device(
        self,
        grad_colour_buf,
        grad_depth_buf,
        grad_scale: float,
        check: bool = True,
        grad_depth_sq_buf=None,
        grad_quantile_buf=None,
        near_gradient_distance: float = 0.0,
    ) -> None:
        """Accumulate into the foam's device gradient buffers (zeroed first).
        ``near_gradient_distance`` rho > 0 scales each segment's gradients by
        min(1, (t / rho)^2), t its distance along the ray (cl/common.h
        near_gradient_scale: against floaters in front of the cameras; 0: exact).
        ``grad_colour_buf``: float4 [R] (dL/drgb, dL/dalpha); ``grad_depth_buf``: [R];
        ``grad_depth_sq_buf``: [R] dL/d(second moment of depth), None for zero;
        ``grad_scale`` brings the incoming values to order 1 (the fixed-point range).
        ``check=False`` defers the non-finite/overflow check (the status accumulates
        until the next ``foam.check_gradient_status``). ``grad_quantile_buf``: [R]
        float2 dL/d(the two quantile depths), None for zero (traced with quantiles)."""
        if self.with_objects:
            raise ValueError("rays traced with inserted objects have no backward pass")
        foam, device = self.foam, self.device
        grads = foam.gradient_buffers(device)
        foam.zero_gradients(device)
        if grad_depth_sq_buf is None:
            grad_depth_sq_buf = self._zeros()
        quantile_args = []
        if self.quantiles_buf is not None:
            if grad_quantile_buf is None:
                grad_quantile_buf = self._zeros(2)
            quantile_args = [self.quantiles_buf, grad_quantile_buf]
        elif grad_quantile_buf is not None:
            raise ValueError("a quantile depth gradient needs rays traced with depth quantiles")
        if not (np.isfinite(near_gradient_distance) and near_gradient_distance >= 0.0):
            raise ValueError("near_gradient_distance must be finite and >= 0")
        inv_near_gradient_sq = (
            1.0 / near_gradient_distance**2 if near_gradient_distance > 0.0 else 0.0
        )
        kernel, n_items, local_size, packet_args = self._packet_or_scalar("backward")
        ev = device.launch(
            kernel,
            n_items,
            np.int32(self.n_rays),
            *self._foam_args(),
            self.origins_buf,
            self.dirs_buf,
            *self._start_args(),
            np.float32(self.config.transmittance_threshold),
            np.int32(self.config.max_steps),
            np.float32(self.config.near),
            np.float32(inv_near_gradient_sq),
            self.colour_buf,
            self.depth_buf,
            self.depth_sq_buf,
            grad_colour_buf,
            grad_depth_buf,
            grad_depth_sq_buf,
            np.float32(grad_scale),
            grads["points_fx"],
            grads["sigma_fx"],
            grads["sh_fx"],
            grads["status"],
            *quantile_args,
            *packet_args,
            local_size=local_size,
        )
        self.kernel_seconds["backward"] = device.event_seconds(ev)
        unscale = np.float32(1.0 / (grad_scale * FIXED_POINT_SCALE))
        b = foam.device_buffers(device)
        ev = device.launch(
            device.kernel("point_gradients", "finalize_gradients", **self._defines()),
            foam.n_points,
            np.int32(foam.n_points),
            b["density_raw"],
            grads["points_fx"],
            grads["sigma_fx"],
            grads["sh_fx"],
            unscale,
            grads["points"],
            grads["density_raw"],
            grads["sh"],
            grads["contribution"],
        )
        self.kernel_seconds["finalize_gradients"] = device.event_seconds(ev)
        if check:
            foam.check_gradient_status(device)

    def backward(
        self, grad_rgb, grad_alpha=None, grad_depth=None, grad_depth_sq=None,
        grad_quantile_depth=None, near_gradient_distance: float = 0.0,
    ) -> Gradients:  # fmt: skip
        """Gradients of a loss given its gradients with respect to this trace's outputs
        (grad_rgb (R, 3), grad_alpha (R,), grad_depth (R,), grad_depth_sq (R,),
        grad_quantile_depth (R, 2) for rays traced with depth quantiles (ignored where a
        quantile was not reached); None means zero). ``near_gradient_distance``: see
        backward_device."""
        import pyopencl as cl

        n = self.n_rays
        grad_colour = np.zeros((n, 4), dtype=np.float32)
        grad_colour[:, :3] = _as_ray_array(grad_rgb, (n, 3), "grad_rgb")
        if grad_alpha is not None:
            grad_colour[:, 3] = _as_ray_array(grad_alpha, (n,), "grad_alpha")
        depth = np.zeros(n, dtype=np.float32)
        if grad_depth is not None:
            depth[:] = _as_ray_array(grad_depth, (n,), "grad_depth")
        depth_sq = np.zeros(n, dtype=np.float32)
        if grad_depth_sq is not None:
            depth_sq[:] = _as_ray_array(grad_depth_sq, (n,), "grad_depth_sq")
        quantile = None
        if grad_quantile_depth is not None:
            if self.quantiles_buf is None:
                raise ValueError("grad_quantile_depth needs rays traced with depth_quantiles")
            quantile = _as_ray_array(grad_quantile_depth, (n, 2), "grad_quantile_depth")
        if n == 0:
            return Gradients.zeros_like(self.foam)
        cotangents = (grad_colour, depth, depth_sq) + (() if quantile is None else (quantile,))
        largest = max(float(np.abs(x).max(initial=0.0)) for x in cotangents)
        largest = largest or 1.0  # zero cotangent: zero gradients, contributions still count
        mf = cl.mem_flags
        ctx = self.device.context
        colour_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=grad_colour)
        depth_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=depth)
        depth_sq_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=depth_sq)
        quantile_buf = None
        if quantile is not None:
            quantile_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=quantile)
        self.backward_device(
            colour_buf, depth_buf, 1.0 / largest, grad_depth_sq_buf=depth_sq_buf,
            grad_quantile_buf=quantile_buf, near_gradient_distance=near_gradient_distance,
        )  # fmt: skip
        return self.foam.read_gradients(self.device)


def _as_ray_array(values, shape, name) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {values.shape}")
    if not np.isfinite(values).all():
        raise FloatingPointError(f"{name} has non-finite values")
    return values.astype(np.float32)


def _buffer(device: Device, name: str, nbytes: int, scratch: bool):
    """A read-write device buffer: the device's scratch buffer ``name`` or a new one."""
    if scratch:
        return device.scratch(name, nbytes)
    import pyopencl as cl

    return cl.Buffer(device.context, cl.mem_flags.READ_WRITE, size=nbytes)


class SharedStart(NamedTuple):
    """Rays that all start where Field.locate_on_device found their shared origin."""

    buffer: object  # device int32 [1]
    n_rays: int


def locate_starts(foam: Foam, positions: np.ndarray) -> np.ndarray:
    """Per position, the cell a ray from it starts in (Field.locate)."""
    return foam.field_model.locate(foam.mesh, positions)


def _start_rays(
    foam: Foam,
    device: Device,
    origins_buf,
    dirs_buf,
    located,
    config: RenderConfig,
    entry_faces: np.ndarray | None = None,
    scratch: bool = False,
) -> TracedRays:
    """Activate the density, find every ray's start from ``located`` (locate_starts of
    its origin, or a SharedStart), and return the (not yet traced) rays.
    ``entry_faces`` restricts where rays from outside may enter the field
    (Field.entry_faces; default: anywhere)."""
    buffers = foam.device_buffers(device)
    timings = {}
    shared = isinstance(located, SharedStart)
    n_rays = located.n_rays if shared else len(located)
    ev = device.launch(
        device.kernel("activations", "activate_density"),
        foam.n_points,
        np.int32(foam.n_points),
        buffers["density_raw"],
        buffers["sigma"],
    )
    timings["activate"] = device.event_seconds(ev)

    if shared:
        located_buf, stride = located.buffer, 0
    else:
        located_buf, stride = _located_buffer(device, located, scratch), 1
    start_args = foam.field_model.start(
        foam, device, buffers, (origins_buf, dirs_buf, n_rays), located_buf, entry_faces, timings,
        allocate=device.scratch if scratch else None, located_stride=stride,
    )  # fmt: skip
    return TracedRays(
        foam, device, origins_buf, dirs_buf, start_args, n_rays, config, timings, scratch
    )


def _located_buffer(device: Device, located, scratch: bool):
    """A device copy of the host's located cell per ray."""
    import pyopencl as cl

    located = np.ascontiguousarray(located, dtype=np.int32)
    if not scratch:
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        return cl.Buffer(device.context, flags, hostbuf=located)
    buffer = device.scratch("trace.located", located.nbytes)
    if len(located) and (located == located[0]).all():
        # A camera's rays (a training step's): a fill is queued like a kernel, where
        # PoCL's write from host memory holds the host until the queue has run
        # (non-blocking or not), so it could not prepare the next step.
        cl.enqueue_fill_buffer(device.queue, buffer, located[0], 0, located.nbytes)
    else:
        cl.enqueue_copy(device.queue, buffer, located)
    return buffer


def _config(background, transmittance_threshold, max_steps, near=0.0) -> RenderConfig:
    return RenderConfig(
        tuple(float(c) for c in background),
        float(transmittance_threshold),
        int(max_steps),
        float(near),
    )


def _prepare_rays(foam, origins, directions, config, device):
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    if origins.ndim != 2 or origins.shape[1] != 3 or directions.shape != origins.shape:
        raise ValueError(
            f"origins and directions must both be (R, 3), got {origins.shape} "
            f"and {directions.shape}"
        )
    if not (np.isfinite(origins).all() and np.isfinite(directions).all()):
        raise ValueError("origins and directions must be finite")
    check_coordinate_range(origins, "ray origins")
    norms = np.linalg.norm(directions, axis=1, keepdims=True)
    if (norms == 0).any():
        raise ValueError(f"{int((norms == 0).sum())} ray direction(s) have zero length")
    if len(origins) == 0:
        raise ValueError("no rays to trace")
    import pyopencl as cl

    mf = cl.mem_flags
    origins_buf = cl.Buffer(
        device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=as_float4(origins)
    )
    dirs_buf = cl.Buffer(
        device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=as_float4(directions / norms)
    )
    return _start_rays(foam, device, origins_buf, dirs_buf, locate_starts(foam, origins), config)


def trace(
    foam: Foam,
    origins,
    directions,
    background=(0.0, 0.0, 0.0),
    transmittance_threshold: float = 1e-4,
    max_steps: int = DEFAULT_MAX_STEPS,
    device: Device | None = None,
    near: float = 0.0,
    depth_quantiles=None,
) -> TracedRays:
    """Differentiable render of arbitrary rays: ``fwd = trace(...)``; ``fwd.output()``
    is what render_rays returns, ``fwd.backward(grad_rgb, grad_alpha, grad_depth)`` the
    gradients with respect to the foam's points, density_raw and sh. ``near``: the
    distance along each ray from which the field is composited (0: from the origin).
    ``depth_quantiles``: (R, 2) transmittance levels in (0, 1); the output then has
    ``quantile_depth``, where each ray's transmittance fell to them, and ``backward``
    takes ``grad_quantile_depth`` (the depth-quantile regularizer)."""
    config = _config(background, transmittance_threshold, max_steps, near)
    device = device or get_device()
    traced = _prepare_rays(foam, origins, directions, config, device)
    traced.forward(quantile_levels=depth_quantiles)
    return traced


def render_rays(
    foam: Foam,
    origins,
    directions,
    background=(0.0, 0.0, 0.0),
    transmittance_threshold: float = 1e-4,
    max_steps: int = DEFAULT_MAX_STEPS,
    device: Device | None = None,
    near: float = 0.0,
    objects=None,
    max_bounces: int = 8,
) -> RenderOutput:
    """Render arbitrary rays. ``origins``, ``directions``: (R, 3); directions are
    normalized here; only the field beyond ``near`` along each ray is composited.
    ``objects``: rf.Sphere / rf.Plane inserted at render time (mirrors, glass, opaque;
    radfoam_cl/objects.py), in the foam's coordinates; ``max_bounces`` surfaces per ray.
    Returns rgb (R, 3), alpha (R,), depth (R,), steps (R,), depth_sq (R,); with objects,
    depth is along the primary ray up to its first object, and alpha is what is not
    background."""
    start = time.perf_counter()
    if len(np.asarray(origins)) == 0 and np.asarray(origins).ndim == 2:
        empty = np.zeros(0, dtype=np.float32)
        return RenderOutput(
            np.zeros((0, 3), np.float32),
            empty,
            empty.copy(),
            np.zeros(0, np.int32),
            depth_sq=empty.copy(),
        )
    config = _config(background, transmittance_threshold, max_steps, near)
    device = device or get_device()
    traced = _prepare_rays(foam, origins, directions, config, device)
    traced.forward(objects, max_bounces)
    out = traced.output()
    out.total_seconds = time.perf_counter() - start
    return out


def _ray_table_buffer(camera: Camera, device: Device):
    """The camera's ray table on the device, uploaded once per table and context
    (cameras sharing intrinsics share the table array)."""
    import pyopencl as cl

    from .device import as_float4

    cache = device.ray_tables
    key = id(camera.ray_table)
    entry = cache.get(key)
    if entry is None or entry[0] is not camera.ray_table:
        buf = cl.Buffer(
            device.context,
            cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
            hostbuf=as_float4(camera.ray_table),
        )
        entry = (camera.ray_table, buf)  # holding the array keeps its id unique
        cache[key] = entry
    return entry[1]


def camera_rays_on_device(camera: Camera, device: Device, window=None, scratch: bool = False):
    """Device buffers of the camera's rays (origins, unit directions), one per pixel of
    ``window`` = (x, y, width, height) (default: the whole image), row-major; in the
    device's scratch buffers with ``scratch``."""
    _, _, width, height = window or (0, 0, camera.width, camera.height)
    n = width * height
    origins_buf = _buffer(device, "trace.origins", 16 * n, scratch)
    dirs_buf = _buffer(device, "trace.dirs", 16 * n, scratch)
    ev = write_camera_rays(camera, device, window, origins_buf, dirs_buf, 0)
    return origins_buf, dirs_buf, device.event_seconds(ev)


def write_camera_rays(camera: Camera, device: Device, window, origins_buf, dirs_buf, first: int):
    """Launch the kernel writing the rays of ``window`` (default: the whole image) into
    rows ``first`` on of ``origins_buf`` and ``dirs_buf`` (float4). Returns its event."""
    import pyopencl as cl

    x0, y0, width, height = window or (0, 0, camera.width, camera.height)
    c2w = cl.Buffer(
        device.context,
        cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
        hostbuf=np.ascontiguousarray(camera.c2w, dtype=np.float32),
    )
    if camera.ray_table is not None:
        kernel = device.kernel("camera", "table_rays")
        model_args = [np.int32(camera.width), c2w, _ray_table_buffer(camera, device)]
    elif camera.model == "pinhole":
        kernel = device.kernel("camera", "pinhole_rays")
        intrinsics = np.array([camera.fx, camera.fy, camera.cx, camera.cy], dtype=np.float32)
        model_args = [intrinsics, c2w]
    else:
        raise ValueError(f"camera model {camera.model!r} has neither a ray kernel nor a table")
    offset = np.array([x0, y0], dtype=np.int32)
    return device.launch(
        kernel,
        width * height,
        np.int32(width),
        np.int32(height),
        offset,
        np.int32(first),
        *model_args,
        origins_buf,
        dirs_buf,
    )


def write_window_rays(cameras: list[Camera], windows: list, device: Device, origins_buf, dirs_buf):
    """The rays of window i of camera i after those of window i - 1 (trace_windows):
    one launch where all are pinhole windows of one size, else a launch per window."""
    import pyopencl as cl

    sizes = {(w, h) for _, _, w, h in windows}
    if len(sizes) > 1 or any(c.ray_table is not None or c.model != "pinhole" for c in cameras):
        start = 0
        for camera, window in zip(cameras, windows, strict=True):
            write_camera_rays(camera, device, window, origins_buf, dirs_buf, start)
            start += window[2] * window[3]
        return
    ((width, height),) = sizes
    mf = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR

    def upload(values, dtype):
        return cl.Buffer(device.context, mf, hostbuf=np.ascontiguousarray(values, dtype=dtype))

    device.launch(
        device.kernel("camera", "pinhole_window_rays"),
        len(windows) * width * height,
        np.int32(width),
        np.int32(height),
        np.int32(len(windows)),
        upload([(x0, y0) for x0, y0, _, _ in windows], np.int32),
        upload([(c.fx, c.fy, c.cx, c.cy) for c in cameras], np.float32),
        upload([c.c2w for c in cameras], np.float32),
        origins_buf,
        dirs_buf,
    )


def trace_camera(
    foam: Foam,
    camera: Camera,
    background=(0.0, 0.0, 0.0),
    transmittance_threshold: float = 1e-4,
    max_steps: int = DEFAULT_MAX_STEPS,
    device: Device | None = None,
    window=None,
    near: float = 0.0,
    objects=None,
    max_bounces: int = 8,
    scratch: bool = False,
    depth_quantiles=None,
    locate_on_device: bool = False,
) -> TracedRays:
    """trace() for a camera's pixels, or a ``window`` (x, y, w, h) of them; rays are
    generated on the device. ``near``: nothing nearer than this along a ray is seen.
    ``objects``, ``max_bounces``: as in render_rays (then there is no backward).
    ``scratch``: rays and results in the device's scratch buffers (Device.scratch:
    valid until the next scratch trace; the trainer's steps). ``depth_quantiles``: as in
    trace() (or a device buffer of float2 per ray). ``locate_on_device``: the start cell
    of the camera centre found by a kernel (Field.locate_on_device), where the field has
    one, instead of on the host: no host work for it (the trainer's steps)."""
    if not camera.is_central:
        raise ValueError(
            f"a {camera.model} camera's rays do not share an origin: render it with "
            "rf.render (or trace its camera.rays() with rf.trace)"
        )
    config = _config(background, transmittance_threshold, max_steps, near)
    device = device or get_device()
    origins_buf, dirs_buf, ray_seconds = camera_rays_on_device(camera, device, window, scratch)
    n_rays = camera.n_pixels if window is None else window[2] * window[3]
    # Every pixel shares the camera centre: one point location for the whole image.
    on_device = None
    if locate_on_device:

        def allocate(name, nbytes):
            return _buffer(device, name, nbytes, scratch)

        on_device = foam.field_model.locate_on_device(foam, device, camera.centre, allocate)
    if on_device is not None:
        # (A camera outside the field: its rays search every hull face for their entry.)
        located, entry = SharedStart(on_device, n_rays), None
    else:
        start = int(locate_starts(foam, camera.centre[None])[0])
        located = np.full(n_rays, start, dtype=np.int32)
        outside = foam.field_model.outside(start)
        entry = foam.field_model.entry_faces(foam.mesh, camera.centre) if outside else None
    traced = _start_rays(foam, device, origins_buf, dirs_buf, located, config, entry, scratch)
    traced.kernel_seconds["rays"] = ray_seconds
    _, _, width, height = (0, 0, camera.width, camera.height) if window is None else window
    traced.tile_width = window_tile_width([width], [height])
    traced.forward(objects, max_bounces, depth_quantiles)
    return traced


def trace_windows(
    foam: Foam,
    cameras: list[Camera],
    windows: list,
    background=(0.0, 0.0, 0.0),
    transmittance_threshold: float = 1e-4,
    max_steps: int = DEFAULT_MAX_STEPS,
    device: Device | None = None,
    near: float = 0.0,
    objects=None,
    max_bounces: int = 8,
    scratch: bool = False,
    depth_quantiles=None,
) -> TracedRays:
    """trace() for one window (x, y, w, h) of each camera, in one launch: the rays of
    window i follow those of window i - 1, each row-major (the trainer's patches of
    many views). ``near``, ``objects``, ``max_bounces``, ``scratch``, ``depth_quantiles``
    as in trace_camera."""

    if len(cameras) != len(windows) or not cameras:
        raise ValueError("trace_windows needs one window per camera, at least one")
    if not all(camera.is_central for camera in cameras):
        raise ValueError("trace_windows needs central cameras (rays from the camera centre)")
    config = _config(background, transmittance_threshold, max_steps, near)
    device = device or get_device()
    counts = [w * h for _, _, w, h in windows]
    n_rays = int(sum(counts))
    origins_buf = _buffer(device, "trace.origins", 16 * n_rays, scratch)
    dirs_buf = _buffer(device, "trace.dirs", 16 * n_rays, scratch)
    write_window_rays(cameras, windows, device, origins_buf, dirs_buf)
    # One point location per camera: its window's rays share its centre.
    starts = locate_starts(foam, np.array([c.centre for c in cameras]))
    located = np.repeat(np.asarray(starts, dtype=np.int32), counts)
    traced = _start_rays(foam, device, origins_buf, dirs_buf, located, config, scratch=scratch)
    traced.tile_width = window_tile_width([w for _, _, w, _ in windows], [h for *_, h in windows])
    traced.forward(objects, max_bounces, depth_quantiles)
    return traced


# Rows of a packet tile (cl/tet_trace.cl TILE_H for 16 lanes; 8 lanes use 2, which
# divides it): windows whose heights are multiples of it are whole bands of tiles.
TILE_ROWS = 4


def window_tile_width(widths: list[int], heights: list[int]) -> int:
    """TracedRays.tile_width for rays that are the pixels of windows of these sizes,
    one after another: their common width when every window but the last is a whole
    number of bands (the last may end in rows kept in order); else 0."""
    width = widths[0]
    if any(w != width for w in widths):
        return 0
    if any(h % TILE_ROWS for h in heights[:-1]):
        return 0
    return int(width)


def subpixel_offsets(samples: int, jitter=(0.5, 0.5)) -> list[tuple[float, float]]:
    """samples x samples stratified offsets (dx, dy) within a pixel, each at ``jitter``
    (fractions in [0, 1)) of its stratum; (0.5, 0.5): the strata's centres."""
    u, v = jitter
    return [
        ((i + u) / samples - 0.5, (j + v) / samples - 0.5)
        for j in range(samples)
        for i in range(samples)
    ]


def render(
    foam: Foam,
    camera: Camera,
    background=(0.0, 0.0, 0.0),
    transmittance_threshold: float = 1e-4,
    max_steps: int = DEFAULT_MAX_STEPS,
    device: Device | None = None,
    samples: int = 1,
    objects=None,
    max_bounces: int = 8,
) -> RenderOutput:
    """Render a camera's image (any model: pinhole, distorted COLMAP cameras, fisheye,
    equirect, orthographic); fields shaped (H, W, ...). ``objects``: mirrors, glass and
    opaque shapes inserted at render time, as in render_rays. ``samples``: each pixel the
    mean of samples x samples rays at stratified offsets over its area (pinhole
    cameras), as a box-filtered photograph; 1: one ray through the pixel centre.
    Depth is the expected termination distance along each pixel's ray, from its
    origin. Pixels a camera model does not cover (``camera.valid``) show the
    background with alpha 0."""
    start = time.perf_counter()
    if samples != 1 and camera.model != "pinhole":
        raise ValueError(f"samples > 1 needs a pinhole camera; this one is {camera.model!r}")
    if not camera.is_central:
        origins, directions = camera.rays()
        out = render_rays(
            foam, origins, directions, background, transmittance_threshold, max_steps, device,
            objects=objects, max_bounces=max_bounces,
        )  # fmt: skip
    elif samples == 1:
        out = trace_camera(
            foam, camera, background, transmittance_threshold, max_steps, device,
            objects=objects, max_bounces=max_bounces,
        ).output()  # fmt: skip
    else:
        offsets = subpixel_offsets(samples)
        window = (0, 0, camera.width, camera.height)
        traced = trace_windows(
            foam,
            [camera.shifted(dx, dy) for dx, dy in offsets],
            [window] * len(offsets),
            background,
            transmittance_threshold,
            max_steps,
            device,
            objects=objects,
            max_bounces=max_bounces,
        ).output()
        n = camera.n_pixels

        def mean(values):
            return values.reshape(len(offsets), n, *values.shape[1:]).mean(axis=0)

        out = RenderOutput(
            mean(traced.rgb),
            mean(traced.alpha),
            mean(traced.depth),
            traced.steps.reshape(len(offsets), n).sum(axis=0).astype(np.int32),
            traced.kernel_seconds,
            depth_sq=mean(traced.depth_sq),
        )
    if camera.valid is not None:
        _blank_uncovered(out, ~camera.valid, background)
    out.total_seconds = time.perf_counter() - start
    return out.reshape(camera.height, camera.width)


def _blank_uncovered(out: RenderOutput, uncovered: np.ndarray, background) -> None:
    out.rgb[uncovered] = np.asarray(background, np.float32)[:3]
    out.alpha[uncovered] = 0.0
    out.depth[uncovered] = 0.0
    out.steps[uncovered] = 0
    if out.depth_sq is not None:
        out.depth_sq[uncovered] = 0.0


def segment_integral(thickness_in, thickness_out, device: Device | None = None) -> np.ndarray:
    """The kernel's closed-form segment integral for arrays of (a, b): (n, 4) columns
    psi, 1 - psi, zeta, psi - zeta (DESIGN.md section 4.2). For tests and diagnostics."""
    import pyopencl as cl

    device = device or get_device()
    a = np.ascontiguousarray(thickness_in, dtype=np.float32).reshape(-1)
    b = np.ascontiguousarray(thickness_out, dtype=np.float32).reshape(-1)
    if a.shape != b.shape:
        raise ValueError("thickness_in and thickness_out must have the same shape")
    out = np.empty((len(a), 4), dtype=np.float32)
    if len(a) == 0:
        return out
    mf = cl.mem_flags
    a_buf = cl.Buffer(device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)
    b_buf = cl.Buffer(device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=b)
    out_buf = cl.Buffer(device.context, mf.WRITE_ONLY, size=out.nbytes)
    device.launch(
        device.kernel("segment_integral", "eval_segment_integral"),
        len(a),
        np.int32(len(a)),
        a_buf,
        b_buf,
        out_buf,
    )
    cl.enqueue_copy(device.queue, out, out_buf)
    return out
