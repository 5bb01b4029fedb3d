"""Forward rendering: ray generation, start-tet finding and the tet traversal kernel."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .device import Device, as_float4, get_device
from .foam import Foam

DEFAULT_MAX_STEPS = 100_000


@dataclass(frozen=True)
class RenderConfig:
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    transmittance_threshold: float = 1e-4
    max_steps: int = DEFAULT_MAX_STEPS

    def __post_init__(self):
        if len(self.background) != 3 or not np.isfinite(self.background).all():
            raise ValueError(f"background must be three finite numbers, got {self.background}")
        if not 0.0 <= self.transmittance_threshold < 1.0:
            raise ValueError("transmittance_threshold must be in [0, 1)")
        if self.max_steps < 1:
            raise ValueError("max_steps must be >= 1")


@dataclass
class RenderOutput:
    rgb: np.ndarray  # (R, 3) or (H, W, 3)
    alpha: np.ndarray  # (R,) or (H, W)
    depth: np.ndarray  # (R,) or (H, W), expected termination distance (not / alpha)
    steps: np.ndarray  # (R,) or (H, W) int32, tets visited
    kernel_seconds: dict[str, float] = field(default_factory=dict)
    total_seconds: float = 0.0

    def reshape(self, height: int, width: int) -> RenderOutput:
        return RenderOutput(
            self.rgb.reshape(height, width, 3),
            self.alpha.reshape(height, width),
            self.depth.reshape(height, width),
            self.steps.reshape(height, width),
            self.kernel_seconds,
            self.total_seconds,
        )


def _event_seconds(event) -> float:
    if event is None:
        return 0.0
    event.wait()
    return (event.profile.end - event.profile.start) * 1e-9


def _trace(
    foam: Foam,
    device: Device,
    origins_buf,
    dirs_buf,
    inside_tet: np.ndarray,
    config: RenderConfig,
    hull_faces: np.ndarray | None = None,
) -> RenderOutput:
    """Trace prepared rays. ``hull_faces`` restricts the hull-entry search (default: all
    hull faces, which every ray may need)."""
    import pyopencl as cl

    ctx, queue = device.context, device.queue
    n_rays = len(inside_tet)
    buffers = foam.device_buffers(device)
    mf = cl.mem_flags
    timings = {}

    ev = device.launch(
        device.kernel("activations", "activate_density"),
        foam.n_points,
        np.int32(foam.n_points),
        buffers["density_raw"],
        buffers["sigma"],
    )
    timings["activate"] = _event_seconds(ev)

    inside_buf = cl.Buffer(
        ctx,
        mf.READ_ONLY | mf.COPY_HOST_PTR,
        hostbuf=np.ascontiguousarray(inside_tet, dtype=np.int32),
    )
    start_tet = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n_rays)
    start_face = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n_rays)
    defines = {"SH_DEGREE": foam.sh_degree}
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
        device.kernel("tet_trace", "hull_entry", **defines),
        n_rays,
        np.int32(n_rays),
        np.int32(n_hull),
        buffers["points"],
        buffers["tets"],
        hull_buf,
        origins_buf,
        dirs_buf,
        inside_buf,
        start_tet,
        start_face,
    )
    timings["hull_entry"] = _event_seconds(ev)

    rgba = np.empty((n_rays, 4), dtype=np.float32)
    depth = np.empty(n_rays, dtype=np.float32)
    steps = np.empty(n_rays, dtype=np.int32)
    rgba_buf = cl.Buffer(ctx, mf.WRITE_ONLY, size=rgba.nbytes)
    depth_buf = cl.Buffer(ctx, mf.WRITE_ONLY, size=depth.nbytes)
    steps_buf = cl.Buffer(ctx, mf.WRITE_ONLY, size=steps.nbytes)
    background = np.array([*config.background, 0.0], dtype=np.float32)
    ev = device.launch(
        device.kernel("tet_trace", "tet_trace_forward", **defines),
        n_rays,
        np.int32(n_rays),
        buffers["points"],
        buffers["sigma"],
        buffers["sh"],
        buffers["tets"],
        buffers["neighbors"],
        origins_buf,
        dirs_buf,
        start_tet,
        start_face,
        background,
        np.float32(config.transmittance_threshold),
        np.int32(config.max_steps),
        rgba_buf,
        depth_buf,
        steps_buf,
    )
    timings["trace"] = _event_seconds(ev)
    cl.enqueue_copy(queue, rgba, rgba_buf)
    cl.enqueue_copy(queue, depth, depth_buf)
    cl.enqueue_copy(queue, steps, steps_buf)
    queue.finish()
    return RenderOutput(rgba[:, :3].copy(), rgba[:, 3].copy(), depth, steps, timings)


def _config(background, transmittance_threshold, max_steps) -> RenderConfig:
    return RenderConfig(
        tuple(float(c) for c in background), float(transmittance_threshold), int(max_steps)
    )


def render_rays(
    foam: Foam,
    origins,
    directions,
    background=(0.0, 0.0, 0.0),
    transmittance_threshold: float = 1e-4,
    max_steps: int = DEFAULT_MAX_STEPS,
    device: Device | None = None,
) -> RenderOutput:
    """Render arbitrary rays. ``origins``, ``directions``: (R, 3); directions are
    normalized here. Returns rgb (R, 3), alpha (R,), depth (R,), steps (R,)."""
    start = time.perf_counter()
    config = _config(background, transmittance_threshold, max_steps)
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    if origins.ndim != 2 or origins.shape[1] != 3 or directions.shape != origins.shape:
        raise ValueError(
            f"origins and directions must both be (R, 3), got {origins.shape} "
            f"and {directions.shape}"
        )
    if not (np.isfinite(origins).all() and np.isfinite(directions).all()):
        raise ValueError("origins and directions must be finite")
    norms = np.linalg.norm(directions, axis=1, keepdims=True)
    if (norms == 0).any():
        raise ValueError(f"{int((norms == 0).sum())} ray direction(s) have zero length")
    n_rays = len(origins)
    if n_rays == 0:
        empty = np.zeros(0, dtype=np.float32)
        return RenderOutput(
            np.zeros((0, 3), np.float32), empty, empty.copy(), np.zeros(0, np.int32)
        )
    device = device or get_device()
    import pyopencl as cl

    mf = cl.mem_flags
    origins_buf = cl.Buffer(
        device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=as_float4(origins)
    )
    dirs_buf = cl.Buffer(
        device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=as_float4(directions / norms)
    )
    out = _trace(foam, device, origins_buf, dirs_buf, foam.mesh.locate(origins), config)
    out.total_seconds = time.perf_counter() - start
    return out


def camera_rays_on_device(camera: Camera, device: Device):
    """Device buffers of the camera's rays (origins, unit directions), one per pixel."""
    import pyopencl as cl

    if camera.model != "pinhole":
        raise ValueError(f"camera model {camera.model!r} has no ray kernel")
    mf = cl.mem_flags
    n = camera.n_pixels
    origins_buf = cl.Buffer(device.context, mf.READ_WRITE, size=16 * n)
    dirs_buf = cl.Buffer(device.context, mf.READ_WRITE, size=16 * n)
    c2w = cl.Buffer(
        device.context,
        mf.READ_ONLY | mf.COPY_HOST_PTR,
        hostbuf=np.ascontiguousarray(camera.c2w, dtype=np.float32),
    )
    intrinsics = np.array([camera.fx, camera.fy, camera.cx, camera.cy], dtype=np.float32)
    ev = device.launch(
        device.kernel("camera", "pinhole_rays"),
        n,
        np.int32(camera.width),
        np.int32(camera.height),
        intrinsics,
        c2w,
        origins_buf,
        dirs_buf,
    )
    return origins_buf, dirs_buf, _event_seconds(ev)


def front_facing_hull_faces(foam: Foam, eye: np.ndarray) -> np.ndarray:
    """Hull faces a ray from ``eye`` (outside the hull) could enter: those whose outer
    side faces it. A margin keeps faces whose plane passes (nearly) through the eye."""
    faces = foam.mesh.hull_faces
    points = foam.mesh.delaunay.points
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    normal = np.cross(b - a, c - a)  # outward
    side = np.einsum("ij,ij->i", normal, eye - a)
    scale = np.linalg.norm(normal, axis=1) * (np.linalg.norm(eye - a, axis=1) + 1.0)
    return faces[side > -1e-6 * scale]


def render(
    foam: Foam,
    camera: Camera,
    background=(0.0, 0.0, 0.0),
    transmittance_threshold: float = 1e-4,
    max_steps: int = DEFAULT_MAX_STEPS,
    device: Device | None = None,
) -> RenderOutput:
    """Render a camera's image; fields shaped (H, W, ...)."""
    start = time.perf_counter()
    config = _config(background, transmittance_threshold, max_steps)
    device = device or get_device()
    origins_buf, dirs_buf, ray_seconds = camera_rays_on_device(camera, device)
    # Every pixel shares the camera centre: one point location for the whole image.
    start_tet = int(foam.mesh.locate(camera.centre[None])[0])
    inside_tet = np.full(camera.n_pixels, start_tet, dtype=np.int32)
    hull_faces = front_facing_hull_faces(foam, camera.centre) if start_tet < 0 else None
    out = _trace(foam, device, origins_buf, dirs_buf, inside_tet, config, hull_faces)
    out.kernel_seconds["rays"] = ray_seconds
    out.total_seconds = time.perf_counter() - start
    return out.reshape(camera.height, camera.width)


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
        device.kernel("tet_trace", "eval_segment_integral", SH_DEGREE=0),
        len(a),
        np.int32(len(a)),
        a_buf,
        b_buf,
        out_buf,
    )
    cl.enqueue_copy(device.queue, out, out_buf)
    return out
