"""radfoam_cl: differentiable volumetric ray tracing of Delaunay foams in OpenCL C."""

__version__ = "0.1.0"

from .camera import Camera, look_at
from .device import DeviceError, KernelBuildError, choose_device, get_device, list_devices
from .foam import Foam, Gradients
from .render import (
    RenderConfig,
    RenderOutput,
    TracedRays,
    render,
    render_rays,
    trace,
    trace_camera,
)

__all__ = [
    "Camera",
    "DeviceError",
    "Foam",
    "Gradients",
    "KernelBuildError",
    "RenderConfig",
    "RenderOutput",
    "__version__",
    "choose_device",
    "get_device",
    "list_devices",
    "look_at",
    "render",
    "render_rays",
    "trace",
    "trace_camera",
    "TracedRays",
]
