"""Choosing the OpenCL device and building the kernels in ``cl/`` for it.

Selection (``RADFOAM_CL_DEVICE`` first, else a GPU, else a CPU) is deterministic: all
devices are ranked by a fixed key, never by the order the ICD loader happens to list
platforms in (two PoCL builds, PyPI's and Debian's, may both be installed).
"""

from __future__ import annotations

import functools
import os
import re
from dataclasses import dataclass
from importlib import resources

import numpy as np

ENV_VAR = "RADFOAM_CL_DEVICE"
# Rays per work-item of the packet kernels on CPU devices (1: the scalar kernels).
LANES_ENV_VAR = "RADFOAM_CL_LANES"
# One float vector register's width where it holds 16 floats (AVX-512), else 8: on a
# 2-core Zen 5 with AVX-512, 16 lanes traced 1.3x faster than 8; on a 2-core Zen 3 with
# AVX2, where a 16-lane vector is two registers, 8 lanes trained 12% faster per crop
# than 16 (benchmarks/README.md).
CPU_LANES = (8, 16)
LOCAL_SIZE = 64

NO_PLATFORM_HELP = (
    "no OpenCL platform found: install the CPU OpenCL runtime with "
    "`pip install 'radfoam_cl[pocl]'` (PoCL), or a GPU vendor's OpenCL driver"
)


class DeviceError(RuntimeError):
    """No usable OpenCL device, or RADFOAM_CL_DEVICE names none."""


class KernelBuildError(RuntimeError):
    """An OpenCL C source failed to compile; the message carries the build log."""


@dataclass(frozen=True)
class DeviceInfo:
    platform_index: int
    device_index: int
    platform_name: str
    platform_version: str
    device_name: str
    device_type: str  # "gpu", "cpu", "accelerator" or "other"

    @property
    def label(self) -> str:
        return f"{self.platform_index}:{self.device_index}"

    @property
    def description(self) -> str:
        return (
            f"{self.device_name} [{self.device_type}] on {self.platform_name} "
            f"({self.platform_version})"
        )


@dataclass(frozen=True)
class DeviceChoice:
    info: DeviceInfo
    reason: str


def _cl():
    import pyopencl as cl

    return cl


def _type_name(device_type: int) -> str:
    cl = _cl()
    kinds = [cl.device_type.GPU, cl.device_type.CPU, cl.device_type.ACCELERATOR]
    if sum(bool(device_type & kind) for kind in kinds) > 1:
        # A simulator: Oclgrind claims to be every kind at once. Never the automatic
        # choice's "first GPU"; it runs the one-ray-per-work-item kernels, as a GPU does.
        return "other"
    if device_type & cl.device_type.GPU:
        return "gpu"
    if device_type & cl.device_type.CPU:
        return "cpu"
    if device_type & cl.device_type.ACCELERATOR:
        return "accelerator"
    return "other"


def _platforms():
    cl = _cl()
    try:
        return cl.get_platforms()
    except cl.LogicError as exc:  # clGetPlatformIDs fails with PLATFORM_NOT_FOUND_KHR
        raise DeviceError(NO_PLATFORM_HELP) from exc


def list_devices() -> list[DeviceInfo]:
    """Every OpenCL device of every platform, with stable indices."""
    infos = []
    for p_index, platform in enumerate(_platforms()):
        try:
            devices = platform.get_devices()
        except Exception:  # a broken ICD must not hide the others
            continue
        for d_index, device in enumerate(devices):
            infos.append(
                DeviceInfo(
                    platform_index=p_index,
                    device_index=d_index,
                    platform_name=platform.name.strip(),
                    platform_version=platform.version.strip(),
                    device_name=device.name.strip(),
                    device_type=_type_name(device.type),
                )
            )
    return infos


_TYPE_RANK = {"gpu": 0, "accelerator": 1, "cpu": 2, "other": 3}
POCL_PLATFORM = "portable computing language"  # PoCL's platform name, lower case


def _rank(info: DeviceInfo):
    # GPUs first; of CPU runtimes PoCL, the one the kernels are tuned and tested on
    # (Intel's CPU runtime, which sorts before it by name, ran the training backward
    # 6-14x slower and miscompiles it where rays stop at max_steps: benchmarks/README.md);
    # then a fixed, content-based order so the choice never depends on the ICD loader's
    # platform order.
    pocl = POCL_PLATFORM in info.platform_name.lower()
    return (
        _TYPE_RANK[info.device_type],
        not (info.device_type == "cpu" and pocl),
        info.platform_name,
        info.platform_version,
        info.device_name,
        info.platform_index,
        info.device_index,
    )


PROBE_SOURCE = "__kernel void probe(__global int *out) { out[get_global_id(0)] = 1; }"


@functools.cache
def build_failure(info: DeviceInfo) -> str | None:
    """Why ``info``'s compiler cannot build a one-line kernel (the log's first error
    line), or None where it can. A PoCL whose LLVM predates the CPU fails every build
    this way ("unknown target CPU 'generic'": PyPI's PoCL 3.0 has LLVM 14, which does
    not know AMD Zen 5), so the automatic choice skips such a device."""
    cl = _cl()
    try:
        device = _cl().get_platforms()[info.platform_index].get_devices()[info.device_index]
        cl.Program(cl.Context([device]), PROBE_SOURCE).build()
    except Exception as exc:  # any failure means: not usable
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        errors = [line for line in lines if "error" in line.lower() and "clBuild" not in line]
        return (errors or lines or [type(exc).__name__])[0][:200]
    return None


def _automatic_choice(infos: list[DeviceInfo]) -> DeviceChoice:
    """The first device by _rank whose compiler works."""
    ranked = sorted(infos, key=_rank)
    best = next((info for info in ranked if build_failure(info) is None), ranked[0])
    why = "first GPU" if best.device_type == "gpu" else "no GPU found; first CPU device"
    return _first_that_builds(ranked, f"{why} (set {ENV_VAR} to choose another)")


def _first_that_builds(candidates: list[DeviceInfo], why: str) -> DeviceChoice:
    """The first of ``candidates`` that builds kernels, the others' failures in the
    reason; a DeviceError saying what failed and what to install if none does."""
    skipped = []
    for info in candidates:
        failure = build_failure(info)
        if failure is None:
            if skipped:
                why += f"; skipped, as it cannot build kernels: {'; '.join(skipped)}"
            return DeviceChoice(info, why)
        skipped.append(f"{info.label} {info.description}: {failure}")
    raise DeviceError(
        "no OpenCL device can build kernels: "
        + "; ".join(skipped)
        + ". PyPI's PoCL (LLVM 14) does not know CPUs newer than it (AMD Zen 5): install "
        "your distribution's PoCL (Debian/Ubuntu: `apt-get install pocl-opencl-icd`) "
        "or a GPU driver"
    )


def choose_device(spec: str | None = None) -> DeviceChoice:
    """The device radfoam_cl would use, and why.

    ``spec`` (default: the ``RADFOAM_CL_DEVICE`` variable) is ``P:D`` (platform and
    device index as `radfoam devices` lists them), a plain device index into that
    list, or a case-insensitive substring of platform name, device name or type
    (``pocl``, ``gpu``, ``nvidia`` ...)."""
    infos = list_devices()
    if not infos:
        raise DeviceError(NO_PLATFORM_HELP)
    if spec is None:
        spec = os.environ.get(ENV_VAR) or None
    if spec is None:
        return _automatic_choice(infos)
    spec = spec.strip()
    match = re.fullmatch(r"(\d+):(\d+)", spec)
    if match:
        wanted = (int(match.group(1)), int(match.group(2)))
        for info in infos:
            if (info.platform_index, info.device_index) == wanted:
                return DeviceChoice(info, f"{ENV_VAR}={spec}")
        raise DeviceError(f"{ENV_VAR}={spec}: no such platform:device (see `radfoam devices`)")
    ranked = sorted(infos, key=_rank)
    if spec.isdigit():
        index = int(spec)
        if index < len(ranked):
            return DeviceChoice(ranked[index], f"{ENV_VAR}={spec}")
        raise DeviceError(f"{ENV_VAR}={spec}: only {len(ranked)} device(s) (see `radfoam devices`)")
    needle = spec.lower()
    matches = [
        info
        for info in ranked
        if needle
        in f"{info.platform_name} {info.platform_version} {info.device_name} "
        f"{info.device_type}".lower()
    ]
    if matches:
        # Of several matches (two PoCLs, say), the first whose compiler works.
        return _first_that_builds(matches, f"{ENV_VAR}={spec} matches")
    raise DeviceError(f"{ENV_VAR}={spec}: matches no OpenCL device (see `radfoam devices`)")


class Device:
    """An OpenCL context and queue on one device, with its compiled programs."""

    def __init__(self, choice: DeviceChoice):
        cl = _cl()
        self.choice = choice
        platform = cl.get_platforms()[choice.info.platform_index]
        self.cl_device = platform.get_devices()[choice.info.device_index]
        self.context = cl.Context([self.cl_device])
        self.queue = cl.CommandQueue(
            self.context, properties=cl.command_queue_properties.PROFILING_ENABLE
        )
        # Kernel timings make the host wait for each kernel; only when asked
        # (RADFOAM_CL_PROFILE=1, or set this attribute), so a training step can be
        # enqueued ahead of the device.
        self.profiling = os.environ.get("RADFOAM_CL_PROFILE", "") not in ("", "0")
        # Defines every program on this device is built with (beside each call's own).
        # PoCL compiles with clang, whose __atomic builtins become one inline `lock add`;
        # its atom_add is a library call (13% of a backward pass's samples). Its sqrt is
        # a call too, which keeps elementwise kernels from vectorizing (cl/common.h SQRT).
        pocl = _is_pocl(platform)
        self.build_defines = {"CLANG_ATOMICS": 1, "CLANG_BUILTINS": 1} if pocl else {}
        # Oclgrind (tests/test_kernel_checks.py) interprets LLVM IR and knows no
        # llvm.experimental.noalias.scope.decl, which inlining emits: no forced inlining,
        # and the packet kernels (whose large struct results inlining would give such
        # scopes) unoptimized.
        self.oclgrind = _is_oclgrind(platform)
        if self.oclgrind:
            self.build_defines = {"PLAIN_INLINE": 1}
        self.packet_lanes = _packet_lanes(
            choice.info.device_type, int(self.cl_device.native_vector_width_float)
        )
        self._programs: dict[tuple, object] = {}
        self._kernels: dict[tuple, object] = {}
        self._local_sizes: dict[tuple, int] = {}
        self.ray_tables: dict[int, tuple] = {}  # id(table) -> (table, buffer), rendering.py
        self._scratch: dict[str, object] = {}  # name -> buffer, scratch()

    @property
    def name(self) -> str:
        return self.choice.info.description

    @property
    def global_memory(self) -> int:
        """Bytes of device memory (CL_DEVICE_GLOBAL_MEM_SIZE)."""
        return int(self.cl_device.global_mem_size)

    @property
    def max_allocation(self) -> int:
        """Largest single buffer in bytes (CL_DEVICE_MAX_MEM_ALLOC_SIZE)."""
        return int(self.cl_device.max_mem_alloc_size)

    def scratch(self, name: str, nbytes: int):
        """A read-write buffer of at least ``nbytes``, kept under ``name`` and handed out
        again to the next request of that name (replaced by a 25% larger one when too
        small), so a loop of same-sized work allocates once. Only for work that is done
        with the buffer before the next request: a training step's rays, not buffers a
        caller may keep (rf.trace's results allocate their own)."""
        buffer = self._scratch.get(name)
        if buffer is None or buffer.size < nbytes:
            size = max(int(nbytes * 1.25), nbytes, 16)
            buffer = _cl().Buffer(self.context, _cl().mem_flags.READ_WRITE, size=size)
            self._scratch[name] = buffer
        return buffer

    def event_seconds(self, event) -> float:
        """A kernel's device time when profiling (waiting for it), else 0 at once."""
        if event is None or not self.profiling:
            return 0.0
        event.wait()
        return (event.profile.end - event.profile.start) * 1e-9

    def program(self, stage: str, **defines: int):
        """The program for ``cl/<stage>.cl`` with ``-D`` defines, built once per context."""
        key = (stage, tuple(sorted(defines.items())))
        program = self._programs.get(key)
        if program is None:
            unoptimized = self.oclgrind and defines.get("LANES", 1) > 1
            program = _build(
                self.context,
                stage,
                {**self.build_defines, **defines},
                ["-cl-opt-disable"] if unoptimized else [],
            )
            self._programs[key] = program
        return program

    def kernel(self, stage: str, name: str, **defines: int):
        """Kernel ``name`` of ``cl/<stage>.cl``; retrieved once, since pyopencl creates a
        new kernel object (with its own argument state) on every attribute access."""
        key = (stage, name, tuple(sorted(defines.items())))
        kernel = self._kernels.get(key)
        if kernel is None:
            kernel = getattr(self.program(stage, **defines), name)
            self._kernels[key] = kernel
        return kernel

    def local_size(self, kernel, wanted: int = LOCAL_SIZE) -> int:
        """The work-group size for ``kernel`` on this device: ``wanted``, but no more
        than the kernel may use here (CL_KERNEL_WORK_GROUP_SIZE: a kernel heavy in
        registers gets less on a GPU), rounded down to a multiple of the kernel's
        preferred size (CL_KERNEL_PREFERRED_WORK_GROUP_SIZE_MULTIPLE, a GPU's warp or
        wavefront) where possible. Queried once per kernel."""
        key = (id(kernel), wanted)
        size = self._local_sizes.get(key)
        if size is None:
            cl = _cl()
            info = cl.kernel_work_group_info
            limit = int(kernel.get_work_group_info(info.WORK_GROUP_SIZE, self.cl_device))
            multiple = int(
                kernel.get_work_group_info(info.PREFERRED_WORK_GROUP_SIZE_MULTIPLE, self.cl_device)
            )
            size = max(1, min(wanted, limit))
            if multiple > 1 and size >= multiple:
                size -= size % multiple
            self._local_sizes[key] = size
        return size

    def launch(self, kernel, n_items: int, *args, local_size: int | None = None):
        """Launch over ``n_items`` work-items (padded to the local size, as PoCL rejects
        non-uniform work-groups); nothing is launched for zero items. ``local_size``:
        default local_size(kernel)."""
        if n_items <= 0:
            return None
        local_size = self.local_size(kernel) if local_size is None else local_size
        global_size = -(-n_items // local_size) * local_size
        return kernel(self.queue, (global_size,), (local_size,), *args)


def _packet_lanes(device_type: str, native_float_width: int) -> int:
    """Rays one work-item walks in vector lanes (forward and backward): on a CPU (whose
    cores run a work-item's walk as scalar code) one of CPU_LANES, the widest that its
    float vector registers (CL_DEVICE_NATIVE_VECTOR_WIDTH_FLOAT: PoCL reports 16 with
    AVX-512, 8 with AVX) hold, at least the narrowest; 1 elsewhere (a GPU's SIMT hardware
    packs work-items itself); RADFOAM_CL_LANES (1, 8 or 16) overrides."""
    spec = os.environ.get(LANES_ENV_VAR, "").strip()
    if not spec:
        if device_type != "cpu":
            return 1
        fitting = [lanes for lanes in CPU_LANES if lanes <= native_float_width]
        return max(fitting, default=min(CPU_LANES))
    if spec not in ("1", "8", "16"):
        raise DeviceError(f"{LANES_ENV_VAR}={spec}: must be 1, 8 or 16")
    return int(spec)


def _is_pocl(platform) -> bool:
    return POCL_PLATFORM in platform.name.lower()


def _is_oclgrind(platform) -> bool:
    return "oclgrind" in platform.name.lower()


def kernel_source(stage: str) -> str:
    """``common.h`` followed by ``cl/<stage>.cl``, with ``#line`` markers so compiler
    messages name the right file and line."""
    files = resources.files("radfoam_cl.kernels")
    common = (files / "common.h").read_text()
    try:
        body = (files / f"{stage}.cl").read_text()
    except FileNotFoundError as exc:
        raise KernelBuildError(f"no kernel source {stage}.cl in radfoam_cl.kernels") from exc
    # `#include "x.h"` lines are inlined here (with #line markers) rather than left to
    # the OpenCL compiler, whose include path would have to point into the package.
    lines = []
    for number, line in enumerate(body.splitlines(), start=1):
        if line.startswith('#include "'):
            header = line.split('"')[1]
            lines += [f'#line 1 "{header}"', (files / header).read_text(),
                      f'#line {number + 1} "{stage}.cl"']  # fmt: skip
        else:
            lines.append(line)
    body = "\n".join(lines)
    return f'#line 1 "common.h"\n{common}\n#line 1 "{stage}.cl"\n{body}'


def _build(context, stage: str, defines: dict[str, int], extra_options=()):
    cl = _cl()
    # Denormals flushed to zero: Adam's first moments of points unseen for many steps
    # decay into them (2-7% of the floats in a trained foam), and on a CPU every vector
    # instruction that meets one takes a microcode assist (the Adam kernel ran 13x
    # slower on such values; benchmarks/README.md). Nothing here needs values < 1e-38.
    options = ["-cl-denorms-are-zero"]
    options += [f"-D{name}={int(value)}" for name, value in sorted(defines.items())]
    options += list(extra_options)
    source = kernel_source(stage)
    try:
        return cl.Program(context, source).build(options=options)
    except cl.RuntimeError as exc:
        raise KernelBuildError(
            f"building {stage}.cl with {' '.join(options)} failed:\n{exc}"
        ) from exc


@functools.cache
def _device_for(spec: str | None) -> Device:
    return Device(choose_device(spec))


def get_device(spec: str | None = None) -> Device:
    """The shared Device for ``spec`` (default: RADFOAM_CL_DEVICE, else automatic)."""
    if spec is None:
        spec = os.environ.get(ENV_VAR) or None
    return _device_for(spec)


def round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


def as_float4(xyz: np.ndarray) -> np.ndarray:
    """(N, 3) -> contiguous float32 (N, 4) with a zero w, the layout kernels read."""
    out = np.zeros((len(xyz), 4), dtype=np.float32)
    out[:, :3] = xyz
    return out
