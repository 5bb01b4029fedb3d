"""Training a foam from posed images, with the whole optimizer on the device.

Per iteration: one random crop of one training image is rendered, the loss and its
gradient image computed, the gradients back-propagated and Adam stepped. Parameters,
gradients and moments stay on the device; the host reads back the loss (and the
gradient/inversion status) every ``check_every`` iterations, and rebuilds the
Delaunay mesh on a schedule or when its cells invert.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .camera import focus_point  # noqa: F401 (re-exported)
from .clearance import CameraClearance, StereoFreeSpace
from .config import TrainConfig, load_config, load_config_values  # noqa: F401 (re-exported)
from .data.dataset import Dataset
from .data.images import block_means
from .densify import PointStats, contribution_share, count_to_add, prune_mask
from .device import Device, as_float4, get_device
from .fields.delaunay import DelaunayMesh, build_mesh, has_duplicates
from .foam import Foam
from .loss import DistortionLoss, PhotometricLoss, PixelSamples, QuantileLoss
from .optim import Adam
from .rendering import (
    RenderConfig,
    render_rays,
    subpixel_offsets,
    trace_camera,
    trace_windows,
)


def fibonacci_sphere(n: int, radius: float) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    return radius * np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def morton_order(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """Permutation sorting points along a Z-order curve (neighbours close in memory)."""
    from .fields.tetrahedralize import morton_codes

    return np.argsort(morton_codes(points, bits), kind="stable")


def reset_density_cap(points: np.ndarray, alpha: float) -> np.ndarray:
    """Raw density at which a cell of each point's nearest-neighbour spacing has opacity
    ``alpha`` across it: softplus^-1(-ln(1 - alpha) / spacing)."""
    points = np.asarray(points, dtype=np.float64)
    return density_cap(points, np.arange(len(points)), alpha)


def density_cap(points: np.ndarray, rows: np.ndarray, alpha: float) -> np.ndarray:
    """reset_density_cap of points[rows] alone, their spacing among all ``points``."""
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(points).query(points[rows], k=2)
    sigma = -np.log1p(-alpha) / np.maximum(distance[:, 1], 1e-12)
    return sigma + np.log(-np.expm1(-sigma))  # softplus^-1, stable for large sigma


def nearest_neighbour_distance(points: np.ndarray, n_query: int) -> np.ndarray:
    """(n_query,) distance from each of the first n_query points to the nearest other
    point of ``points``."""
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(points).query(points[:n_query], k=2)
    return distance[:, 1]


def camera_distances(points: np.ndarray, cameras) -> np.ndarray:
    """(N,) median distance from each point to the cameras' centres."""
    centres = np.array([c.centre for c in cameras])
    distances = np.empty(len(points))
    for start in range(0, len(points), 8192):  # (chunk, cameras) at a time
        chunk = np.asarray(points[start : start + 8192], dtype=np.float64)
        d = np.linalg.norm(chunk[:, None, :] - centres[None], axis=2)
        distances[start : start + 8192] = np.median(d, axis=1)
    return distances


def scene_extent(dataset: Dataset) -> float:
    """Radius (normalized frame) of what the cameras look at: at least their bounding
    radius (1), the median distance from the focus of their optical axes to the origin
    plus the cameras' distance to it, and, with SfM points, the 90th percentile of the
    points' distances from the origin."""
    focus, distance = focus_point(dataset.cameras)
    extent = max(1.0, float(np.linalg.norm(focus)) + distance)
    if dataset.points is not None and len(dataset.points) >= 10:
        extent = max(extent, float(np.percentile(np.linalg.norm(dataset.points, axis=1), 90)))
    return extent


def on_training_rays(
    cameras, n: int, near: float, far_radius: float, rng: np.random.Generator
) -> np.ndarray:
    """n points on the rays of random pixels of random cameras, at distances log-uniform
    from ``near`` to where each ray leaves the ball of radius ``far_radius`` (the point
    density then falls with distance as the pixels' footprint grows)."""
    which = rng.integers(len(cameras), size=n)
    out = np.empty((n, 3))
    for index in np.unique(which):
        rows = np.nonzero(which == index)[0]
        origins, directions = cameras[index].rays()
        pick = rng.integers(len(directions), size=len(rows))
        o, d = origins[pick], directions[pick]
        # Far end: |o + t d| = far_radius (cameras are inside that ball).
        od = np.einsum("ij,ij->i", o, d)
        far = -od + np.sqrt(np.maximum(od * od - np.einsum("ij,ij->i", o, o) + far_radius**2, 0))
        far = np.maximum(far, 2.0 * near)
        t = near * (far / near) ** rng.uniform(0, 1, len(rows))
        out[rows] = o + t[:, None] * d
    return out


# Fewer triangulated or stereo points than this are not worth their noise: random
# init instead.
MIN_SEED_POINTS = 10


def initial_foam(
    config: TrainConfig,
    dataset: Dataset,
    rng: np.random.Generator,
    seed_points: tuple[np.ndarray, np.ndarray] | None = None,
) -> Foam:
    """SfM points (their colours as the SH DC) plus ``init_random_points`` random ones
    when the dataset has SfM points, else ``init_points`` random points (a share in a
    ball around the cameras' focus, the rest on training rays); then the bounding shell
    (last ``shell_points`` rows). ``seed_points``: (P, 3) points and (P, 3) colours
    that stand in for the dataset's SfM points (triangulated ones: initial_points); the
    shell's radius still follows the dataset alone, as it does when a run resumes."""
    k = (config.sh_degree + 1) ** 2
    sfm_points, sfm_colours = seed_points or (dataset.points, dataset.point_colours)
    focus, distance = focus_point(dataset.cameras)
    shell_radius = config.shell_radius * scene_extent(dataset)

    def around_focus(n: int, draw_radius) -> np.ndarray:
        """n points at random directions from the focus; radii drawn after the
        directions (the order seeded runs depend on)."""
        direction = rng.normal(size=(n, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        return focus + direction * draw_radius()[:, None]

    def random_points(n: int) -> np.ndarray:
        n_rays = int(round(n * config.init_frustum_share))
        ball = around_focus(
            n - n_rays,
            lambda: (config.init_radius * distance) * rng.uniform(0, 1, n - n_rays) ** (1 / 3),
        )
        rays = on_training_rays(
            dataset.cameras, n_rays, config.init_near * distance, 0.9 * shell_radius, rng
        )
        return np.concatenate([ball, rays])

    if sfm_points is not None and len(sfm_points):
        # SfM points beyond the shell would be outside the background.
        usable = np.nonzero(np.linalg.norm(sfm_points, axis=1) < 0.9 * shell_radius)[0]
        take = usable[rng.choice(len(usable), min(config.init_points, len(usable)), replace=False)]
        inner = sfm_points[take] + rng.normal(0, 1e-3, (len(take), 3))
        colours = sfm_colours[take]
        n = max(config.init_random_points, config.init_points - len(take))
        if n:
            inner = np.concatenate([inner, random_points(n)])
            colours = np.concatenate([colours, np.full((n, 3), 0.5)])
    else:
        inner = random_points(config.init_points)
        colours = np.full((len(inner), 3), 0.5)
    if config.outer_points:
        n = config.outer_points
        low, high = np.log(config.init_radius * distance), np.log(0.9 * shell_radius)
        inner = np.concatenate([inner, around_focus(n, lambda: np.exp(rng.uniform(low, high, n)))])
        colours = np.concatenate([colours, np.full((n, 3), 0.5)])
    shell = fibonacci_sphere(config.shell_points, shell_radius)
    order = morton_order(inner)
    # The mesh is built from exactly the float32 positions the kernels see.
    points = np.concatenate([inner[order], shell]).astype(np.float32).astype(np.float64)
    density = np.concatenate(
        [np.full(len(inner), config.init_density), np.full(len(shell), config.shell_density)]
    )
    sh = np.zeros((len(points), k, 3))
    sh[: len(inner), 0] = (colours[order] - 0.5) / 0.28209479
    sh[: len(inner), 0] += rng.normal(0, 0.1, (len(inner), 3))
    mean_colour = np.mean([im.mean(axis=(0, 1)) for im in dataset.images], axis=0)
    sh[len(inner) :, 0] = (mean_colour - 0.5) / 0.28209479
    return Foam(points, density, sh, field=config.field)


def initial_points(
    config: TrainConfig, dataset: Dataset, tell=None, sweep=None
) -> tuple[np.ndarray, np.ndarray] | None:
    """(points, colours) that stand in for SfM points in a dataset without them:
    triangulated SIFT matches when ``config.init_triangulate`` asks for them
    (data/triangulate.py), else plane-sweep stereo points when ``config.init_stereo``
    does (data/stereo.py); None for the dataset's own points, or random init. None also
    where its cameras cannot be handled or too few points were found: the message says
    so. ``sweep``: a stereo_sweep of this config and dataset already run (the
    trainer's, for its free space), used rather than sweeping again."""
    tell = tell or (lambda message: None)
    if dataset.points is not None:
        return None
    if config.init_triangulate:
        return _triangulated_points(dataset, tell)
    if config.init_stereo:
        return _stereo_points(config, dataset, tell, sweep)
    return None


def _triangulated_points(dataset: Dataset, tell) -> tuple[np.ndarray, np.ndarray] | None:
    from .data.triangulate import triangulate, triangulation_problem

    problem = triangulation_problem(dataset)
    if problem:
        tell(f"note: random initial points: {problem}")
        return None
    found = triangulate(dataset, tell=tell)
    if len(found.points) < MIN_SEED_POINTS:
        tell(
            f"note: random initial points: triangulation found {len(found.points)} "
            "(too few feature matches between the views)"
        )
        return None
    tell(f"triangulated {len(found.points)} initial points in {found.seconds:.0f} s")
    return found.points, found.colours


def stereo_sweep(
    config: TrainConfig, dataset: Dataset, tell, purpose: str = "random initial points"
):
    """The plane-sweep stereo of ``dataset``'s training views (data/stereo.py
    StereoPoints, ``config.init_points`` points of them), or None where its cameras
    cannot be swept (the message, led by ``purpose``, says why)."""
    from .data.stereo import stereo_points, stereo_problem

    problem = stereo_problem(dataset)
    if problem:
        tell(f"note: {purpose}: {problem} for stereo")
        return None
    _, distance = focus_point(dataset.cameras)
    # The depths random init spreads its ray points over: from init_near (at least a
    # twentieth of the camera distance: the planes are uniform in inverse depth) to the
    # shell.
    near = max(config.init_near, 0.05) * distance
    far = 0.9 * config.shell_radius * scene_extent(dataset)
    if far <= near:
        tell(f"note: {purpose}: the shell ({far:.3g}) is nearer than init_near")
        return None
    return stereo_points(
        dataset, config.init_points, near, far, seed=config.seed, tell=tell,
        ground_planes=config.stereo_ground_planes,
    )  # fmt: skip


def _stereo_points(
    config: TrainConfig, dataset: Dataset, tell, sweep=None
) -> tuple[np.ndarray, np.ndarray] | None:
    found = sweep if sweep is not None else stereo_sweep(config, dataset, tell)
    if found is None:
        return None
    if len(found.points) < MIN_SEED_POINTS:
        tell(
            f"note: random initial points: stereo found {len(found.points)} "
            "(too little texture the views agree on)"
        )
        return None
    tell(
        f"stereo: {len(found.points)} initial points (of {found.candidates} consistent "
        f"pixels) in {found.seconds:.0f} s"
    )
    return found.points, found.colours


class Level(NamedTuple):
    """The training images at one resolution: cameras, device targets, host images."""

    cameras: list
    targets: list
    images: list


@dataclass
class PendingRebuild:
    """A scheduled rebuild under way on a host thread (TrainConfig.rebuild_lag): the
    mesh of every point's position at iteration ``started``."""

    started: int
    points: np.ndarray  # (N, 3) float32 positions at ``started``, inner points first


@dataclass
class TrainState:
    foam: Foam
    n_shell: int
    iteration: int
    adam: Adam
    rng: np.random.Generator
    mesh_points: np.ndarray  # positions the current mesh was built from
    log: list = field(default_factory=list)
    point_stats: np.ndarray | None = None  # (N, 4) densification statistics, host copy
    pending_rebuild: PendingRebuild | None = None  # checkpointed: a resume restarts it


class PreparedMesh(NamedTuple):
    """A rebuild's host work: the inner points' new (Morton) order and their mesh."""

    order: np.ndarray  # (n_inner,) old inner row of each new inner row
    points: np.ndarray  # (N, 3) float64 positions the mesh is built on, new order, shell last
    mesh: DelaunayMesh


def prepare_mesh(inner: np.ndarray, shell: np.ndarray) -> PreparedMesh:
    order = morton_order(np.asarray(inner, np.float64))
    all_points = np.concatenate([np.asarray(inner)[order], shell])
    # The mesh must be built from exactly the float32 positions the kernels see.
    points = _separate_duplicates(all_points.astype(np.float32).astype(np.float64))
    return PreparedMesh(order, points, build_mesh(points))


class MeshJob:
    """prepare_mesh on a daemon thread, so that an interrupted run exits without
    waiting for a triangulation nobody will use."""

    def __init__(self, inner: np.ndarray, shell: np.ndarray):
        self._result: PreparedMesh | None = None
        self._error: BaseException | None = None
        # CPU time of the thread: on a CPU device it is taken from the kernels' cores.
        self.cpu_seconds = 0.0
        self._done = threading.Event()
        thread = threading.Thread(
            target=self._run, args=(inner, shell), name="radfoam-mesh", daemon=True
        )
        thread.start()

    def _run(self, inner, shell) -> None:
        start = time.thread_time()
        try:
            self._result = prepare_mesh(inner, shell)
        except BaseException as exc:  # re-raised in the training thread by result()
            self._error = exc
        finally:
            self.cpu_seconds = time.thread_time() - start
            self._done.set()

    def done(self) -> bool:
        return self._done.is_set()

    def result(self) -> PreparedMesh:
        self._done.wait()
        if self._error is not None:
            raise self._error
        return self._result


class StageTimes:
    """The trainer's profiling hook: seconds and calls per stage ("forward", "loss",
    "backward", "adam" of each step; "rebuild" and "densify" on the host), the rays
    traced, and the last step's traced rays. With ``drain`` the device queue is
    finished around every stage so each one's time is its own (slower: the host waits);
    without it only the host stages wait, as they must anyway, and the per-step stages
    measure enqueue time."""

    HOST_STAGES = ("rebuild", "densify")

    def __init__(self, device: Device, drain: bool = False):
        self.device, self.drain = device, drain
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.rays = 0
        self.last_traced = None

    @contextlib.contextmanager
    def stage(self, name: str):
        drain = self.drain or name in self.HOST_STAGES
        if drain:
            self.device.queue.finish()
        start = time.perf_counter()
        yield
        if drain:
            self.device.queue.finish()
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start
        self.calls[name] = self.calls.get(name, 0) + 1

    def traced(self, traced) -> None:
        self.rays += traced.n_rays
        self.last_traced = traced

    def host_seconds(self) -> float:
        return sum(self.seconds.get(name, 0.0) for name in self.HOST_STAGES)


class Trainer:
    def __init__(
        self,
        config: TrainConfig,
        dataset: Dataset,
        device: Device | None = None,
        state: TrainState | None = None,
        profiler: StageTimes | None = None,
        tell=None,
    ):
        """``profiler``: a StageTimes (or anything with its two methods) that times each
        stage of every step and the host's mesh work, and counts the traced rays.
        ``tell``: called with a one-line message for each stage of a new run's set-up
        that takes a while (triangulating or sweeping initial points)."""
        import pyopencl as cl

        self.config, self.dataset = config, dataset
        self.profiler = profiler
        self.device = device or get_device()
        if len(dataset) == 0:
            raise ValueError("the training split has no images")
        # The sweep for the stereo free space, run again when a run resumes (it is
        # deterministic); a new run's stereo initial points come from the same sweep.
        self.sweep = None
        if config.stereo_free_space:
            self.sweep = stereo_sweep(
                config, dataset, tell or (lambda message: None), "no stereo free space"
            )
        if state is None:
            rng = np.random.default_rng(config.seed)
            seed_points = initial_points(config, dataset, tell, self.sweep)
            foam = initial_foam(config, dataset, rng, seed_points)
            state = TrainState(
                foam,
                config.shell_points,
                0,
                Adam(self.device, eps=config.adam_eps),
                rng,
                foam.points.astype(np.float64),
            )
        self.state = state
        self.stats = PointStats(self.device, state.foam.n_points, state.point_stats)
        self.densify_steps = config.densify_steps()
        self.freeze_at = config.freeze_iteration()
        self.rebuild_at = config.rebuild_iterations()
        self.schedules = config.schedules()
        self.loss = PhotometricLoss(self.device, config.ssim_weight, config.photometric)
        self.distortion = DistortionLoss(self.device, config.distortion_eps)
        self.quantiles = QuantileLoss(self.device)
        self.samples = PixelSamples(self.device)
        self.shell_radius = config.shell_radius * scene_extent(dataset)
        if config.pixel_samples > 1 or config.pixel_jitter:
            if config.distortion_weight > 0 or config.quantile_weight > 0 or config.patch_size > 0:
                raise ValueError(
                    "pixel_samples / pixel_jitter do not combine with distortion_weight, "
                    "quantile_weight or patch_size yet"
                )
            if any(c.ray_table is not None for c in dataset.cameras):
                raise ValueError("pixel_samples / pixel_jitter need pinhole cameras")
        ctx, ro = self.device.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR

        def upload(images):
            return [cl.Buffer(ctx, ro, hostbuf=as_float4(im.reshape(-1, 3))) for im in images]

        self.targets = upload(dataset.images)
        self.full = Level(dataset.cameras, self.targets, dataset.images)
        # Coarsest first: coarse[k] is at 1 / 2^(coarse_levels - k) resolution.
        self.coarse = []
        if config.coarse_until > 0:
            level = list(zip(dataset.cameras, dataset.images, strict=True))
            for _ in range(config.coarse_levels):
                level = [half_resolution(c, im) for c, im in level]
                cameras, images = zip(*level, strict=True)
                self.coarse.insert(0, Level(list(cameras), upload(images), list(images)))
        self.patch_target = None  # device buffer of the stacked patch targets
        # Rays per step: a crop, an image, or patches (up to ~crop_size^2 + a patch).
        largest = max(max(c.n_pixels for c in dataset.cameras), 2 * config.crop_size**2)
        largest *= config.pixel_samples**2
        self.zero_depth = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, size=4 * largest)
        cl.enqueue_fill_buffer(
            self.device.queue, self.zero_depth, np.float32(0), 0, self.zero_depth.size
        )
        self.inverted = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, size=4)
        self._mesh_points = None  # (mesh_points, its device copy, marks): restore_inverted
        self._mesh_job: MeshJob | None = None  # the thread of state.pending_rebuild
        # Threads not yet counted in mesh_thread_seconds, and the CPU time of those counted.
        self._mesh_jobs: list[MeshJob] = []
        self._mesh_job_seconds = 0.0
        if state.pending_rebuild is not None:  # resumed from a checkpoint taken meanwhile
            self._start_mesh_job(state.pending_rebuild)
        camera_distance = focus_point(dataset.cameras)[1]  # train_near's unit, and this one's
        self.render_config = RenderConfig(
            (0.0, 0.0, 0.0),
            config.transmittance_threshold,
            config.max_steps,
            config.train_near * camera_distance,
        )
        self.near_gradient_distance = config.near_gradient_distance * camera_distance
        self.timings: dict[str, float] = {}
        self._position_scale = None  # device buffer (n_inner,) or None
        self._refresh_position_scale()
        depth = config.camera_clearance * camera_distance
        # The space whose points are capped and frozen (TrainConfig.camera_clearance,
        # stereo_free_space): masks of the inner points, each refreshed per mesh.
        self._clearance = []
        if depth > 0:
            self._clearance.append(CameraClearance(dataset.cameras, depth))
        if self.sweep is not None and self.sweep.depth_views:
            self._clearance.append(
                StereoFreeSpace(self.sweep.depth_views, self.sweep.inverse_depth_step)
            )
        self._density_scale = None  # device buffer (n_points,) or None
        self.cleared_points = 0  # inner points capped by self._clearance, at the last mesh
        self._refresh_clearance()

    def _refresh_position_scale(self) -> None:
        """The per-point position step multipliers for the current mesh
        (TrainConfig.position_step_by_spacing)."""
        import pyopencl as cl

        if not self.config.position_step_by_spacing:
            return
        foam = self.state.foam
        scale = spacing_scale(
            self.state.mesh_points, foam.n_points - self.state.n_shell,
            *self.config.position_step_clip,
        )  # fmt: skip
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        self._position_scale = cl.Buffer(self.device.context, flags, hostbuf=scale)

    def _refresh_clearance(self) -> None:
        """Cap and freeze the density of the inner points in the cameras' free space
        (TrainConfig.camera_clearance, stereo_free_space), on the device, for the
        current mesh."""
        import pyopencl as cl

        if not self._clearance:
            return
        foam, queue = self.state.foam, self.device.queue
        n_inner = foam.n_points - self.state.n_shell
        # The positions the mesh was built on (checkpointed): a resumed run clears what
        # the uninterrupted one did.
        inner = np.asarray(self.state.mesh_points[:n_inner], dtype=np.float64)
        cleared = np.zeros(n_inner, dtype=bool)
        for space in self._clearance:
            cleared |= space.mask(inner)
        near = np.nonzero(cleared)[0]
        scale = np.ones(foam.n_points, dtype=np.float32)
        scale[near] = 0.0
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        self._density_scale = cl.Buffer(self.device.context, flags, hostbuf=scale)
        self.cleared_points = len(near)
        if len(near) == 0:
            return
        buffer = foam.device_buffers(self.device)["density_raw"]
        density = np.empty(foam.n_points, dtype=np.float32)
        cl.enqueue_copy(queue, density, buffer)
        cap = density_cap(inner, near, self.config.density_reset_alpha)
        density[near] = np.minimum(density[near], cap)
        cl.enqueue_copy(queue, buffer, density)

    # -- one iteration ---------------------------------------------------------------
    def _window(self, camera, size: int | None = None):
        size = self.config.crop_size if size is None else size
        if size == 0 or (size >= camera.width and size >= camera.height):
            return (0, 0, camera.width, camera.height)
        w, h = min(size, camera.width), min(size, camera.height)
        rng = self.state.rng
        return (
            int(rng.integers(0, camera.width - w + 1)),
            int(rng.integers(0, camera.height - h + 1)),
            w,
            h,
        )

    def _param_groups(self):
        foam, n_inner = self.state.foam, self.state.foam.n_points - self.state.n_shell
        b, g = foam.device_buffers(self.device), foam.gradient_buffers(self.device)
        k3 = foam.sh.shape[1] * 3
        groups = {
            # The shell stays put: only the inner points' rows are stepped.
            "points": (
                b["points"],
                g["points"],
                4 * n_inner,
                4,
                4,
                "positions",
                "positions",
                0.0,
                0.0,
                self._position_scale,
            ),
            "density": (
                b["density_raw"],
                g["density_raw"],
                foam.n_points,
                1,
                1,
                "density",
                "density",
                self.config.density_relative_above,
                self.config.density_decay,
                self._density_scale,
            ),
            "sh": (b["sh"], g["sh"], foam.n_points * k3, k3, 3, "sh_dc", "sh_rest"),
        }
        if self.state.iteration >= self.freeze_at:
            del groups["points"]  # TrainConfig.freeze_positions
        return groups

    def trace_window(self, camera, window, background=None):
        cfg = self.render_config
        return trace_camera(
            self.state.foam,
            camera,
            cfg.background if background is None else background,
            cfg.transmittance_threshold,
            cfg.max_steps,
            self.device,
            window,
            cfg.near,
            scratch=True,
            depth_quantiles=self._quantile_levels(window[2] * window[3]),
            locate_on_device=True,
        )

    def _quantile_weight(self) -> float:
        """This step's depth-quantile weight: ramped in over the first half of the run."""
        fraction = self.state.iteration / max(self.config.iterations, 1)
        return self.config.quantile_weight * min(2.0 * fraction, 1.0)

    def _quantile_levels(self, n_rays: int):
        """This step's transmittance levels for the depth quantiles, or None when the
        regularizer is off (a seed per run and iteration: resumes draw the same)."""
        if self.config.quantile_weight <= 0:
            return None
        seed = (self.config.seed * 0x9E3779B1 + self.state.iteration) & 0xFFFFFFFF
        return self.quantiles.levels(n_rays, seed)

    def _level(self) -> Level:
        """The resolution this iteration trains on."""
        if self.coarse:
            fraction = self.state.iteration / (self.config.coarse_until * self.config.iterations)
            if fraction < 1.0:
                return self.coarse[int(fraction * len(self.coarse))]
        return self.full

    def _patch_side(self, level: Level) -> int:
        """Side of this level's patches; 0: train on one crop (patches off, or a crop no
        larger than one patch)."""
        size, crop = self.config.patch_size, self.config.crop_size
        if size == 0 or crop == 0 or size >= crop:
            return 0
        return min(size, *(min(c.width, c.height) for c in level.cameras))

    def _trace_patches(self, level: Level, side: int, background):
        """crop_size^2 rays as side x side patches of random views, stacked in rows;
        their targets gathered into one buffer. Returns (traced, targets buffer, views,
        windows)."""
        import pyopencl as cl

        state = self.state
        count = max(1, round(self.config.crop_size**2 / side**2))
        # Distinct views; every view once before any twice when there are fewer.
        n_views = len(self.dataset)
        views = np.concatenate(
            [state.rng.permutation(n_views) for _ in range(-(-count // n_views))]
        )
        views = views[:count]
        cameras = [level.cameras[int(i)] for i in views]
        windows = [self._window(camera, side) for camera in cameras]
        stacked = np.concatenate(
            [
                level.images[int(i)][y0 : y0 + side, x0 : x0 + side]
                for i, (x0, y0, _, _) in zip(views, windows, strict=True)
            ]
        )
        host = as_float4(stacked.reshape(-1, 3))
        if self.patch_target is None or self.patch_target.size != host.nbytes:
            self.patch_target = cl.Buffer(self.device.context, cl.mem_flags.READ_ONLY, host.nbytes)
        cl.enqueue_copy(self.device.queue, self.patch_target, host)
        cfg = self.render_config
        traced = trace_windows(
            state.foam,
            cameras,
            windows,
            cfg.background if background is None else background,
            cfg.transmittance_threshold,
            cfg.max_steps,
            self.device,
            cfg.near,
            scratch=True,
            depth_quantiles=self._quantile_levels(sum(w * h for _, _, w, h in windows)),
        )
        return traced, self.patch_target, views, windows

    def _sample_offsets(self):
        """This step's sub-pixel offsets (dx, dy) of the rays of each pixel, or None
        for one ray at the centre (TrainConfig.pixel_samples / pixel_jitter)."""
        k, jitter = self.config.pixel_samples, self.config.pixel_jitter
        if k == 1 and not jitter:
            return None
        return subpixel_offsets(k, self.state.rng.uniform(0.0, 1.0, 2) if jitter else (0.5, 0.5))

    def _trace_samples(self, camera, window, background, offsets):
        """The window traced once per offset, the blocks of rays one after another."""
        cfg = self.render_config
        return trace_windows(
            self.state.foam,
            [camera.shifted(dx, dy) for dx, dy in offsets],
            [window] * len(offsets),
            cfg.background if background is None else background,
            cfg.transmittance_threshold,
            cfg.max_steps,
            self.device,
            cfg.near,
            scratch=True,
        )

    def _background(self):
        """This iteration's background: a random colour for opaque datasets (see
        TrainConfig.random_background), else None (the render config's)."""
        if self.config.random_background and self.dataset.opaque:
            return tuple(float(c) for c in self.state.rng.uniform(0.0, 1.0, 3))
        return None

    def _stage(self, name: str):
        """Context of one stage of a step, timed when a profiler is attached."""
        return contextlib.nullcontext() if self.profiler is None else self.profiler.stage(name)

    def step(self) -> None:
        state = self.state
        level = self._level()
        side = self._patch_side(level)
        if side:
            with self._stage("forward"):
                traced, target, views, _ = self._trace_patches(level, side, self._background())
            w, h = side, side * len(views)
            with self._stage("loss"):
                grad = self.loss.compute(traced.colour_buf, target, w, h, w, block_height=side)
        else:
            index = int(state.rng.integers(len(self.dataset)))
            camera = level.cameras[index]
            window = self._window(camera)
            x0, y0, w, h = window
            background = self._background()  # drawn after the window: seeded runs keep it
            samples = self._sample_offsets()
            with self._stage("forward"):
                if samples is None:
                    traced = self.trace_window(camera, window, background)
                    colour = traced.colour_buf
                else:
                    traced = self._trace_samples(camera, window, background, samples)
                    colour = self.samples.mean_colour(traced.colour_buf, w * h, len(samples))
            with self._stage("loss"):
                grad = self.loss.compute(colour, level.targets[index], w, h, camera.width, (x0, y0))
                if samples is not None:
                    grad = self.samples.spread(grad, w * h, len(samples))
        if self.profiler is not None:
            self.profiler.traced(traced)
        with self._stage("backward"):
            grad_depth = grad_depth_sq = self.zero_depth
            if self.config.distortion_weight > 0:
                grad_depth, grad_depth_sq = self.distortion.add(
                    traced, grad, self.config.distortion_weight
                )
            grad_quantiles = None
            if self.config.quantile_weight > 0:
                grad_quantiles = self.quantiles.gradient(traced, self._quantile_weight())
            # Loss gradients are O(1 / pixels): scaling by the pixel count keeps the
            # fixed-point sums in range without reading anything back.
            traced.backward_device(
                grad, grad_depth, float(w * h), check=False, grad_depth_sq_buf=grad_depth_sq,
                grad_quantile_buf=grad_quantiles,
                near_gradient_distance=self.near_gradient_distance,
            )  # fmt: skip
            self.stats.accumulate(state.foam)
        with self._stage("adam"):
            rates = {name: schedule(state.iteration) for name, schedule in self.schedules.items()}
            state.adam.step(self._param_groups(), rates)
        state.iteration += 1

    # -- checks and mesh maintenance ------------------------------------------------
    def count_inverted(self) -> int:
        return self.state.foam.field_model.count_inverted(
            self.state.foam, self.device, self.config.inverted_tolerance, self.inverted
        )

    def restore_inverted(self) -> int:
        """Put the inner points of inverted tets back where the mesh was built and zero
        their position momentum (TrainConfig.restore_inverted); returns how many."""
        import pyopencl as cl

        state, device = self.state, self.device
        foam = state.foam
        n, n_inner = foam.n_points, foam.n_points - state.n_shell
        if self._mesh_points is None or self._mesh_points[0] is not state.mesh_points:
            host = as_float4(state.mesh_points)
            buf = cl.Buffer(device.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                            hostbuf=host)  # fmt: skip
            marked = cl.Buffer(device.context, cl.mem_flags.READ_WRITE, size=4 * n)
            self._mesh_points = (state.mesh_points, buf, marked)
        _, mesh_points, marked = self._mesh_points
        cl.enqueue_fill_buffer(device.queue, marked, np.int32(0), 0, 4 * n)
        foam.field_model.mark_inverted(foam, device, self.config.inverted_tolerance, marked)
        moment1, _ = state.adam.moment_buffers("points", 4 * n_inner)
        device.launch(
            device.kernel("mesh", "restore_marked_points"),
            n_inner,
            np.int32(n_inner),
            marked,
            mesh_points,
            foam.device_buffers(device)["points"],
            moment1,
        )
        flags = np.empty(n_inner, dtype=np.int32)
        cl.enqueue_copy(device.queue, flags, marked)  # (the inner points come first)
        return int(flags.sum())

    def rebuild_mesh(self) -> None:
        """Rebuild the mesh on the current points (Morton-ordered, shell last) and move
        every parameter, Adam moment and statistic with its point."""
        foam = self.state.foam
        foam.download(self.device)
        n_inner = foam.n_points - self.state.n_shell
        self._replace_inner(
            foam.points[:n_inner],
            foam.density_raw[:n_inner],
            foam.sh[:n_inner],
            np.arange(n_inner),
            keep_stats=True,
        )

    # -- rebuilds on a host thread (TrainConfig.rebuild_lag) ---------------------------
    def _lag(self) -> int:
        return min(self.config.rebuild_lag, self.config.rebuild_every)

    def _start_mesh_job(self, pending: PendingRebuild) -> None:
        n_inner = len(pending.points) - self.state.n_shell
        self._mesh_job = MeshJob(pending.points[:n_inner], pending.points[n_inner:])
        self._count_finished_mesh_jobs()
        self._mesh_jobs.append(self._mesh_job)

    def start_rebuild(self) -> None:
        """Snapshot the positions and triangulate them on a host thread; training goes
        on over the current mesh until adopt_rebuild."""
        foam = self.state.foam
        foam.download(self.device)
        pending = PendingRebuild(self.state.iteration, foam.points.copy())
        self.state.pending_rebuild = pending
        self._start_mesh_job(pending)

    def cancel_rebuild(self) -> None:
        self.state.pending_rebuild, self._mesh_job = None, None

    @property
    def mesh_thread_seconds(self) -> float:
        """CPU time of the scheduled triangulations' threads so far, dropped ones
        included (a dropped thread runs to its end): on a CPU device it comes out of the
        kernels' cores. A thread still running counts from when it finishes."""
        self._count_finished_mesh_jobs()
        return self._mesh_job_seconds

    def _count_finished_mesh_jobs(self) -> None:
        """Add the finished threads' CPU time and let go of them (and their meshes)."""
        running = []
        for job in self._mesh_jobs:
            if job.done():
                self._mesh_job_seconds += job.cpu_seconds
            else:
                running.append(job)
        self._mesh_jobs = running

    def adopt_rebuild(self) -> None:
        """Replace the mesh by the pending one (waiting for it if need be). The points
        keep their current positions, which moved on since the snapshot; the snapshot
        becomes mesh_points, where restore_inverted puts back a point whose tet the
        moves inverted."""
        prepared = self._mesh_job.result()
        snapshot = self.state.pending_rebuild.points
        self.cancel_rebuild()
        foam = self.state.foam
        foam.download(self.device)
        n_inner = foam.n_points - self.state.n_shell
        old_order = np.concatenate([prepared.order, np.arange(n_inner, foam.n_points)])
        # Points that coincided at the snapshot were nudged apart: their offsets too.
        nudge = prepared.points - snapshot[old_order].astype(np.float64)
        self._install(
            prepared,
            foam.points[old_order].astype(np.float64) + nudge,
            foam.density_raw[old_order],
            foam.sh[old_order],
            prepared.order,
            keep_stats=True,
        )

    def _replace_inner(self, points, density_raw, sh, source, keep_stats: bool) -> None:
        """New inner points (``source[i]``: the old row of point i, -1 for a new point
        with zero moments), Morton-ordered, the shell unchanged after them; a new mesh.
        A rebuild still pending is dropped: its order is of the rows replaced here."""
        self.cancel_rebuild()
        foam = self.state.foam
        n_old_inner = foam.n_points - self.state.n_shell
        prepared = prepare_mesh(points, foam.points[n_old_inner:])
        order = prepared.order
        self._install(
            prepared,
            prepared.points,
            np.concatenate([np.asarray(density_raw)[order], foam.density_raw[n_old_inner:]]),
            np.concatenate([np.asarray(sh)[order], foam.sh[n_old_inner:]]),
            np.asarray(source)[order],
            keep_stats,
        )

    def _install(self, prepared: PreparedMesh, positions, density_raw, sh, inner_source,
                 keep_stats: bool) -> None:  # fmt: skip
        """The foam of ``positions`` (all points, new order) over the prepared mesh;
        ``inner_source[i]``: the old row of inner point i (-1: new, zero moments)."""
        state = self.state
        foam = state.foam
        n_old_inner = foam.n_points - state.n_shell
        shell = np.arange(n_old_inner, foam.n_points)
        perm = np.concatenate([inner_source, shell])
        new_foam = Foam(positions, density_raw, sh, field=foam.field, mesh=prepared.mesh)
        k3 = foam.sh.shape[1] * 3
        state.adam.remap({"points": (inner_source, 4), "density": (perm, 1), "sh": (perm, k3)})
        if keep_stats:
            self.stats.remap(perm)
        else:
            self.stats.reset(new_foam.n_points)
        state.foam = new_foam
        state.mesh_points = prepared.points
        self._refresh_position_scale()
        self._refresh_clearance()

    def densify(self) -> dict:
        """Prune negligible points, split where the error is, rebuild; reset statistics."""
        state, config = self.state, self.config
        foam = state.foam
        foam.download(self.device)
        n_inner = foam.n_points - state.n_shell
        stats = self.stats.read()
        share = contribution_share(stats, n_inner)
        keep = prune_mask(share, foam.mesh.adjacency(), n_inner, config.prune_threshold)
        kept = np.nonzero(keep[:n_inner])[0]
        remaining = sum(1 for it in self.densify_steps if it >= state.iteration)
        n_add = count_to_add(len(kept), config.target_points, remaining)
        error = stats[:, 0]
        if config.densify_error == "mean":
            error = error / np.maximum(stats[:, 2], 1.0)
        if config.screen_space_error:
            error = error * camera_distances(foam.points, self.dataset.cameras)
        n_rays = int(round(config.ray_insert_share * n_add))
        new_points, new_density, new_sh = foam.field_model.split(
            foam, error, n_inner, n_add - n_rays, state.rng, shell=config.split_shell_cells
        )
        if n_rays:
            ray_points, ray_density, ray_sh = self._points_on_rays(n_rays)
            new_points = np.concatenate([new_points, ray_points])
            new_density = np.concatenate([new_density, ray_density])
            new_sh = np.concatenate([new_sh, ray_sh])
        points = np.concatenate([foam.points[kept], new_points])
        density = np.concatenate([foam.density_raw[kept], new_density])
        reset = self._density_reset_due()
        if reset:
            density = np.minimum(density, reset_density_cap(points, config.density_reset_alpha))
        self._replace_inner(
            points,
            density,
            np.concatenate([foam.sh[kept], new_sh]),
            np.concatenate([kept, np.full(len(new_points), -1)]),
            keep_stats=False,
        )
        if reset:
            import pyopencl as cl

            for moment in state.adam.moment_buffers("density", state.foam.n_points):
                cl.enqueue_fill_buffer(self.device.queue, moment, np.float32(0), 0, moment.size)
        return {"pruned": int(n_inner - len(kept)), "added": len(new_points)}

    def _density_reset_due(self) -> bool:
        """Whether this densification caps the density (TrainConfig.density_reset_every)."""
        every = self.config.density_reset_every
        if every <= 0 or self.state.iteration not in self.densify_steps:
            return False
        return (self.densify_steps.index(self.state.iteration) + 1) % every == 0

    def _points_on_rays(self, count: int):
        """``count`` points on the rays of random training pixels, each at a random
        1..ray_insert_reach times the depth where the foam stops that ray now (rays it
        does not stop yet: anywhere out to 0.9 x the shell), with the pixel's colour as
        SH DC and the initial (transparent) density."""
        state, dataset = self.state, self.dataset
        views = state.rng.integers(len(dataset), size=count)
        origins, directions, colours = [], [], []
        for view in np.unique(views):
            camera, image = dataset.cameras[view], dataset.images[view]
            pixels = state.rng.integers(camera.n_pixels, size=int((views == view).sum()))
            o, d = camera.rays()
            origins.append(o[pixels])
            directions.append(d[pixels])
            colours.append(image.reshape(-1, 3)[pixels])
        origins, directions = np.concatenate(origins), np.concatenate(directions)
        cfg = self.render_config
        out = render_rays(
            state.foam,
            origins,
            directions,
            cfg.background,
            cfg.transmittance_threshold,
            cfg.max_steps,
            self.device,
        )
        # Where each ray leaves the ball of 0.9 x the shell radius (origins inside it).
        radius = 0.9 * self.shell_radius
        along = np.einsum("ij,ij->i", origins, directions)
        leave = -along + np.sqrt(np.maximum(along**2 - (origins**2).sum(axis=1) + radius**2, 0))
        stopped = out.alpha > 0.5
        depth = out.depth / np.maximum(out.alpha, 1e-3)
        reach = state.rng.uniform(1.0, self.config.ray_insert_reach, count)
        anywhere = state.rng.uniform(0.1, 1.0, count)  # rays the foam does not stop yet
        distance = np.where(stopped, depth * reach, leave * anywhere)
        points = origins + directions * np.minimum(distance, 0.999 * leave)[:, None]
        k = state.foam.sh.shape[1]
        sh = np.zeros((count, k, 3))
        sh[:, 0] = (np.concatenate(colours) - 0.5) / 0.28209479
        return points, np.full(count, self.config.init_density), sh

    def check(self) -> dict:
        """Read back loss, gradient status and inversions; rebuild when needed."""
        config, it = self.config, self.state.iteration
        self.state.foam.check_gradient_status(self.device)
        values = self.loss.values()
        pending = self.state.pending_rebuild
        densifying = it in self.densify_steps
        if it >= self.freeze_at and not densifying:
            return self._frozen_check(it, values)
        rebuilt = False
        if pending is not None and it >= pending.started + self._lag() and not densifying:
            with self._stage("rebuild"):
                self.adopt_rebuild()
            rebuilt = True
        inverted = self.count_inverted()
        changes = {"pruned": 0, "added": 0}
        on_schedule = it in self.rebuild_at
        # In the background unless its mesh would come after the run's end (the last
        # mesh is then of the final positions, as with rebuild_lag 0).
        background = on_schedule and self._lag() > 0 and it + self._lag() <= config.iterations
        immediate = densifying or (on_schedule and not background)
        restored = 0
        # A restored point can leave a tet inverted against neighbours that moved on: a
        # few rounds, each restoring the points of what is still inverted.
        for _ in range(RESTORE_ROUNDS if config.restore_inverted and not immediate else 0):
            if inverted == 0:
                break
            restored += self.restore_inverted()
            inverted = self.count_inverted()
        forced = (
            config.rebuild_on_inversion
            and inverted > config.inverted_rebuild_share * self.state.foam.mesh.n_tets
        )
        if densifying:
            with self._stage("densify"):
                changes = self.densify()
            rebuilt = True
        elif (on_schedule and not background) or forced:
            with self._stage("rebuild"):
                self.rebuild_mesh()
            rebuilt = True
        elif on_schedule:
            self.start_rebuild()
        return self._log_check(it, values, inverted, restored, rebuilt, changes)

    def _log_check(self, it, values, inverted, restored, rebuilt, changes) -> dict:
        record = {
            "iteration": it,
            "loss": values.loss,
            "psnr": values.psnr,
            "points": self.state.foam.n_points,
            "inverted": inverted,
            "restored": restored,
            "rebuilt": rebuilt,
            "cleared": self.cleared_points,  # camera_clearance, stereo_free_space
            "distortion": (
                self.distortion.mean_value() if self.config.distortion_weight > 0 else 0.0
            ),
            "quantile_gap": (
                self.quantiles.mean_value() if self.config.quantile_weight > 0 else 0.0
            ),
            **changes,
        }
        self.state.log.append(record)
        return record

    def _frozen_check(self, it: int, values) -> dict:
        """check() once the points are frozen (TrainConfig.freeze_positions): the mesh
        is rebuilt on the final positions at the freeze and stays; nothing moves, so
        nothing inverts."""
        # A triangulation still pending was of positions from before the freeze.
        self.cancel_rebuild()
        rebuilt = it == self.freeze_at
        if rebuilt:
            with self._stage("rebuild"):
                self.rebuild_mesh()
        return self._log_check(it, values, 0, 0, rebuilt, {"pruned": 0, "added": 0})

    def train(
        self,
        until: int | None = None,
        progress: bool = True,
        on_check=None,
        on_checkpoint=None,
        should_stop=None,
    ) -> TrainState:
        """Run to iteration ``until`` (default: config.iterations), or until
        ``should_stop()`` turns true (polled after each iteration). Stopping early does
        nothing an uninterrupted run would not do at that iteration, so a checkpoint
        taken there resumes to the same parameters, bit for bit."""
        from tqdm import tqdm

        until = self.config.iterations if until is None else min(until, self.config.iterations)
        start = self.state.iteration
        bar = tqdm(
            total=until,
            initial=start,
            disable=not progress,
            unit="it",
            dynamic_ncols=True,
            desc="train",
        )
        t0 = time.perf_counter()
        splits = prunes = 0
        while self.state.iteration < until:
            self.step()
            it = self.state.iteration
            if (
                it % self.config.check_every == 0
                or it == self.config.iterations
                or it in self.densify_steps
            ):
                record = self.check()
                splits += record["added"]
                prunes += record["pruned"]
                bar.set_postfix(
                    loss=f"{record['loss']:.4f}",
                    psnr=f"{record['psnr']:.2f}",
                    points=record["points"],
                    split=splits,
                    pruned=prunes,
                )
                if on_check:
                    on_check(record)
            if (
                on_checkpoint
                and self.config.checkpoint_every
                and (it % self.config.checkpoint_every == 0)
                and it < until
            ):
                self.sync_host()
                on_checkpoint(self.state)
            bar.update(1)
            if should_stop is not None and should_stop():
                break
        bar.close()
        self.device.queue.finish()
        self.timings["train_seconds"] = time.perf_counter() - t0
        self.sync_host()
        return self.state

    def sync_host(self) -> None:
        """Bring the state's host copies (parameters, statistics) up to date with the
        device, as checkpoints read them."""
        self.state.foam.download(self.device)
        self.state.point_stats = self.stats.read()


def spacing_scale(points: np.ndarray, n_inner: int, low: float, high: float) -> np.ndarray:
    """(n_inner,) float32: each inner point's distance to its nearest neighbour (shell
    included) over the inner points' median distance, clipped to [low, high]."""
    nearest = nearest_neighbour_distance(points, n_inner)
    return np.clip(nearest / max(np.median(nearest), 1e-12), low, high).astype(np.float32)


def half_resolution(camera, image: np.ndarray):
    """The camera and image at half resolution: 2x2 box averages (an odd last row or
    column dropped) and halved intrinsics, so that pixel centres stay on the same rays
    (the new pixel i covers old pixels 2i and 2i + 1, centred at 2i + 1 = 2 (i + 0.5)).
    A camera with a ray table (distortion) gets the normalized means of its blocks'
    rays: the ray through the block's centre where the distortion is smooth."""
    from .camera import Camera

    h, w = (image.shape[0] // 2) * 2, (image.shape[1] // 2) * 2
    small = np.ascontiguousarray(block_means(image, 2), dtype=np.float32)
    intrinsics = (camera.fx / 2, camera.fy / 2, camera.cx / 2, camera.cy / 2)
    if camera.ray_table is None:
        return Camera.pinhole(w // 2, h // 2, *intrinsics, camera.c2w), small
    table = block_means(camera.ray_table.reshape(camera.height, camera.width, 3), 2)
    table = table.reshape(-1, 3)
    table /= np.linalg.norm(table, axis=1, keepdims=True)
    half = Camera.with_ray_table(w // 2, h // 2, *intrinsics, camera.c2w, camera.model, table)
    return half, small


def _separate_duplicates(points: np.ndarray) -> np.ndarray:
    """Points the optimizer pushed onto each other get a tiny nudge (Delaunay needs
    distinct points)."""
    if not has_duplicates(points):
        return points
    _, first = np.unique(points, axis=0, return_index=True)
    points = points.copy()
    seen = np.zeros(len(points), dtype=bool)
    seen[first] = True
    scale = 1e-6 * float(np.abs(points).max())
    repeats = np.nonzero(~seen)[0]
    rng = np.random.default_rng(len(repeats))
    points[repeats] += rng.normal(0, scale, (len(repeats), 3))
    return points


# Rounds of TrainConfig.restore_inverted per check (Trainer.check).
RESTORE_ROUNDS = 3

# Device bytes per point beyond its SH values: position (float4), density, sigma,
# contribution and statistics, their fixed-point gradients and Adam moments, the mesh:
# ~6.5 Delaunay cells per point (vertices and neighbours, int4 each) or adjacency, and
# on CPU devices the packet kernels' vertex row (position, sigma, padding to 16 floats)
# and tet rows (the cells' vertices and neighbours again, int8 each).
BYTES_PER_POINT = 16 + 4 + 4 + 4 + 16 + 8 * 5 + 2 * 4 * 4 + 7 * 32 + 16 + 60 + 7 * 32
# Per SH value (float32 parameter, int64 gradient, float32 gradient, two Adam moments,
# its copy in the vertex row).
BYTES_PER_SH_VALUE = 4 + 8 + 4 + 2 * 4 + 4
# Per ray of a training step: rays, outputs, loss planes and gradients (loss.py).
BYTES_PER_RAY = 48 + 32 + 4 * (15 + 15 + 9) + 64


def memory_estimate(config: TrainConfig, dataset: Dataset) -> dict[str, int]:
    """Upper estimates of the device memory a run needs: total bytes, the largest
    single buffer, and the parts (images with their reduced-resolution copies, the
    foam at its final point count)."""
    pixels = sum(camera.n_pixels for camera in dataset.cameras)
    coarse = sum(0.25**k for k in range(1, config.coarse_levels + 1)) if config.coarse_until else 0
    images = int(16 * pixels * (1 + coarse))
    points = max(config.target_points, config.init_points) + config.shell_points
    sh_values = 3 * (config.sh_degree + 1) ** 2
    foam = points * (BYTES_PER_POINT + BYTES_PER_SH_VALUE * sh_values)
    largest_image = max(camera.n_pixels for camera in dataset.cameras)
    rays = BYTES_PER_RAY * max(largest_image, 2 * config.crop_size**2) * config.pixel_samples**2
    return {
        "total": int(1.2 * (images + foam + rays)),
        "largest": max(16 * largest_image, 8 * sh_values * points, 32 * 7 * points),
        "images": images,
        "foam": foam,
        "points": points,
    }


def check_device_memory(device: Device, config: TrainConfig, dataset: Dataset) -> None:
    """DeviceError before anything is written when the run cannot fit the device."""
    from .device import DeviceError

    need = memory_estimate(config, dataset)
    total, largest = device.global_memory, device.max_allocation
    gib = 2.0**30
    if need["total"] > total:
        raise DeviceError(
            f"this run needs about {need['total'] / gib:.2f} GiB of device memory (images "
            f"{need['images'] / gib:.2f} GiB, foam of {need['points']} points "
            f"{need['foam'] / gib:.2f} GiB) but {device.name} has {total / gib:.2f} GiB: "
            "train on fewer or smaller images (--downsample) or fewer points"
        )
    if need["largest"] > largest:
        raise DeviceError(
            f"this run needs a device buffer of about {need['largest'] / gib:.2f} GiB but "
            f"{device.name} allocates at most {largest / gib:.2f} GiB at once: train on "
            "smaller images or fewer points"
        )


def load_train_state(path, device):
    """(TrainState, TrainConfig, Normalization) to resume training from ``path``."""
    from .checkpoint import CheckpointError, load_foam
    from .optim import AdamState

    foam, meta = load_foam(path)
    try:
        values = json.loads(meta["config"])
        # Runs saved before coarse to fine existed trained at full resolution throughout:
        # resume them so (the new default would switch them to reduced resolution).
        values.setdefault("coarse_until", 0.0)
        config = TrainConfig.from_dict(values)
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: bad stored config ({exc})") from exc
    rng = np.random.default_rng()
    rng.bit_generator.state = json.loads(meta["rng_state"])
    adam = Adam(device, eps=config.adam_eps)
    adam.load_state(AdamState(int(meta["adam_step"]), meta["adam"]))
    state = TrainState(
        foam,
        int(meta["n_shell"]),
        int(meta["iteration"]),
        adam,
        rng,
        meta["mesh_points"],
        point_stats=meta.get("point_stats"),
    )
    if "pending_rebuild" in meta:
        started, points = meta["pending_rebuild"]
        if points.shape != foam.points.shape:
            raise CheckpointError(f"{path}: pending_rebuild/points do not match the points")
        state.pending_rebuild = PendingRebuild(started, points)
    return state, config, meta["normalization"]
