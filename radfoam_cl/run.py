"""A training run's folder (config.json, run.json: where its data is, log.jsonl,
checkpoint.h5) and the three workflows on it: train, evaluate, render. The commands
and the demo call these; they write nothing until every check has passed, and a
training stopped by Ctrl-C or SIGTERM saves a checkpoint it can resume from."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

CHECKPOINT = "checkpoint.h5"
RUN_FILES = ("config.json", "run.json", "log.jsonl", CHECKPOINT)
# What an interrupted write of ours can leave behind (save_checkpoint's mkstemp names,
# write_json_atomic's): removed when a run starts in that folder, nothing else is.
TEMPORARY_PATTERNS = (f".{CHECKPOINT}.*.tmp", ".config.json.tmp", ".run.json.tmp", ".log.jsonl.tmp")


class RunError(ValueError):
    """A run folder, or a request on one, that cannot be honoured; one line."""


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def write_json_atomic(path: Path, payload) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, path)


def run_info(run: Path) -> dict:
    path = Path(run) / "run.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run}: not a training run (no run.json)")
    return json.loads(path.read_text())


def checkpoint_path(run: Path) -> Path:
    path = Path(run) / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint in this run")
    return path


def data_path(run: Path, override: Path | None) -> Path:
    if override is not None:
        return Path(override)
    return Path(run_info(run)["data"])


def remove_stale_temporaries(run: Path) -> list[Path]:
    """Delete the temporary files of ours that a killed process left in ``run``."""
    run = Path(run)
    if not run.is_dir():
        return []
    stale = sorted({p for pattern in TEMPORARY_PATTERNS for p in run.glob(pattern)})
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


# -- stopping a training cleanly -------------------------------------------------------


class StopRequest:
    """Set by the first SIGINT / SIGTERM; the trainer polls it between iterations."""

    def __init__(self):
        self.signal_name: str | None = None

    def __call__(self) -> bool:
        return self.signal_name is not None


@contextlib.contextmanager
def stop_on_signals(report=_stderr):
    """While inside, the first Ctrl-C (or SIGTERM) asks the training to stop after the
    current iteration; a second one aborts at once (KeyboardInterrupt; the last
    checkpoint is intact, as checkpoints are written atomically)."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request  # signal handlers can only be installed from the main thread
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def abort(signum, frame):
        raise KeyboardInterrupt

    def first(signum, frame):
        request.signal_name = signal.Signals(signum).name
        for sig in previous:
            signal.signal(sig, abort)
        report(
            f"{request.signal_name}: stopping after this iteration to save a checkpoint "
            "(Ctrl-C again to abort at once)"
        )

    for sig in previous:
        signal.signal(sig, first)
    try:
        yield request
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


# -- train -------------------------------------------------------------------------------


@dataclass
class TrainOutcome:
    state: object  # TrainState
    config: object  # TrainConfig
    last_record: dict
    seconds: float
    stopped_by: str | None  # signal name when a signal stopped the run early
    checkpoint: Path
    curves: Path | None = None  # RUN/curves.png, when the log had records


def _read_log(run: Path) -> list[str]:
    path = run / "log.jsonl"
    return path.read_text().splitlines() if path.is_file() else []


def _truncate_log(run: Path, iteration: int) -> None:
    """Drop log records past ``iteration`` (a killed run logged beyond its checkpoint;
    the resumed run logs those iterations again)."""
    kept = []
    for line in _read_log(run):
        try:
            if json.loads(line)["iteration"] <= iteration:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue  # a line cut short by the kill
    tmp = run / ".log.jsonl.tmp"
    tmp.write_text("".join(line + "\n" for line in kept))
    os.replace(tmp, run / "log.jsonl")


def _check_fresh_folder(run: Path) -> None:
    if (run / CHECKPOINT).exists():
        raise RunError(
            f"{run} already holds a run: use --resume to continue it, or choose another --out"
        )
    present = [name for name in RUN_FILES if (run / name).exists()]
    if present:
        raise RunError(
            f"{run} holds a run's files ({', '.join(present)}) but no checkpoint (it stopped "
            "before its first one): remove the folder or choose another --out"
        )


def _resume_config(run: Path, stored, iteration: int, iterations: int | None):
    if iterations is not None and iterations <= iteration:
        raise RunError(
            f"{run} is at iteration {iteration}: --iterations {iterations} would not train; "
            f"give more than {iteration}"
        )
    if iterations is None and iteration >= stored.iterations:
        raise RunError(
            f"{run} already finished ({iteration} of {stored.iterations} iterations): "
            f"give --iterations N with N > {iteration} to train further"
        )
    return dataclasses.replace(stored, iterations=iterations) if iterations else stored


def train_run(
    data: Path,
    run: Path,
    values: dict | None = None,
    *,
    preset: str = "default",
    resume: bool = False,
    iterations: int | None = None,
    stop_after: int | None = None,
    force: bool = False,
    progress: bool = True,
    report=_stderr,
) -> TrainOutcome:
    """Train (or, with ``resume``, continue) the run in ``run`` on the dataset ``data``.

    ``values``: TrainConfig values on top of the preset's for this dataset (a new run
    only; a resumed run keeps its stored config, except ``iterations`` to extend it).
    ``force``: resume even though the dataset differs from the one the run was trained
    on. Every check (config, dataset, device memory, the folder) runs before the
    first file is written."""
    from .checkpoint import read_attribute, read_fingerprint, save_checkpoint
    from .data.dataset import dataset_fingerprint, load_dataset
    from .device import get_device
    from .presets import config_for_dataset
    from .train import TrainConfig, Trainer, check_device_memory, load_train_state

    run, data = Path(run), Path(data)
    remove_stale_temporaries(run)
    device = get_device()
    state = None
    if resume:
        path = checkpoint_path(run)
        imported = read_attribute(path, "imported_from")
        if imported is not None:
            raise RunError(
                f"{run} holds a scene imported from {imported}: it can be evaluated, "
                "rendered and exported, not resumed (it has no optimizer state)"
            )
        state, stored, normalization = load_train_state(path, device)
        config = _resume_config(run, stored, state.iteration, iterations)
        dataset = load_dataset(
            data, "train", config.background, normalization, config.downsample, progress
        )
        stored_fingerprint = read_fingerprint(path)
        if (
            stored_fingerprint is not None
            and stored_fingerprint != dataset_fingerprint(dataset)
            and not force
        ):
            raise RunError(
                f"{data} is not the dataset {run} was trained on (its images or camera "
                "files differ): give the run's own data, or --force to resume anyway"
            )
    else:
        _check_fresh_folder(run)
        values = dict(values or {})
        if iterations is not None:
            values["iterations"] = iterations
        downsample = values.get("downsample", TrainConfig.downsample)
        background = values.get("background", TrainConfig.background)
        dataset = load_dataset(data, "train", background, None, downsample, progress)
        config = config_for_dataset(dataset, preset, values)
    for note in dataset.notes:
        report(f"note: {note}")
    check_device_memory(device, config, dataset)
    trainer = Trainer(config, dataset, device, state, tell=report)
    fingerprint = dataset_fingerprint(dataset)

    def on_checkpoint(train_state):
        save_checkpoint(run / CHECKPOINT, train_state, config, dataset.normalization, fingerprint)

    with stop_on_signals(report) as stop:
        run.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run / "config.json", json.loads(config.to_json()))
        write_json_atomic(run / "run.json", {"data": str(data.resolve())})
        if resume:
            _truncate_log(run, trainer.state.iteration)
        else:
            # From here on the folder always holds a checkpoint to resume from, even if
            # the process is killed before the first scheduled one.
            trainer.sync_host()
            on_checkpoint(trainer.state)
        report(f"device: {device.name}")
        camera = dataset.cameras[0]
        report(f"{len(dataset)} training images of {camera.width}x{camera.height} from {data}")
        with (run / "log.jsonl").open("a") as log_file:

            def on_check(record):
                log_file.write(json.dumps(record) + "\n")
                log_file.flush()

            trainer.train(
                until=stop_after,
                progress=progress,
                on_check=on_check,
                on_checkpoint=on_checkpoint,
                should_stop=stop,
            )
        on_checkpoint(trainer.state)
    state = trainer.state
    return TrainOutcome(
        curves=write_run_curves(run),
        state=state,
        config=config,
        last_record=state.log[-1] if state.log else {},
        seconds=trainer.timings["train_seconds"],
        stopped_by=stop.signal_name,
        checkpoint=run / CHECKPOINT,
    )


def write_run_curves(run: Path) -> Path | None:
    """RUN/curves.png from RUN/log.jsonl (None without records)."""
    from .pictures import write_curves

    log = Path(run) / "log.jsonl"
    return write_curves(log, Path(run) / "curves.png") if log.is_file() else None


# -- export and import -------------------------------------------------------------------

EXPORT_FORMATS = ("radfoam-ply", "points")


def export_run(run: Path, out: Path, fmt: str = "radfoam-ply", overwrite: bool = False) -> Path:
    """The run's foam as the official scene.ply (``radfoam-ply``) or a coloured point
    cloud (``points``), in the dataset's world frame; written atomically."""
    from .checkpoint import load_foam
    from .interop import write_point_cloud_ply, write_radfoam_ply

    if fmt not in EXPORT_FORMATS:
        raise RunError(f"unknown export format {fmt!r}; choose from {', '.join(EXPORT_FORMATS)}")
    out = Path(out)
    if out.exists() and not overwrite:
        raise RunError(f"{out} exists: pass --overwrite to replace it")
    if not out.parent.is_dir():
        raise RunError(f"{out.parent}: no such folder")
    foam, meta = load_foam(checkpoint_path(run))
    write = write_radfoam_ply if fmt == "radfoam-ply" else write_point_cloud_ply
    return write(out, foam, meta["normalization"], int(meta["n_shell"]))


def import_run(
    ply: Path, run: Path, data: Path, downsample: int = 1, background=None, report=_stderr
) -> dict:
    """A run folder holding the scene of ``ply`` (the official scene.ply, or one written
    by ``export_run``) for the dataset ``data``, which ``eval`` and ``render`` accept.
    A file without our header comments is the official model (fields.OFFICIAL_FIELD),
    in the dataset's world frame. Returns what was imported."""
    from .checkpoint import save_foam_checkpoint
    from .config import TrainConfig
    from .data.dataset import dataset_fingerprint, load_dataset
    from .interop import read_radfoam_ply
    from .presets import config_for_dataset

    run, data, ply = Path(run), Path(data), Path(ply)
    remove_stale_temporaries(run)
    _check_fresh_folder(run)
    if not ply.is_file():
        raise RunError(f"{ply}: no such file")
    background = background if background is not None else TrainConfig.background
    dataset = load_dataset(data, "train", background, None, downsample)
    scene = read_radfoam_ply(ply, world_normalization=dataset.normalization)
    if not scene.field_stated:
        report(
            f"note: {ply.name} does not say its field: read as the official model "
            f"(field {scene.foam.field!r})"
        )
    overrides = {"field": scene.foam.field, "sh_degree": scene.foam.sh_degree,
                 "downsample": downsample, "background": list(background)}  # fmt: skip
    config = config_for_dataset(dataset, "default", overrides)
    attrs = {
        "imported_from": str(ply.resolve()),
        "dataset_fingerprint": dataset_fingerprint(dataset),
    }
    created = not run.exists()
    run.mkdir(parents=True, exist_ok=True)
    try:
        save_foam_checkpoint(
            run / CHECKPOINT, scene.foam, config, scene.normalization, scene.n_shell, attrs
        )
        write_json_atomic(run / "config.json", json.loads(config.to_json()))
        write_json_atomic(
            run / "run.json", {"data": str(data.resolve()), "imported_from": str(ply)}
        )
    except BaseException:
        for name in RUN_FILES:
            (run / name).unlink(missing_ok=True)
        if created:
            run.rmdir()
        raise
    return {"points": scene.foam.n_points, "field": scene.foam.field,
            "sh_degree": scene.foam.sh_degree, "checkpoint": run / CHECKPOINT}  # fmt: skip


# -- view ------------------------------------------------------------------------------------


def _inserted_objects(insert: Path | None, normalization):
    """The objects of an --insert file (dataset frame) in the run's frame; None without."""
    if insert is None:
        return None
    from .objects import load_objects, transformed

    return [transformed(o, normalization.scale, normalization.centre) for o in load_objects(insert)]


def view_run(run: Path, data: Path | None = None, config=None, insert: Path | None = None):
    """A started FoamViewer (radfoam_cl/viewer.py) of the run's foam, offering the
    training cameras as views; ``insert``: a JSON file of objects (dataset frame)."""
    from .camera import scene_up
    from .device import get_device
    from .viewer import FoamViewer, ViewerConfig

    foam, meta, dataset = load_run(run, data, "train")
    objects = _inserted_objects(insert, meta["normalization"])
    views = [
        (Path(name).stem, camera)
        for name, camera in zip(dataset.image_names, dataset.cameras, strict=True)
    ]
    viewer = FoamViewer(
        foam,
        views,
        get_device(),
        config or ViewerConfig(),
        up=scene_up(dataset.cameras),
        objects=objects,
    )
    try:
        return viewer.start()
    except OSError as error:
        raise RunError(
            f"cannot serve on {viewer.config.host}:{viewer.config.port}: {error.strerror or error}"
        ) from None


# -- evaluate and render --------------------------------------------------------------------


def load_run(run: Path, data: Path | None, split: str):
    """(foam, checkpoint metadata, the split's dataset in the run's frame)."""
    from .checkpoint import load_foam
    from .config import TrainConfig
    from .data.dataset import load_dataset

    foam, meta = load_foam(checkpoint_path(run))
    config = TrainConfig.from_dict(json.loads(meta["config"]))
    dataset = load_dataset(
        data_path(run, data), split, config.background, meta["normalization"], config.downsample
    )
    return foam, meta, dataset


def evaluate_run(
    run: Path,
    data: Path | None = None,
    split: str = "test",
    progress=False,
    samples: int = 1,
    pictures: bool = True,
) -> dict:
    """Image metrics of the run's foam on a split of its (or another) dataset;
    ``samples``: rays per pixel side (rendering.render). With ``pictures``, writes
    RUN/eval/SPLIT/NAME.png (ground truth | render | error map) per image and refreshes
    RUN/curves.png; the result names them (``pictures``, ``curves``)."""
    from tqdm import tqdm

    from .data.images import write_image
    from .device import get_device
    from .evaluate import evaluate
    from .pictures import comparison_image

    foam, _, dataset = load_run(run, data, split)
    device = get_device()
    picture_dir = Path(run) / "eval" / split
    if pictures:
        picture_dir.mkdir(parents=True, exist_ok=True)

    def write_comparison(index, rgb):
        name = Path(dataset.image_names[index]).stem
        write_image(picture_dir / f"{name}.png", comparison_image(dataset.images[index], rgb))

    with tqdm(total=len(dataset), desc=f"evaluating {split}", disable=not progress) as bar:
        result = evaluate(
            foam,
            dataset,
            device,
            progress=lambda done, total: bar.update(1),
            samples=samples,
            images_out=write_comparison if pictures else None,
        )
    result["split"] = split
    result["samples"] = samples
    result["pictures"] = str(picture_dir) if pictures else None
    curves = write_run_curves(run) if pictures else None
    result["curves"] = str(curves) if curves else None
    return result


def render_run(
    run: Path,
    out_dir: Path,
    data: Path | None = None,
    split: str | None = None,
    orbit: int | None = None,
    depth: bool = False,
    overwrite: bool = False,
    progress: bool = False,
    samples: int = 1,
    camera_model: str = "pinhole",
    fov: float = 180.0,
    size: tuple[int, int] | None = None,
    extent: float | None = None,
    insert: Path | None = None,
    max_bounces: int = 8,
) -> list[Path]:
    """PNG images (and EXR depth, in dataset units) of a split's cameras or of ``orbit``
    views on a circle around the scene; ``camera_model`` other than "pinhole" renders
    from the same poses with a fisheye (``fov`` degrees across), an equirect panorama
    or an orthographic camera (``extent`` dataset units across; default: what the
    camera sees at the scene's focus point), at ``size`` (width, height) if given.
    ``insert``: a JSON file of objects (radfoam_cl/objects.py, load_objects) in the
    dataset's world frame, inserted with up to ``max_bounces`` surfaces per ray.
    Refuses to replace existing files unless ``overwrite``; checks that before
    writing any."""
    from tqdm import tqdm

    from .camera import focus_point, orbit_cameras, with_model
    from .data.images import write_image
    from .device import get_device
    from .rendering import render

    if (split is None) == (orbit is None):
        raise RunError("give exactly one of a split or an orbit")
    if insert is not None:
        from .objects import load_objects

        load_objects(insert)  # a bad file fails before anything is loaded or written
    foam, meta, dataset = load_run(run, data, split or "train")
    objects = _inserted_objects(insert, meta["normalization"])
    if orbit:
        cameras = orbit_cameras(dataset.cameras, orbit)
        names = [f"orbit_{i:03d}" for i in range(orbit)]
    else:
        cameras = dataset.cameras
        names = [Path(n).stem for n in dataset.image_names]
    if camera_model != "pinhole" or size is not None:
        _, distance = focus_point(dataset.cameras)
        run_extent = None if extent is None else extent * meta["normalization"].scale
        cameras = [with_model(c, camera_model, fov, size, run_extent, distance) for c in cameras]
    out_dir = Path(out_dir)
    targets = [out_dir / f"{name}.png" for name in names]
    if depth:
        targets += [out_dir / f"{name}_depth.exr" for name in names]
    existing = [p for p in targets if p.exists()]
    if existing and not overwrite:
        more = f" (and {len(existing) - 1} more)" if len(existing) > 1 else ""
        raise RunError(f"{existing[0]} exists{more}: pass --overwrite to replace")
    device = get_device()
    out_dir.mkdir(parents=True, exist_ok=True)
    scale = meta["normalization"].scale
    paths = []
    for camera, name in tqdm(
        list(zip(cameras, names, strict=True)), desc="rendering", disable=not progress
    ):
        image = render(
            foam, camera, device=device, samples=samples, objects=objects, max_bounces=max_bounces
        )
        path = out_dir / f"{name}.png"
        write_image(path, image.rgb)
        paths.append(path)
        if depth:
            write_image(out_dir / f"{name}_depth.exr", image.depth / scale)
    return paths
