"""radfoam_cl: differentiable volumetric ray tracing of Delaunay foams in OpenCL C.

The public names below load their modules on first use (PEP 562), so that importing
the package (as the `radfoam` command does first) is instant and a Ctrl-C during
start-up reaches the command's own handler."""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> the module that defines it
_EXPORTS = {
    "Camera": "camera",
    "look_at": "camera",
    "DeviceError": "device",
    "KernelBuildError": "device",
    "choose_device": "device",
    "get_device": "device",
    "list_devices": "device",
    "Foam": "foam",
    "Gradients": "foam",
    "lpips": "perceptual",
    "Sphere": "objects",
    "Plane": "objects",
    "Mirror": "objects",
    "Glass": "objects",
    "Opaque": "objects",
    "RenderConfig": "rendering",
    "RenderOutput": "rendering",
    "TracedRays": "rendering",
    "render": "rendering",
    "render_rays": "rendering",
    "trace": "rendering",
    "trace_camera": "rendering",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'radfoam_cl' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(__all__)
