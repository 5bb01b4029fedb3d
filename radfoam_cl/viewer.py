"""A browser viewer of a trained foam, on viser (nerfstudio's viewer library).

The server renders with the OpenCL tracer from each browser's camera and sends the
image as the page's background: at reduced resolution while the camera moves, at full
resolution once it has rested. The page shows the FPS, the point count, the training
cameras as views to jump to, a depth toggle and, with inserted objects, their toggle.
Renders are serialized (one OpenCL queue), so several browsers share the device in turn.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera


@dataclass(frozen=True)
class ViewerConfig:
    host: str = "127.0.0.1"  # localhost only unless asked: the viewer has no login
    port: int = 8080
    moving_scale: float = 0.25  # resolution while the camera moves, of the full one
    rest_seconds: float = 0.3  # still for this long: render at full resolution
    max_side: int = 1280  # longest image side rendered at full resolution
    jpeg_quality: int = 90


@dataclass
class Frame:
    """What was last sent to a browser (tests compare it with the page's pixels)."""

    camera: Camera
    rgb: np.ndarray  # [H, W, 3] in [0, 1], what the page shows
    full: bool  # at full resolution
    seconds: float  # render time


def camera_from_view(
    wxyz, position, fov_y: float, width: int, height: int, scale: float = 1.0, max_side=1280
) -> Camera:
    """A pinhole camera for a viser view: ``wxyz`` and ``position`` are the OpenCV
    camera-to-world rotation and translation (viser's convention), ``fov_y`` the
    vertical field of view; rendered at ``scale`` of the canvas, at most ``max_side``."""
    from viser import transforms

    shrink = min(scale, max_side / max(width, height, 1))
    w, h = max(8, round(width * shrink)), max(8, round(height * shrink))
    c2w = np.eye(4)
    c2w[:3, :3] = transforms.SO3(np.asarray(wxyz, np.float64)).as_matrix()
    c2w[:3, 3] = position
    focal = 0.5 * h / np.tan(0.5 * fov_y)
    return Camera.pinhole(w, h, focal, focal, 0.5 * w, 0.5 * h, c2w)


def depth_picture(depth: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Depth in turbo, near to far over the 2nd to 98th percentile of covered pixels."""
    from matplotlib import colormaps

    covered = depth[alpha > 0.5]
    if covered.size == 0:
        return np.zeros((*depth.shape, 3))
    low, high = np.percentile(covered, [2, 98])
    scaled = np.clip((depth - low) / max(high - low, 1e-9), 0, 1)
    return colormaps["turbo"](scaled)[..., :3] * (alpha[..., None] > 0.5)


# How often _serve_client sets a new browser's first view again while the browser
# still reports another camera (about 0.05 s apart: up to 10 s). 40 (2 s) were too few
# for a browser starting beside two training runs on two cores: it reported its
# default camera after them, and that was the view shown (the browser test failed so).
FIRST_VIEW_TRIES = 200


@dataclass
class _ClientState:
    moved: threading.Event = field(default_factory=threading.Event)
    last_move: float = 0.0
    full_sent: bool = False
    view_tries: int = 0  # times the first view was set again (see _serve_client)


class FoamViewer:
    """Serves ``foam`` to browsers; ``views``: (name, Camera) pairs to offer."""

    def __init__(
        self, foam, views, device, config: ViewerConfig = ViewerConfig(), up=None, objects=None
    ):
        """``objects``: inserted mirrors / glass / opaque shapes (radfoam_cl/objects.py) in
        the foam's frame, shown while the page's "Inserted objects" box is ticked."""
        self.foam, self.views, self.device, self.config = foam, list(views), device, config
        self.objects = list(objects or [])
        self.show_objects = bool(self.objects)
        self.up = np.asarray(up if up is not None else (0.0, 0.0, 1.0), np.float64)
        self.server = None
        self.frames: dict[int, Frame] = {}  # client id -> its last frame
        self.full_frame_sent = threading.Event()
        self._render_lock = threading.Lock()
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self.show_depth = False
        self._reported: set[str] = set()

    # -- server ------------------------------------------------------------------------

    def start(self) -> FoamViewer:
        import viser

        self.server = viser.ViserServer(host=self.config.host, port=self.config.port, verbose=False)
        self.server.scene.set_up_direction(tuple(float(v) for v in self.up))
        self._add_controls()
        self.server.on_client_connect(self._on_connect)
        return self

    @property
    def url(self) -> str:
        return f"http://{self.config.host}:{self.server.get_port()}"

    def stop(self) -> None:
        self._stopping.set()
        for thread in self._threads:
            thread.join(timeout=5)
        if self.server is not None:
            self.server.stop()

    def _add_controls(self) -> None:
        gui = self.server.gui
        self.status = gui.add_markdown(f"{self.foam.n_points:,} points ({self.foam.field} field)")
        depth = gui.add_checkbox("Show depth", initial_value=False)

        @depth.on_update
        def _(_event):
            self.show_depth = depth.value
            self._redraw_all()

        if self.objects:
            inserted = gui.add_checkbox("Inserted objects", initial_value=True)

            @inserted.on_update
            def _(_event):
                self.show_objects = inserted.value
                self._redraw_all()

        if self.views:
            names = [name for name, _ in self.views]
            view = gui.add_dropdown("Training view", options=names, initial_value=names[0])

            @view.on_update
            def _(event):
                camera = dict(self.views)[view.value]
                if event.client is not None:
                    self._set_view(event.client, camera)

        self._states: dict[int, _ClientState] = {}

    def _redraw_all(self) -> None:
        for state in self._states.values():
            state.full_sent = False
            state.moved.set()

    def _set_view(self, client, camera: Camera) -> None:
        from viser import transforms

        c2w = camera.c2w
        with client.atomic():
            client.camera.fov = 2.0 * np.arctan(0.5 * camera.height / camera.fy)
            client.camera.position = c2w[:3, 3]
            client.camera.wxyz = transforms.SO3.from_matrix(c2w[:3, :3]).wxyz

    def _on_connect(self, client) -> None:
        state = _ClientState()
        self._states[client.client_id] = state

        @client.camera.on_update
        def _(_camera):
            state.last_move = time.perf_counter()
            state.full_sent = False
            state.moved.set()

        if self.views:
            self._set_view(client, self.views[0][1])
        thread = threading.Thread(
            target=self._serve_client, args=(client, state), daemon=True, name="radfoam-view"
        )
        self._threads.append(thread)
        thread.start()

    def _report(self, message: str) -> None:
        if message not in self._reported:
            self._reported.add(message)
            print(message, file=sys.stderr, flush=True)

    # -- rendering -----------------------------------------------------------------------

    def _serve_client(self, client, state: _ClientState) -> None:
        while not self._stopping.is_set():
            state.moved.wait(timeout=0.1)
            if self._stopping.is_set() or client.client_id not in self.server.get_clients():
                break
            if state.full_sent and not state.moved.is_set():
                continue
            state.moved.clear()
            try:
                camera = client.camera
                camera.update_timestamp  # noqa: B018 (raises until the browser reported)
            except AssertionError:
                continue
            if self.views and state.view_tries < FIRST_VIEW_TRIES:
                # A browser reports its own default camera as it comes up, and that report
                # can overwrite the view set on connect (seen under load): until it
                # reports the first view's position, set that view again, a bounded
                # number of times (a user may have moved meanwhile).
                target = self.views[0][1].c2w[:3, 3]
                if np.allclose(camera.position, target, atol=1e-4):
                    state.view_tries = FIRST_VIEW_TRIES
                else:
                    state.view_tries += 1
                    self._set_view(client, self.views[0][1])
                    time.sleep(0.05)
                    state.moved.set()
                    continue
            resting = time.perf_counter() - state.last_move >= self.config.rest_seconds
            scale = 1.0 if resting else self.config.moving_scale
            try:
                self._render_and_send(client, scale)
            except Exception as error:  # keep serving; say what went wrong, once per kind
                self._report(f"radfoam view: a frame failed: {type(error).__name__}: {error}")
                state.full_sent = True
                continue
            state.full_sent = resting
            if not resting:
                state.moved.set()  # come back for the full-resolution frame

    def render_view(self, client_camera, scale: float) -> Frame:
        from .rendering import render

        camera = camera_from_view(
            client_camera.wxyz,
            client_camera.position,
            client_camera.fov,
            client_camera.image_width,
            client_camera.image_height,
            scale,
            self.config.max_side,
        )
        with self._render_lock:
            t0 = time.perf_counter()
            objects = self.objects if self.show_objects else None
            out = render(self.foam, camera, device=self.device, objects=objects)
            seconds = time.perf_counter() - t0
        rgb = depth_picture(out.depth, out.alpha) if self.show_depth else out.rgb
        return Frame(camera, np.clip(rgb, 0, 1), scale >= 1.0, seconds)

    def _render_and_send(self, client, scale: float) -> None:
        frame = self.render_view(client.camera, scale)
        client.scene.set_background_image(
            (frame.rgb * 255).round().astype(np.uint8),
            format="jpeg",
            jpeg_quality=self.config.jpeg_quality,
        )
        self.frames[client.client_id] = frame
        fps = 1.0 / max(frame.seconds, 1e-6)
        resolution = f"{frame.camera.width}x{frame.camera.height}"
        self.status.content = (
            f"{self.foam.n_points:,} points ({self.foam.field} field)  \n"
            f"{fps:.1f} FPS at {resolution}{'' if frame.full else ' (moving)'}"
        )
        if frame.full:
            self.full_frame_sent.set()
