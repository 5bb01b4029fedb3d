"""Device selection is explicit and deterministic; build errors are readable."""

import pytest

import radfoam_cl as rf
from radfoam_cl import device as device_module
from radfoam_cl.device import DeviceInfo, KernelBuildError


def fake_devices():
    return [
        DeviceInfo(
            0, 0, "Portable Computing Language", "OpenCL 3.0 PoCL 5.0+debian", "cpu-x", "cpu"
        ),
        DeviceInfo(1, 0, "Portable Computing Language", "OpenCL 3.0 PoCL 3.0-rc2", "cpu-x", "cpu"),
        DeviceInfo(2, 0, "NVIDIA CUDA", "OpenCL 3.0 CUDA 13.0", "NVIDIA H100", "gpu"),
    ]


@pytest.fixture
def compilers_work(monkeypatch):
    """The fake devices' compilers all build kernels."""
    monkeypatch.setattr(device_module, "build_failure", lambda info: None)


def test_gpu_preferred_and_choice_independent_of_platform_order(monkeypatch, compilers_work):
    monkeypatch.delenv(device_module.ENV_VAR, raising=False)
    monkeypatch.setattr(device_module, "list_devices", fake_devices)
    assert rf.choose_device().info.device_type == "gpu"
    monkeypatch.setattr(device_module, "list_devices", lambda: fake_devices()[::-1])
    assert rf.choose_device().info.device_name == "NVIDIA H100"
    cpu_only = [d for d in fake_devices() if d.device_type == "cpu"]
    monkeypatch.setattr(device_module, "list_devices", lambda: cpu_only)
    first = rf.choose_device().info
    monkeypatch.setattr(device_module, "list_devices", lambda: cpu_only[::-1])
    assert rf.choose_device().info == first
    assert "no GPU" in rf.choose_device().reason


def test_pocl_is_the_cpu_runtime_of_choice(monkeypatch, compilers_work):
    """Intel's CPU runtime sorts before PoCL by name, but PoCL is the runtime the
    kernels are tested and tuned on (Intel's ran the backward 6-14x slower)."""
    monkeypatch.delenv(device_module.ENV_VAR, raising=False)
    cpus = [d for d in fake_devices() if d.device_type == "cpu"]
    intel = DeviceInfo(3, 0, "Intel(R) OpenCL", "OpenCL 3.0 LINUX", "AMD EPYC", "cpu")
    for devices in ([intel, *cpus], [*cpus, intel]):
        monkeypatch.setattr(device_module, "list_devices", lambda devices=devices: devices)
        assert rf.choose_device().info.platform_name == "Portable Computing Language"
    monkeypatch.setattr(device_module, "list_devices", lambda: [intel])
    assert rf.choose_device().info.platform_name == "Intel(R) OpenCL"
    assert rf.choose_device("intel").info == intel


def test_spec_forms(monkeypatch, compilers_work):
    monkeypatch.setattr(device_module, "list_devices", fake_devices)
    assert rf.choose_device("1:0").info.platform_version.endswith("3.0-rc2")
    assert rf.choose_device("nvidia").info.device_type == "gpu"
    assert rf.choose_device("cpu").info.device_type == "cpu"
    assert rf.choose_device("3.0-rc2").info.platform_index == 1
    monkeypatch.setenv(device_module.ENV_VAR, "cuda")
    choice = rf.choose_device()
    assert choice.info.device_type == "gpu" and device_module.ENV_VAR in choice.reason
    for bad in ("7:0", "amd", "9"):
        with pytest.raises(rf.DeviceError, match="radfoam devices"):
            rf.choose_device(bad)


def test_devices_that_cannot_build_are_skipped(monkeypatch):
    """PyPI's PoCL (LLVM 14) fails every build on CPUs its LLVM does not know (AMD Zen
    5); the automatic choice and a substring match take the next device that builds."""
    monkeypatch.delenv(device_module.ENV_VAR, raising=False)
    cpus = [d for d in fake_devices() if d.device_type == "cpu"]
    monkeypatch.setattr(device_module, "list_devices", lambda: cpus)
    broken = "error: unknown target CPU 'generic'"
    monkeypatch.setattr(
        device_module,
        "build_failure",
        lambda info: broken if "3.0-rc2" in info.platform_version else None,
    )
    for choice in (rf.choose_device(), rf.choose_device("pocl")):
        assert choice.info.platform_version.endswith("5.0+debian")
        assert broken in choice.reason
    assert rf.choose_device("1:0").info.platform_version.endswith("3.0-rc2")  # as asked
    monkeypatch.setattr(device_module, "build_failure", lambda info: broken)
    with pytest.raises(rf.DeviceError, match="apt-get install pocl-opencl-icd"):
        rf.choose_device()
    with pytest.raises(rf.DeviceError, match="unknown target CPU"):
        rf.choose_device("pocl")


def test_real_device_probe_builds():
    assert device_module.build_failure(rf.choose_device("pocl").info) is None


def test_no_platform_is_one_clear_error(monkeypatch):
    monkeypatch.setattr(device_module, "list_devices", lambda: [])
    with pytest.raises(rf.DeviceError, match=r"pip install 'radfoam_cl\[pocl\]'"):
        rf.choose_device()


def test_real_devices_listed_and_pocl_selectable():
    infos = rf.list_devices()
    assert infos, "the pocl extra must provide at least one device"
    choice = rf.choose_device("pocl")
    assert choice.info in infos


def test_build_error_names_the_file_and_shows_the_log(device, monkeypatch):
    monkeypatch.setattr(
        device_module,
        "kernel_source",
        lambda stage: '#line 1 "broken.cl"\n__kernel void k() { int x = ; }\n',
    )
    with pytest.raises(KernelBuildError, match="broken.cl") as info:
        device.program("broken_stage_for_test")
    assert "error" in str(info.value).lower()


def test_the_one_ray_backward_opts_out_of_intels_vectorizer():
    """Intel's CPU runtime vectorizes kernels across work-items and miscompiled the
    one-ray backward for rays stopped by max_steps (benchmarks/README.md, sessions
    27-28); the kernel opts out through cl_intel_vec_len_hint, which only that runtime
    defines, so no test here can run it: RADFOAM_TEST_DEVICE=intel pytest
    tests/test_gradients.py is the check. This keeps the opt-out from being dropped."""
    source = device_module.kernel_source("tet_trace")
    assert "#ifdef cl_intel_vec_len_hint" in source
    assert "__kernel NO_WORK_ITEM_VECTORIZER void tet_trace_backward(" in source


def test_programs_are_memoized_per_context(device):
    first = device.program("tet_trace", SH_DEGREE=1)
    assert device.program("tet_trace", SH_DEGREE=1) is first
    assert device.program("tet_trace", SH_DEGREE=2) is not first
    assert device.kernel("camera", "pinhole_rays") is device.kernel("camera", "pinhole_rays")


def test_scratch_buffers_are_reused_and_grown(device):
    first = device.scratch("test.scratch", 1000)
    assert first.size >= 1000
    assert device.scratch("test.scratch", 800) is first  # fits: the same buffer
    grown = device.scratch("test.scratch", 5000)
    assert grown is not first and grown.size >= 5000
    assert device.scratch("test.other", 8) is not grown  # names do not share
