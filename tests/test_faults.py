"""Faults during training (issue 14): SIGKILL at several moments (a checkpoint write
included, through a test-only pause inside it), SIGINT once and during start-up. After
each, the checkpoint is the last complete one, no temporary file survives the next
start, and resuming reaches the parameters of an uninterrupted run bit for bit."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import tiny_config
from radfoam_cl.cli.main import cli

from radfoam_cl.checkpoint import PAUSE_ENV, load_foam

ITERATIONS = 240
CHECKPOINT_EVERY = 40


@pytest.fixture(scope="module")
def config_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "config.json"
    config = tiny_config(
        iterations=ITERATIONS,
        check_every=5,
        checkpoint_every=CHECKPOINT_EVERY,
        densify_from=0.25,
        densify_every=0.25,
        densify_until=0.5,
        target_points=1800,
    )
    path.write_text(config.to_json())
    return path


@pytest.fixture(scope="module")
def uninterrupted(tiny_scene, config_path, tmp_path_factory):
    run = tmp_path_factory.mktemp("straight") / "run"
    result = CliRunner().invoke(
        cli, ["train", str(tiny_scene), "--out", str(run), "--config", str(config_path), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    return load_foam(run / "checkpoint.h5")[0]


def start_training(data, run, config_path, env=None):
    """`radfoam train` in a child process, started as the console script starts it."""
    command = [sys.executable, "-c", "from radfoam_cl.cli.entry import main; main()"]
    command += ["train", str(data), "--out"]
    command += [str(run), "--config", str(config_path), "--quiet"]
    return subprocess.Popen(
        command,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_interruptible,
    )


def _interruptible():
    """Ctrl-C's default action in the child, as in a terminal: a shell that started the
    test suite in the background (`make test &`) makes its children ignore SIGINT, and
    the child would inherit that."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def wait_for(condition, timeout=120.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def logged_iterations(run):
    path = run / "log.jsonl"
    return len(path.read_text().splitlines()) * 5 if path.exists() else 0


def checkpoint_iteration(run):
    return int(load_foam_meta(run)["iteration"])


def load_foam_meta(run):
    return load_foam(run / "checkpoint.h5")[1]


def temporaries(run):
    return [p.name for p in run.iterdir() if p.name.startswith(".")]


def resume_and_compare(data, run, uninterrupted):
    result = CliRunner().invoke(cli, ["train", str(data), "--out", str(run), "--resume", "--quiet"])
    assert result.exit_code == 0, result.output
    assert temporaries(run) == []
    foam = load_foam(run / "checkpoint.h5")[0]
    for name in ("points", "density_raw", "sh"):
        np.testing.assert_array_equal(getattr(foam, name), getattr(uninterrupted, name), name)


def test_sigkill_inside_a_checkpoint_write_keeps_the_previous_one(
    tiny_scene, config_path, uninterrupted, tmp_path
):
    run = tmp_path / "run"
    paused_at = 2 * CHECKPOINT_EVERY
    child = start_training(tiny_scene, run, config_path, {PAUSE_ENV: str(paused_at)})
    wait_for(lambda: "checkpoint write paused" in _peek(child))
    child.kill()
    child.wait()
    assert checkpoint_iteration(run) == CHECKPOINT_EVERY  # the previous, complete one
    assert any(name.endswith(".tmp") for name in temporaries(run))  # the orphan ...
    resume_and_compare(tiny_scene, run, uninterrupted)  # ... gone at the next start


@pytest.mark.parametrize("after", [0, 60, 130], ids=["before-first-check", "mid", "late"])
def test_sigkill_during_training_resumes_to_the_same_parameters(
    after, tiny_scene, config_path, uninterrupted, tmp_path
):
    run = tmp_path / "run"
    child = start_training(tiny_scene, run, config_path)
    wait_for(lambda: (run / "checkpoint.h5").exists() and logged_iterations(run) >= after)
    child.kill()
    child.wait()
    assert checkpoint_iteration(run) <= max(after, logged_iterations(run))
    resume_and_compare(tiny_scene, run, uninterrupted)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_saves_the_current_iteration_and_exits_130(
    signum, tiny_scene, config_path, uninterrupted, tmp_path
):
    run = tmp_path / "run"
    child = start_training(tiny_scene, run, config_path)
    wait_for(lambda: logged_iterations(run) >= 50)
    child.send_signal(signum)
    _, stderr = child.communicate(timeout=120)
    assert child.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "resume with: radfoam train" in stderr
    stopped = checkpoint_iteration(run)
    assert 50 <= stopped < ITERATIONS
    assert f"{signum.name} at iteration {stopped}/{ITERATIONS}" in stderr
    assert temporaries(run) == []
    resume_and_compare(tiny_scene, run, uninterrupted)


@pytest.mark.parametrize("delay", [0.3, 0.8], ids=["at-0.3s", "at-0.8s"])
def test_sigint_during_start_up_exits_quietly(delay, tiny_scene, config_path, tmp_path):
    child = start_training(tiny_scene, tmp_path / "run", config_path)
    time.sleep(delay)  # importing (numpy, pyopencl), loading the data, or training
    child.send_signal(signal.SIGINT)
    _, stderr = child.communicate(timeout=120)
    assert child.returncode == 130, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr


def _peek(child):
    """What the child wrote to stderr so far (without waiting for it to end)."""
    import selectors

    selector = selectors.DefaultSelector()
    selector.register(child.stderr, selectors.EVENT_READ)
    chunks = []
    while selector.select(timeout=0):
        line = child.stderr.readline()
        if not line:
            break
        chunks.append(line)
    _peek.seen = getattr(_peek, "seen", "") + "".join(chunks)
    return _peek.seen


@pytest.fixture(autouse=True)
def _fresh_peek():
    _peek.seen = ""
    yield


def test_only_our_temporaries_are_removed(tmp_path):
    from radfoam_cl.run import RUN_FILES, remove_stale_temporaries

    run = tmp_path / "run"
    run.mkdir()
    for name in RUN_FILES:
        (run / name).write_text("x")
    for name in (".checkpoint.h5.abc123.tmp", ".config.json.tmp", "notes.txt"):
        (run / name).write_text("x")
    removed = remove_stale_temporaries(run)
    assert sorted(p.name for p in removed) == [".checkpoint.h5.abc123.tmp", ".config.json.tmp"]
    assert sorted(p.name for p in run.iterdir()) == sorted([*RUN_FILES, "notes.txt"])


def test_a_killed_ingests_temporary_folder_goes_at_the_next_ingest(tmp_path):
    from radfoam_cl.data.images import write_image
    from radfoam_cl.data.ingest import IngestError, ingest

    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):  # noise: SfM fails fast, after the stale folder is gone
        write_image(photos / f"n{i}.png", rng.uniform(size=(48, 48, 3)))
    stale = tmp_path / "out" / ".d.ingest.abc123"
    (stale / "images").mkdir(parents=True)
    with pytest.raises(IngestError, match="SfM registered no images"):
        ingest(photos, tmp_path / "out" / "d", progress=False)
    assert not stale.exists() and list((tmp_path / "out").iterdir()) == []


def test_a_second_ctrl_c_aborts_at_once_and_keeps_a_complete_checkpoint(
    tiny_scene, config_path, uninterrupted, tmp_path
):
    run = tmp_path / "run"
    paused_at = 2 * CHECKPOINT_EVERY  # the first Ctrl-C lands inside this write's pause
    child = start_training(tiny_scene, run, config_path, {PAUSE_ENV: str(paused_at)})
    wait_for(lambda: "checkpoint write paused" in _peek(child))
    child.send_signal(signal.SIGINT)  # asks to stop after the iteration ...
    time.sleep(0.5)
    child.send_signal(signal.SIGINT)  # ... and the second aborts at once
    _, stderr = child.communicate(timeout=120)
    assert child.returncode == 130, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr
    assert checkpoint_iteration(run) == CHECKPOINT_EVERY  # the previous, complete one
    resume_and_compare(tiny_scene, run, uninterrupted)


SIGNALS_ITSELF = """
import os, signal, sys, time
sys.path.insert(0, sys.argv[1])
from radfoam_cl.cli.entry import interrupt
signal.signal(signal.SIGINT, interrupt)
if sys.argv[2] == "import":
    import raises_sigint_on_import  # noqa: F401
else:
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)
    except KeyboardInterrupt:
        sys.exit(7)
"""


@pytest.mark.parametrize("where", ["import", "code"])
def test_sigint_inside_an_import_ends_at_once_and_elsewhere_raises(where, tmp_path):
    """The console script's SIGINT handler, with the signal delivered at a known point:
    inside a module being imported it ends the process with 130 and one line (numpy
    would turn a KeyboardInterrupt there into an ImportError); in ordinary code it is
    Python's KeyboardInterrupt."""
    module = tmp_path / "raises_sigint_on_import.py"
    module.write_text(
        "import os, signal, time\nos.kill(os.getpid(), signal.SIGINT)\ntime.sleep(5)\n"
    )
    child = subprocess.run(
        [sys.executable, "-c", SIGNALS_ITSELF, str(tmp_path), where],
        capture_output=True,
        text=True,
        timeout=60,
        preexec_fn=_interruptible,
    )
    if where == "import":
        assert (child.returncode, child.stderr) == (130, "interrupted\n")
    else:
        assert (child.returncode, child.stderr) == (7, "")
