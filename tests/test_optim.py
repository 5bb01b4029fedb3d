"""Adam on the device against torch.optim.Adam semantics; learning-rate schedules."""

import numpy as np
import pyopencl as cl
import pytest

from radfoam_cl.optim import Adam, Schedule
from radfoam_cl.reference.adam import ReferenceAdam


def buffer(device, array):
    return cl.Buffer(
        device.context,
        cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR,
        hostbuf=np.ascontiguousarray(array, dtype=np.float32),
    )


def download(device, buf, shape):
    out = np.empty(shape, dtype=np.float32)
    cl.enqueue_copy(device.queue, out, buf)
    return out


def test_adam_matches_reference_through_a_permutation(device, rng):
    """Rows of 12 floats, first 3 on the head rate (SH DC vs rest), 60 steps with a
    decaying schedule, and a permutation with new rows half-way (moments move too)."""
    rows, row = 40, 12
    param = rng.normal(size=(rows, row))
    reference = ReferenceAdam(param, eps=1e-8)
    adam = Adam(device, eps=1e-8)
    param_buf = buffer(device, param)
    schedule_head = Schedule(1e-2, 1e-3, "cosine", warmup=5, total=60)
    schedule_tail = Schedule(1e-3, 1e-4, "exponential", total=60)
    for it in range(60):
        if it == 30:
            index = rng.permutation(rows + 5) - 5  # five new rows (index < 0)
            index[index < 0] = -1
            adam.remap({"p": (index, row)})
            reference.permute(index)
            current = download(device, param_buf, (rows, row))
            moved = np.zeros((len(index), row), np.float32)
            moved[index >= 0] = current[index[index >= 0]]
            rows = len(index)
            param_buf = buffer(device, moved)
        grad = rng.normal(size=(rows, row)) * rng.uniform(0.01, 10, (rows, 1))
        grad_buf = buffer(device, grad)
        lr = {"head": schedule_head(it), "tail": schedule_tail(it)}
        adam.step({"p": (param_buf, grad_buf, rows * row, row, 3, "head", "tail")}, lr)
        lr_array = np.where(np.arange(row) < 3, lr["head"], lr["tail"])
        reference.step(grad.astype(np.float32).astype(np.float64), lr_array)
    got = download(device, param_buf, (rows, row))
    np.testing.assert_allclose(got, reference.param, rtol=1e-5, atol=1e-5)
    state = adam.state()
    assert state.step == 60
    np.testing.assert_allclose(state.moments["p"][1].reshape(rows, row), reference.v, rtol=1e-4)


# Golden values of torch.optim.Adam (torch 2.13.0, CPU, float64), produced by:
#   import torch
#   p = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64, requires_grad=True)
#   opt = torch.optim.Adam([p], lr=0.1, eps=1e-15)
#   for k in range(5):
#       opt.zero_grad(); p.grad = torch.tensor([0.3, -1.0, 2.0 * (k % 2) - 0.5],
#                                              dtype=torch.float64); opt.step()
#   print(p.tolist())
TORCH_GOLDEN = [0.500000000000003, -1.500000000000002, 0.45516506222882547]


def test_adam_matches_torch_golden_values(device):
    param_buf = buffer(device, [1.0, -2.0, 0.5])
    adam = Adam(device, eps=1e-15)
    for k in range(5):
        grad_buf = buffer(device, [0.3, -1.0, 2.0 * (k % 2) - 0.5])
        adam.step({"p": (param_buf, grad_buf, 3, 1, 1, "lr", "lr")}, {"lr": 0.1})
    np.testing.assert_allclose(download(device, param_buf, 3), TORCH_GOLDEN, rtol=1e-6)


def test_relative_steps_above_a_threshold(device, rng):
    """Density's relative step: params above the threshold move lr * p / threshold,
    those below move lr (Adam's first step is lr * sign(g)), as in the reference."""
    param = np.array([-3.0, 0.5, 2.0, 40.0, 400.0])
    param_buf = buffer(device, param)
    adam = Adam(device, eps=1e-15)
    reference = ReferenceAdam(param, eps=1e-15)
    grad = -np.ones(5)
    adam.step({"d": (param_buf, buffer(device, grad), 5, 1, 1, "lr", "lr", 2.0)}, {"lr": 0.1})
    reference.step(grad, 0.1, relative_above=2.0)
    expected = param + 0.1 * np.maximum(1.0, param / 2.0)
    np.testing.assert_allclose(reference.param, expected)
    np.testing.assert_allclose(download(device, param_buf, 5), expected, rtol=1e-6)
    for _ in range(20):
        grad = rng.normal(size=5)
        adam.step({"d": (param_buf, buffer(device, grad), 5, 1, 1, "lr", "lr", 2.0)}, {"lr": 0.1})
        reference.step(grad.astype(np.float32).astype(np.float64), 0.1, relative_above=2.0)
    np.testing.assert_allclose(download(device, param_buf, 5), reference.param, rtol=1e-5)


def test_decay_is_decoupled_from_the_moments(device, rng):
    """decay subtracts lr * decay (times the relative factor) beside the Adam step; with
    a zero gradient the parameter moves by exactly that, and the moments stay zero."""
    param = np.array([-3.0, 0.5, 4.0, 40.0])
    param_buf = buffer(device, param)
    adam = Adam(device, eps=1e-15)
    reference = ReferenceAdam(param, eps=1e-15)
    group = (param_buf, buffer(device, np.zeros(4)), 4, 1, 1, "lr", "lr", 2.0, 0.5)
    adam.step({"d": group}, {"lr": 0.1})
    expected = param - 0.1 * 0.5 * np.maximum(1.0, param / 2.0)
    np.testing.assert_allclose(download(device, param_buf, 4), expected, rtol=1e-6)
    reference.step(np.zeros(4), 0.1, relative_above=2.0, decay=0.5)
    np.testing.assert_allclose(reference.param, expected)
    for _ in range(10):
        grad = rng.normal(size=4)
        group = (param_buf, buffer(device, grad), 4, 1, 1, "lr", "lr", 2.0, 0.5)
        adam.step({"d": group}, {"lr": 0.1})
        reference.step(grad.astype(np.float32).astype(np.float64), 0.1, 2.0, 0.5)
    np.testing.assert_allclose(download(device, param_buf, 4), reference.param, rtol=1e-5)


def test_row_scale_multiplies_each_rows_rate(device, rng):
    """row_scale gives each row of 4 its own rate multiplier (position steps in units
    of the point's spacing), as an array rate does in the reference."""
    rows, row = 30, 4
    param = rng.normal(size=(rows, row))
    scale = rng.uniform(0.1, 10, rows).astype(np.float32)
    param_buf, scale_buf = buffer(device, param), buffer(device, scale)
    adam = Adam(device, eps=1e-15)
    reference = ReferenceAdam(param, eps=1e-15)
    for step in range(15):
        grad = rng.normal(size=(rows, row))
        group = (param_buf, buffer(device, grad), rows * row, row, 4, "lr", "lr", 0.0, 0.0)
        adam.step({"p": group + (scale_buf,)}, {"lr": 1e-2})
        reference.step(grad.astype(np.float32).astype(np.float64), 1e-2 * scale[:, None])
        if step == 0:  # Adam's first step is lr * sign(g): here lr * scale per row
            moved = np.abs(download(device, param_buf, (rows, row)) - param)
            np.testing.assert_allclose(moved, np.repeat(1e-2 * scale[:, None], row, 1), rtol=1e-3)
    got = download(device, param_buf, (rows, row))
    np.testing.assert_allclose(got, reference.param, rtol=1e-5, atol=1e-6)


def test_schedules():
    cosine = Schedule(1.0, 0.1, "cosine", total=100)
    assert cosine(0) == pytest.approx(1.0) and cosine(100) == pytest.approx(0.1)
    assert cosine(50) == pytest.approx(0.55)
    expo = Schedule(1e-2, 1e-4, "exponential", total=100)
    assert expo(50) == pytest.approx(1e-3) and expo(1000) == pytest.approx(1e-4)
    warm = Schedule(1.0, decay="constant", warmup=10, total=100)
    assert warm(0) == pytest.approx(0.1) and warm(9) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        Schedule(1.0, 0.0, "exponential")


@pytest.mark.parametrize("row, head", [(12, 3), (48, 3), (7, 2)])
def test_head_and_row_scale_follow_the_row_for_millions_of_floats(device, rng, row, head):
    """The kernel finds each float's row by a multiply-high, not a division: Adam's
    first step is lr * sign(g), so every float's move shows its rate and its row's
    scale, through a few million floats."""
    rows = 3_000_000 // row
    param = np.zeros((rows, row), np.float32)
    scale = rng.uniform(0.5, 2.0, rows).astype(np.float32)
    param_buf, scale_buf = buffer(device, param), buffer(device, scale)
    grad_buf = buffer(device, np.ones((rows, row)))
    group = (param_buf, grad_buf, rows * row, row, head, "head", "tail", 0.0, 0.0, scale_buf)
    Adam(device).step({"p": group}, {"head": 1e-2, "tail": 1e-3})
    rate = np.where(np.arange(row) < head, 1e-2, 1e-3)
    np.testing.assert_allclose(
        -download(device, param_buf, (rows, row)), rate * scale[:, None], rtol=1e-5
    )


class _WithDefines:
    """The device, its kernels built with extra defines."""

    def __init__(self, device, **defines):
        self._device, self._defines = device, defines

    def kernel(self, stage, name, **defines):
        return self._device.kernel(stage, name, **self._defines, **defines)

    def __getattr__(self, name):
        return getattr(self._device, name)


def test_inline_and_library_square_roots_step_alike(device, rng):
    """On PoCL the kernels take sqrt from clang's builtin (CLANG_BUILTINS: inline, so an
    elementwise kernel vectorizes) instead of the library's call; both are the correctly
    rounded root, so Adam steps alike bit for bit."""
    if not device.build_defines.get("CLANG_BUILTINS"):
        pytest.skip("this device's kernels use the library sqrt only")
    n, row = 3000, 12
    start = rng.normal(size=n).astype(np.float32)
    grads = [rng.normal(size=n).astype(np.float32) * 10.0 ** rng.uniform(-6, 2) for _ in range(4)]
    results = []
    for flag in (0, 1):
        param = buffer(device, start)
        adam = Adam(_WithDefines(device, CLANG_BUILTINS=flag), eps=1e-15)
        for grad in grads:
            group = (param, buffer(device, grad), n, row, 3, "dc", "rest", 0.5)
            adam.step({"sh": group}, {"dc": 0.01, "rest": 0.001})
        results.append(download(device, param, n))
    np.testing.assert_array_equal(results[0], results[1])
    assert not np.array_equal(results[0], start)
