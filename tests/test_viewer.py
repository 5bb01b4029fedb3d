"""`radfoam view` in a real browser: headless Chromium loads the page, the first
full-resolution frame arrives, and the screenshot shows the scene the tracer rendered.

`make test` installs Debian's chromium when it is missing (tests/ensure_chromium.sh);
only where it cannot be installed is the browser test skipped, and it says why."""

import base64
import io
import json
import shutil
import socket
import subprocess
import time
import urllib.request

import numpy as np
import pytest
from conftest import random_foam

from radfoam_cl.camera import Camera, look_at
from radfoam_cl.rendering import render
from radfoam_cl.viewer import FoamViewer, ViewerConfig, camera_from_view

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
WINDOW = (640, 480)
DEBUG_SCREENSHOT = __import__("os").environ.get("RADFOAM_TEST_SCREENSHOT")  # save it there


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_view_camera_follows_viser_conventions():
    """viser's camera: OpenCV axes, wxyz/position = camera-to-world, vertical FOV."""
    from viser import transforms

    c2w = look_at([0.0, -3.0, 1.0], [0.0, 0.0, 0.0])
    wxyz = transforms.SO3.from_matrix(c2w[:3, :3]).wxyz
    camera = camera_from_view(wxyz, c2w[:3, 3], np.radians(60), 400, 300, scale=0.5)
    assert (camera.width, camera.height) == (200, 150)
    assert np.allclose(camera.c2w, c2w)
    assert camera.fy == pytest.approx(75 / np.tan(np.radians(30)))
    capped = camera_from_view(wxyz, c2w[:3, 3], 1.0, 4000, 3000, max_side=1000)
    assert (capped.width, capped.height) == (1000, 750)


class Browser:
    """Headless Chromium driven through the DevTools protocol."""

    def __init__(self):
        self.port = free_port()
        self.process = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu-sandbox",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             f"--remote-debugging-port={self.port}", f"--window-size={WINDOW[0]},{WINDOW[1]}",
             "--user-data-dir=" + self._profile(), "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        self.socket = self._connect()
        self.next_id = 0

    def _profile(self):
        import tempfile

        self.profile = tempfile.mkdtemp(prefix="radfoam-chromium-")
        return self.profile

    def _connect(self):
        from websockets.sync.client import connect

        deadline = time.time() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json") as r:
                    pages = [t for t in json.load(r) if t["type"] == "page"]
                if pages:
                    return connect(pages[0]["webSocketDebuggerUrl"], max_size=None)
            except OSError:
                pass
            if time.time() > deadline:
                raise RuntimeError("chromium did not start its DevTools endpoint")
            time.sleep(0.2)

    def call(self, method, **params):
        self.next_id += 1
        self.socket.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv(timeout=60))
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), np.float64) / 255

    def close(self):
        self.socket.close()
        self.process.terminate()
        self.process.wait(timeout=10)
        shutil.rmtree(self.profile, ignore_errors=True)


def centre(image, fraction=0.3):
    h, w = image.shape[:2]
    dh, dw = int(h * fraction / 2), int(w * fraction / 2)
    return image[h // 2 - dh : h // 2 + dh, w // 2 - dw : w // 2 + dw]


def resized(image, shape):
    from PIL import Image

    pil = Image.fromarray((np.clip(image, 0, 1) * 255).astype(np.uint8))
    return np.asarray(pil.resize((shape[1], shape[0]), Image.BILINEAR), np.float64) / 255


@pytest.mark.skipif(
    CHROMIUM is None,
    reason="no chromium: make test installs Debian's as root with apt-get "
    "(tests/ensure_chromium.sh says why it could not)",
)
def test_the_page_shows_the_scene_in_a_real_browser(device, rng):
    foam = random_foam(rng, n_points=400, sh_degree=1, density_mean=1.0, sh_std=0.8)
    view = Camera.pinhole(64, 48, 60.0, 60.0, 32.0, 24.0, look_at([0.3, -2.6, 0.8], [0, 0, 0]))
    viewer = FoamViewer(
        foam, [("front", view)], device, ViewerConfig(port=free_port(), rest_seconds=0.2)
    ).start()
    browser = Browser()
    try:
        browser.call("Page.enable")
        browser.call("Emulation.setDeviceMetricsOverride", width=WINDOW[0], height=WINDOW[1],
                     deviceScaleFactor=1, mobile=False)  # fmt: skip
        browser.call("Page.navigate", url=viewer.url)
        assert viewer.full_frame_sent.wait(timeout=90), "no full-resolution frame was sent"
        (frame,) = viewer.frames.values()
        # The browser's camera is the training view it was sent to (same pose).
        assert np.allclose(frame.camera.c2w, view.c2w, atol=1e-4)
        time.sleep(2.0)  # let the page decode and draw the frame
        shot = browser.screenshot()
    finally:
        browser.close()
        viewer.stop()
    assert shot.shape[:2] == (WINDOW[1], WINDOW[0])
    if DEBUG_SCREENSHOT:
        from PIL import Image

        Image.fromarray((shot * 255).astype(np.uint8)).save(DEBUG_SCREENSHOT)
    # The tracer's own image of that camera, as the page stretches it over the canvas.
    direct = render(foam, frame.camera, device=device).rgb
    assert np.abs(direct - frame.rgb).max() < 1e-6
    page, expected = centre(shot), centre(resized(direct, shot.shape))
    correlation = np.corrcoef(page.ravel(), expected.ravel())[0, 1]
    assert correlation > 0.9, f"the page does not show the render (correlation {correlation:.3f})"
    assert np.abs(page - expected).mean() < 0.06


def test_viewer_renders_inserted_objects_while_their_box_is_ticked(device, rng):
    """What the page shows is rf.render of the browser's camera, objects included."""
    import types

    from viser import transforms

    import radfoam_cl as rf

    foam = random_foam(rng, n_points=300, density_mean=1.0)
    objects = [rf.Sphere((0.0, 0.0, 0.0), 0.4, rf.Opaque((0.0, 1.0, 0.0)))]
    viewer = FoamViewer(foam, [], device, objects=objects)
    c2w = look_at([0.0, -2.0, 0.0], [0.0, 0.0, 0.0])
    browser_camera = types.SimpleNamespace(
        wxyz=transforms.SO3.from_matrix(c2w[:3, :3]).wxyz, position=c2w[:3, 3],
        fov=np.radians(50), image_width=32, image_height=24,
    )  # fmt: skip
    shown = viewer.render_view(browser_camera, 1.0)
    assert (
        np.abs(shown.rgb - rf.render(foam, shown.camera, objects=objects, device=device).rgb).max()
        < 1e-6
    )
    viewer.show_objects = False
    hidden = viewer.render_view(browser_camera, 1.0)
    assert np.abs(hidden.rgb - rf.render(foam, shown.camera, device=device).rgb).max() < 1e-6
    assert np.abs(shown.rgb - hidden.rgb).max() > 0.1


def test_view_command_refuses_a_folder_that_is_not_a_run(tmp_path):
    from click.testing import CliRunner
    from radfoam_cl.cli.main import cli

    result = CliRunner().invoke(cli, ["view", str(tmp_path)])
    assert result.exit_code == 1 and "no checkpoint in this run" in result.output
    assert "Traceback" not in result.output
