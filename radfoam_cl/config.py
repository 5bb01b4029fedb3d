"""TrainConfig: everything that defines a training run, saved as config.json beside
its checkpoint and checked field by field when loaded (radfoam_cl/validation.py).
Kept apart from the trainer so that checkpoints, eval and render read a run's config
without loading training code."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from .fields import DEFAULT_FIELD, FIELD_NAMES
from .optim import Schedule
from .validation import AT_LEAST_0, AT_LEAST_1, FRACTION, POSITIVE, Range, check_fields


@dataclass
class TrainConfig:
    """Everything that defines a run (saved as config.json beside the checkpoint)."""

    iterations: int = 4000
    seed: int = 0
    # The field the foam's values define (radfoam_cl/fields/, FIELD_NAMES): "tet"
    # (linear inside each Delaunay cell) or "voronoi" (constant per cell of the dual:
    # the published Radiant Foam model).
    field: str = DEFAULT_FIELD
    sh_degree: int = 1
    init_points: int = 4000  # SfM points sampled when the dataset has them, else random
    # Added to SfM points (at least this many; more when there are fewer SfM points than
    # init_points, to make up the count), placed as random init is.
    init_random_points: int = 1000
    # A dataset with poses but no SfM points (NeRF-synthetic): triangulate SIFT matches
    # between its training views with those poses (data/triangulate.py) and use the
    # points as SfM points. Pinhole cameras only; no points found: random init.
    init_triangulate: bool = False
    # A dataset with poses but no SfM points, when init_triangulate is off: plane-sweep
    # stereo with those poses (data/stereo.py) gives init_points surface points and their
    # colours, used as SfM points (pinhole cameras only; too little texture: random
    # init). On the suite's validation views (benchmarks/README.md, session 23), default
    # preset: checker360 23.87 -> 24.80 dB, glossy 26.06 -> 27.10, text 22.06 -> 22.05;
    # quick preset: forward +0.15, unbounded +0.06, glassmirror -0.29 (within noise).
    # On the suite's test views: +0.88 dB mean at the default preset, +1.09 at the quick
    # one (unbounded unchanged, the other five +0.66 to +2.58). About 15 s of NumPy on
    # 2 cores for 80 views of 200^2. False: random initial points.
    init_stereo: bool = True
    # The sweep (init_stereo, stereo_free_space) also tries planes parallel to the
    # ground (data/stereo.py ground_planes; twice its time): on checker360 it finds 2-2.5x
    # the consistent depths 8-20 units out on the floor (11.7k and 4.6k against 6.0k and
    # 1.9k), where fronto-parallel windows match a floor at grazing angles badly; with
    # stereo_free_space at 128k points 25.20 dB on its validation views against 25.08
    # without either (benchmarks/README.md, session 25): off.
    stereo_ground_planes: bool = False
    init_radius: float = 0.6  # random points in a ball around the cameras' focus point,
    # of this fraction of the median camera distance to it ...
    # ... except this share of them, which lie on the rays of random training pixels
    # (what the cameras see), log-uniform in distance from init_near (a fraction of the
    # median camera distance to the focus) to where the ray leaves 0.9 x shell_radius:
    # a floor or a background that reaches far beyond the focus gets points too.
    init_frustum_share: float = 0.5
    init_near: float = 0.3
    # Raw density of the initial points (nearly transparent). 0 gained 0.5-0.7 dB at the
    # quick preset (sessions 4, 17) and lost 0.1 at the default one (session 18).
    init_density: float = -3.0
    # Training rays composite the field from this distance on (a fraction of the median
    # camera distance to the focus, as init_near), so that a camera's own neighbourhood
    # cannot explain its pixels. 0: from the camera centre. 0.25 cost 1.6 dB on
    # checker360's validation views (benchmarks/README.md): the cells a camera no longer
    # sees are left to views that see them from afar, and new views look through them.
    train_near: float = 0.0
    # Each training ray's segments nearer than this (a fraction of the median camera
    # distance to the focus, as train_near) have their gradients scaled by (t / rho)^2
    # (cl/common.h near_gradient_scale): cells right in front of a camera, which its
    # rays alone would push into floaters, are left to the views that see them from
    # afar. 0: exact gradients. 0.5 cost 0.5 dB on checker360's validation views and
    # left more opaque points near the cameras, not fewer (benchmarks/README.md,
    # session 19): the views that paint a floater see it from afar.
    near_gradient_distance: float = 0.0
    outer_points: int = 0  # between the init ball and the shell, log-uniform in radius
    shell_points: int = 600  # far bounding shell: every camera is inside the mesh
    # In units of the scene's extent (scene_extent: the cameras' bounding radius, 1 after
    # normalization, or farther when the cameras look at something farther away, as
    # forward-facing ones do).
    shell_radius: float = 4.0
    # Raw density of the shell at init. Transparent like the inner points: an opaque
    # shell's density is interpolated into the long cells between it and the scene (fog);
    # measured 3.4 dB worse on the built-in scene (benchmarks/README.md).
    shell_density: float = -3.0
    crop_size: int = 64  # square random crops; 0 = whole images
    # Pixel footprints: each training pixel is the mean of pixel_samples^2 rays at
    # stratified sub-pixel offsets (jittered each step with pixel_jitter), as a
    # photograph integrates its pixel's area. One ray at the centre (1, false) sees
    # a fine texture far away as whatever the centre hits, where the image holds its
    # average: no field is consistent with both near and far views.
    pixel_samples: int = 1
    pixel_jitter: bool = False
    # Each iteration's crop_size^2 rays as square patches of this side from as many
    # random views (16: sixteen 16x16 patches of sixteen views), SSIM per patch; 0: one
    # crop of one view. Spreading a step's rays over the scene gives every point more,
    # less correlated gradient steps (NeRF trains on rays drawn from all images).
    # +0.2-0.5 dB at the quick preset (sessions 5, 13, 17), within noise at the default
    # one (checker360 +0.13, text +0.11 dB, text's SSIM -0.016; session 18): off.
    patch_size: int = 0
    ssim_weight: float = 0.2
    # The data term beside SSIM: "l1", or "smooth_l1", the official Radiant Foam code's
    # SmoothL1 (Huber, beta 1: half the squared error on colours; it trains with
    # ssim_weight 0). Within noise of L1 for both fields (benchmarks/README.md).
    photometric: str = "l1"
    # Distortion regularizer (loss.py DistortionLoss): weight of the mean over rays of
    # the compositing weights' spread along each ray relative to its depth. It pulls
    # haze spread through free space onto the surfaces behind it; 0 turns it off (on
    # checker360's validation views 0.01 gave +0.2 dB, within noise, and 0.1 -1.2 dB;
    # at the high preset 0.01 made the floaters at the cameras more opaque: session 19).
    distortion_weight: float = 0.0
    distortion_eps: float = 0.05  # depth floor in its denominator (normalized units)
    # Depth-quantile regularizer (the official code's; loss.py QuantileLoss): weight of
    # the mean over rays of |D(q0) - D(q1)|, the distance (normalized units) between
    # the depths at which the transmittance falls to two random levels; ramped in
    # over the first half of the run as the official code does. 0 turns it off.
    quantile_weight: float = 0.0
    lr_positions: tuple[float, float] = (2e-4, 1e-5)
    # Position steps in units of each point's spacing: the rate times the point's
    # nearest-neighbour distance over the inner points' median (clipped to
    # position_step_clip), refreshed at every rebuild. Adam moves a parameter by about
    # the rate per step whatever its gradient, so with one rate for all a point among
    # the far floor's cells (tens of times the median spacing) barely moves while one
    # among the finest cells inverts them. On checker360's validation views at the quick
    # preset: 20.89 dB against 21.16 without (within noise), the same 32 rebuilds: off.
    position_step_by_spacing: bool = False
    position_step_clip: tuple[float, float] = (0.1, 10.0)
    # Raw density is sigma itself above ~20 (softplus), and an opaque cell of size h
    # needs sigma ~ 5 / h: hundreds for cells of 0.01-0.05 (the normalized camera
    # radius is 1). Adam moves a parameter by about lr per step it is seen in, and a
    # point is seen in a fraction of the steps: with plain steps at 5e-2 a run could
    # not get there; relative steps (below) at 0.1 do. (Relative steps at 0.3 diverged:
    # the cells around a camera went opaque; benchmarks/README.md.)
    lr_density: tuple[float, float] = (0.1, 0.01)
    # Above this raw density, density steps are relative (the rate times raw / this;
    # cl/adam.cl): sigma grows geometrically toward the ~5 / cell-size a surface needs,
    # whatever the cells' scale. 0 turns it off (plain Adam).
    density_relative_above: float = 1.0
    # Each step also lowers raw density by lr x this (relative above the threshold, so
    # sigma shrinks by a fixed factor): density fades unless the loss keeps it (cl/adam.cl).
    # 0.05 cost 0.3 dB on checker360's validation views (within noise); off.
    density_decay: float = 0.0
    lr_sh_dc: tuple[float, float] = (2e-2, 2e-3)
    lr_sh_rest: tuple[float, float] = (1e-3, 1e-4)
    lr_decay: str = "cosine"
    warmup: int = 50
    adam_eps: float = 1e-15
    # From this fraction of the run on the points stay where they are, and the mesh with
    # them: one last rebuild there, then no position steps, inversion checks or rebuilds
    # (the official code freezes its points at 90% of the run). At 0.9, on the quick
    # preset's validation views: checker360 21.56 dB against 21.57, text 19.53 against
    # 19.57, two rebuilds fewer of 31 (benchmarks/README.md). 1: never (the default).
    freeze_positions: float = 1.0
    rebuild_every: int = 100
    # Scheduled rebuilds when the points could have moved as far as in rebuild_every
    # iterations at the initial position rate (Adam moves a parameter by about the rate
    # per step): every rebuild_every iterations at first, then less often as the rate
    # decays (at the default preset 69 rebuilds instead of 132, densifications
    # included). On the suite's test views at the default preset (session 22): PSNR
    # -0.30 / +0.37 / -0.06 / -0.43 / +0.16 / +0.02 dB (mean -0.04) on checker360,
    # glassmirror, text, glossy, forward and unbounded; on checker360's and text's
    # validation views (session 18) -0.10 and +0.20. glossy lost 0.4 dB all three times
    # it was measured (test views twice, validation views -0.36): on view-dependent
    # scenes it costs a little, for ~12% less time there. The rebuilds' cost in a
    # default checker360 run (the trainer's waits plus the mesh thread's CPU spread over
    # the 2 cores it shares with the kernels): 13.5% -> 5.8% of the wall time
    # (benchmarks/README.md). False: every rebuild_every iterations throughout.
    rebuild_by_rate: bool = True
    # A scheduled rebuild triangulates on a host thread (scipy's qhull releases the GIL)
    # while training goes on over the old mesh; the new mesh, of the positions at the
    # schedule, replaces it at the first check this many iterations later (at most
    # rebuild_every; the trainer waits there if it is not ready, so runs stay seeded and
    # resumable bit for bit). A single-threaded triangulation otherwise leaves a core of
    # a CPU device idle for seconds, and a GPU device idle throughout. 0: rebuild at
    # the schedule, training stopped. Rebuilds at densification or because tets
    # inverted are always immediate.
    rebuild_lag: int = 20
    rebuild_on_inversion: bool = True  # also rebuild when a check finds inverted cells ...
    # ... more than this share of the mesh's cells. A few slivers invert under the smallest moves
    # at nearly every check; a rebuild each time (scipy Delaunay on the host while the
    # device idles) took over half of the training time at 10k-40k points. A ray crossing
    # a barely inverted sliver sees a segment of almost zero length; until the next
    # rebuild (at most rebuild_every iterations) those few stay in the mesh. 1e-2 would
    # save 15% of the time at the quick preset (PSNR within noise on three scenes) and
    # 21% at the default one, but cost checker360 0.65 dB there (benchmarks/README.md).
    inverted_rebuild_share: float = 1e-3
    # At a check, the points of inverted tets first go back to where the mesh was built
    # (their position momentum zeroed), which makes those tets positive again; only
    # inversions left after that count toward inverted_rebuild_share. Between rebuilds
    # a point then moves at most as far as it can without inverting a tet. At the quick
    # preset: rebuilds 107 -> 32 (checker360) and 82 -> 32 (glossy), host mesh time
    # 17% -> 6% of checker360's run, PSNR within noise (+0.06, -0.17 dB).
    restore_inverted: bool = True
    check_every: int = 10
    checkpoint_every: int = 0  # 0: only at the end
    transmittance_threshold: float = 1e-4
    max_steps: int = 20_000  # per ray; bounds the cost of a ray caught by an inverted cell
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)  # for RGBA datasets
    downsample: int = 1  # COLMAP datasets: train on images at 1/K resolution (1, 2, 4, 8)
    inverted_tolerance: float = 1e-3  # a mesh cell counts as inverted below -tol * rms edge^3
    # Opaque datasets (no alpha in any image) are trained on a random background colour
    # per iteration: any transparency left in the foam then costs loss, so it cannot
    # stand in for a darker colour (with a fixed black background it can: fog).
    random_background: bool = True
    # Coarse to fine: this fraction of the iterations (the first) trains on the images
    # at reduced resolution (2x2 box averages, intrinsics halved, ray tables averaged),
    # split evenly over coarse_levels halvings (2: 1/4 resolution, then 1/2). A crop of
    # the same pixel count then covers 4x (16x) the image area while the foam is still
    # coarse. 0 turns it off. On checker360's validation views at the quick preset
    # (benchmarks/README.md): off 18.6 / 19.0 dB (two seeds), 0.4 of the run at 1/2:
    # 20.05 / 20.04, 0.7: 20.59, 0.85: 20.75, 0.7 over 1/4 then 1/2: 21.25.
    coarse_until: float = 0.7
    coarse_levels: int = 2
    # Adaptive density control (radfoam_cl/densify.py): every densify_every iterations
    # from densify_from through densify_until, prune negligible points and split where
    # the position gradients are large, growing the inner count linearly to target_points.
    # The three are fractions of `iterations`, so the schedule stretches with the run.
    densify: bool = True
    densify_from: float = 0.125
    densify_until: float = 0.625
    densify_every: float = 0.0625
    target_points: int = 12000
    prune_threshold: float = 0.02  # of the mean weight an inner point receives
    # Split where the error is in the images, not in space: a point's position gradient
    # shrinks with its distance from the cameras (moving it by d moves its image by
    # ~d / distance), so far surfaces (a floor to the horizon) would never be split.
    # With this, each point's error is its gradient norm times its median distance to
    # the training cameras.
    screen_space_error: bool = False
    # A point's error for the split: "mean", its position-gradient norm averaged over
    # the iterations in which it was seen; "sum", summed over them (as the official
    # code sums it over every training view): a point seen by more views counts more.
    # checker360's validation views, quick preset: "sum" 20.87 dB, "mean" 21.16.
    densify_error: str = "mean"
    # Every density_reset_every-th densification also caps every inner cell's opacity
    # across its own size at density_reset_alpha (sigma <= -ln(1 - alpha) / spacing,
    # spacing the point's nearest-neighbour distance) and zeroes the density moments,
    # as 3DGS resets opacities. The hope: a surface painted at the wrong depth (a far
    # floor on a wall of floaters at a fifth to half of its distance) is opaque, so no
    # gradient reaches the cells behind it, and after the cap the density might regrow
    # where the views agree. On checker360's validation views every 3rd: quick preset
    # 20.40 dB against 20.93, default 23.92 against 24.29 (the wall moved out by about
    # a unit; benchmarks/README.md). 0: never (the default).
    density_reset_every: int = 0
    density_reset_alpha: float = 0.05
    # Free space in front of the cameras: every inner point in the view cone of a
    # training camera out to this depth (a fraction of the median camera distance to
    # the focus), the camera placed anywhere on the segments that join it to its
    # nearest cameras, has its density capped as density_reset_alpha caps it and
    # frozen, refreshed at every mesh rebuild (radfoam_cl/clearance.py). New views are
    # taken where the training cameras are and between them, and a camera does not sit
    # in an object; without this, the views across the scene paint what lies behind it
    # (a far floor) on cells beside the training cameras, where a new camera looks
    # through them or sits in them (benchmarks/README.md, sessions 18-20). checker360's
    # validation views: quick 21.62 dB (21.57 without), default 24.00 (24.01), high
    # 23.92 (21.84: a validation camera sat in a floater). 0.1 stays clear of the
    # suite's surfaces (the unbounded scene's ground under its lowest cameras enters at
    # 0.16). 0: off.
    camera_clearance: float = 0.1
    # Free space the stereo sweep saw through (clearance.py StereoFreeSpace): inner
    # points nearer than the consistent surface at their pixel in two or more of the
    # swept views (data/stereo.py) are capped and frozen as camera_clearance's are.
    # Three quarters of the weight of checker360's far-floor rays falls on floaters
    # over the scene's centre; capping all of its free space (an oracle) gave its
    # validation views +0.46 dB (+1.2 at 128k points), but this, which caps ~1,000 of
    # the oracle's ~4,800 points (the sweep finds few far-floor depths), 24.95 against
    # 24.87, and with one view's vote 24.90; glossy 27.25 against 27.10; with
    # stereo_ground_planes at 128k points checker360 25.20 against 25.08 (the oracle
    # with true floor points: 27.20; benchmarks/README.md, session 25): off. Pinhole
    # datasets only (others: nothing carved); runs the sweep (~15 s) where init_stereo
    # does not.
    stereo_free_space: bool = False
    # This share of each densification's new points goes onto random training rays, at
    # 1 to ray_insert_reach times the depth where the foam now stops each ray, with the
    # ray's pixel colour: surfaces the foam paints in front of where they are (a far
    # floor, at half its distance) get points where they are. 0: all by Field.split.
    ray_insert_share: float = 0.0
    ray_insert_reach: float = 2.5
    split_shell_cells: bool = False  # also split cells that touch the shell (Field.split)

    def __post_init__(self):
        check_fields(self, CONFIG_RANGES, CONFIG_CHOICES)
        if self.densify_from > self.densify_until:
            raise ValueError("densify_from must not be after densify_until")
        if self.position_step_clip[0] > self.position_step_clip[1]:
            raise ValueError("position_step_clip: the low bound is above the high one")
        self.schedules()  # an exponential decay to or from 0 fails here

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        values = {RENAMED_OPTIONS.get(name, name): value for name, value in values.items()}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown config option(s): {', '.join(sorted(unknown))}")
        return cls(**values)

    def densify_steps(self) -> list[int]:
        """The iterations after which the foam is split and pruned."""
        if not self.densify:
            return []
        first = max(1, round(self.densify_from * self.iterations))
        every = max(1, round(self.densify_every * self.iterations))
        last = min(round(self.densify_until * self.iterations), self.iterations - 1)
        return list(range(first, last + 1, every))

    def rebuild_iterations(self) -> frozenset[int]:
        """The checks that start a scheduled rebuild (rebuild_every, rebuild_by_rate)."""
        every, check = self.rebuild_every, self.check_every
        if not self.rebuild_by_rate:
            return frozenset(range(every, self.iterations + 1, every))
        rate = self.schedules()["positions"]
        budget = every * rate.start
        scheduled, moved = [], 0.0
        for it in range(1, self.iterations + 1):
            moved += rate(it - 1)  # the rate of the step that ends at `it`
            if it % check == 0 and moved >= budget * (1.0 - 1e-9):
                scheduled.append(it)
                moved = 0.0
        return frozenset(scheduled)

    def freeze_iteration(self) -> int:
        """The first iteration whose step leaves the points where they are: the first
        check at or after freeze_positions of the run (beyond the run: never)."""
        if self.freeze_positions >= 1.0:
            return self.iterations + 1
        first = -(-round(self.freeze_positions * self.iterations) // self.check_every)
        return max(self.check_every, first * self.check_every)

    def schedules(self) -> dict[str, Schedule]:
        def make(pair):
            return Schedule(pair[0], pair[1], self.lr_decay, self.warmup, self.iterations)

        return {
            "positions": make(self.lr_positions),
            "density": make(self.lr_density),
            "sh_dc": make(self.lr_sh_dc),
            "sh_rest": make(self.lr_sh_rest),
        }


# Options by their old names (config files and checkpoints written before the rename).
RENAMED_OPTIONS = {"split_shell_tets": "split_shell_cells"}

# What each TrainConfig option admits (types come from the annotations).
CONFIG_RANGES = {
    "iterations": AT_LEAST_1,
    "seed": AT_LEAST_0,
    "sh_degree": Range(0, 3),
    "init_points": AT_LEAST_1,
    "init_random_points": AT_LEAST_0,
    "init_radius": POSITIVE,
    "init_frustum_share": FRACTION,
    "init_near": FRACTION,
    "train_near": FRACTION,
    "near_gradient_distance": FRACTION,
    "outer_points": AT_LEAST_0,
    "shell_points": AT_LEAST_1,
    "shell_radius": POSITIVE,
    "crop_size": AT_LEAST_0,
    "pixel_samples": Range(1, 4),
    "patch_size": AT_LEAST_0,
    "ssim_weight": FRACTION,
    "distortion_weight": AT_LEAST_0,
    "distortion_eps": POSITIVE,
    "quantile_weight": AT_LEAST_0,
    "lr_positions": AT_LEAST_0,
    "position_step_clip": POSITIVE,
    "lr_density": AT_LEAST_0,
    "density_relative_above": AT_LEAST_0,
    "density_decay": AT_LEAST_0,
    "lr_sh_dc": AT_LEAST_0,
    "lr_sh_rest": AT_LEAST_0,
    "warmup": AT_LEAST_0,
    "adam_eps": POSITIVE,
    "rebuild_every": AT_LEAST_1,
    "rebuild_lag": AT_LEAST_0,
    "inverted_rebuild_share": FRACTION,
    "check_every": AT_LEAST_1,
    "checkpoint_every": AT_LEAST_0,
    "transmittance_threshold": Range(0, 1, high_open=True),
    "max_steps": AT_LEAST_1,
    "background": FRACTION,
    "inverted_tolerance": AT_LEAST_0,
    "coarse_until": FRACTION,
    "freeze_positions": FRACTION,
    "densify_from": Range(0, 1, low_open=True),
    "densify_until": Range(0, 1, low_open=True),
    "densify_every": Range(0, 1, low_open=True),
    "target_points": AT_LEAST_1,
    "prune_threshold": AT_LEAST_0,
    "density_reset_every": AT_LEAST_0,
    "density_reset_alpha": Range(0, 1, low_open=True, high_open=True),
    "camera_clearance": Range(0, 1),
    "ray_insert_share": FRACTION,
    "ray_insert_reach": AT_LEAST_1,
}
CONFIG_CHOICES = {
    "field": FIELD_NAMES,
    "photometric": ("l1", "smooth_l1"),
    "densify_error": ("mean", "sum"),
    "lr_decay": ("cosine", "exponential", "constant"),
    "downsample": (1, 2, 4, 8),
    "coarse_levels": (1, 2, 3),
}


def load_config(path: Path | None, overrides: dict) -> TrainConfig:
    return TrainConfig.from_dict(load_config_values(path, overrides))


def load_config_values(path: Path | None, overrides: dict) -> dict:
    """The JSON object in ``path`` with ``overrides`` (None values ignored) on top,
    checked against TrainConfig (so a bad value fails before anything is loaded)."""
    values = {}
    if path is not None:
        try:
            values = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: cannot read config ({exc})") from exc
        if not isinstance(values, dict):
            raise ValueError(f"{path}: config must be a JSON object")
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        TrainConfig.from_dict(values)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}" if path is not None else str(exc)) from exc
    return values
