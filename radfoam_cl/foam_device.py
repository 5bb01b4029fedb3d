"""A foam's state on one OpenCL context: its parameters and topology as device buffers
(training updates them in place), the fixed-point gradient accumulators the backward
pass adds into and the float gradients they are finalized to. The host arrays stay in
foam.Foam; Foam.on(device) makes or returns this."""

from __future__ import annotations

import numpy as np

from .device import as_float4


class FoamOnDevice:
    def __init__(self, foam, device):
        import pyopencl as cl

        self.foam, self.device = foam, device
        # Read-write: training updates the parameters in place on the device.
        flags = cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR
        ctx = device.context

        def upload(array):
            return cl.Buffer(ctx, flags, hostbuf=np.ascontiguousarray(array))

        n = foam.n_points
        self.buffers = {
            "points": upload(as_float4(foam.points)),
            "density_raw": upload(foam.density_raw),
            "sh": upload(foam.sh.reshape(n, -1)),
            "sigma": cl.Buffer(ctx, cl.mem_flags.READ_WRITE, size=4 * n),
            **foam.field_model.upload_mesh(foam.mesh, upload),
            **foam.field_model.upload_topology(foam.mesh, upload),
        }
        self._upload = upload
        self._packet_buffers: dict | None = None
        self._grads: dict | None = None

    def packet_buffers(self) -> dict:
        """The topology only the packet kernels read (Field.packet_topology), uploaded
        on first use: devices that never walk packets never hold it."""
        if self._packet_buffers is None:
            self._packet_buffers = self.foam.field_model.packet_topology(
                self.foam.mesh, self._upload
            )
        return self._packet_buffers

    def gradient_buffers(self) -> dict:
        """Where the backward pass accumulates (fixed point) and the float gradients it
        finalizes them to, allocated on first use."""
        import pyopencl as cl

        if self._grads is None:
            ctx, rw = self.device.context, cl.mem_flags.READ_WRITE
            n, k3 = self.foam.n_points, self.foam.sh.shape[1] * 3
            self._grads = {
                "points_fx": cl.Buffer(ctx, rw, size=8 * 4 * n),
                "sigma_fx": cl.Buffer(ctx, rw, size=8 * n),
                "sh_fx": cl.Buffer(ctx, rw, size=8 * k3 * n),
                "status": cl.Buffer(ctx, rw, size=8),  # zeroed after every check
                "points": cl.Buffer(ctx, rw, size=16 * n),
                "density_raw": cl.Buffer(ctx, rw, size=4 * n),
                "sh": cl.Buffer(ctx, rw, size=4 * k3 * n),
                "contribution": cl.Buffer(ctx, rw, size=4 * n),
            }
            cl.enqueue_fill_buffer(self.device.queue, self._grads["status"], np.int32(0), 0, 8)
        return self._grads

    def zero_gradients(self) -> None:
        import pyopencl as cl

        grads = self.gradient_buffers()
        for name in ("points_fx", "sigma_fx", "sh_fx"):
            cl.enqueue_fill_buffer(self.device.queue, grads[name], np.int32(0), 0, grads[name].size)

    def check_gradient_status(self) -> None:
        """Raise if the backward pass met a non-finite or out-of-range contribution."""
        import pyopencl as cl

        status_buf = self.gradient_buffers()["status"]
        status = np.empty(2, dtype=np.int32)
        cl.enqueue_copy(self.device.queue, status, status_buf)
        cl.enqueue_fill_buffer(self.device.queue, status_buf, np.int32(0), 0, status_buf.size)
        if status[0]:
            raise FloatingPointError(
                f"backward pass produced {status[0]} non-finite gradient contribution(s)"
            )
        if status[1]:
            raise FloatingPointError(
                f"backward pass: {status[1]} gradient contribution(s) exceeded the "
                "fixed-point range"
            )

    def read_gradients(self):
        import pyopencl as cl

        from .foam import Gradients

        grads, queue, n = self.gradient_buffers(), self.device.queue, self.foam.n_points
        points = np.empty((n, 4), dtype=np.float32)
        density = np.empty(n, dtype=np.float32)
        sh = np.empty(self.foam.sh.shape, dtype=np.float32)
        contribution = np.empty(n, dtype=np.float32)
        cl.enqueue_copy(queue, points, grads["points"])
        cl.enqueue_copy(queue, density, grads["density_raw"])
        cl.enqueue_copy(queue, sh, grads["sh"])
        cl.enqueue_copy(queue, contribution, grads["contribution"])
        queue.finish()
        result = Gradients(points[:, :3].copy(), density, sh, contribution)
        for name in ("points", "density_raw", "sh", "contribution"):
            if not np.isfinite(getattr(result, name)).all():
                raise FloatingPointError(f"non-finite gradient of {name}")
        return result

    def read_parameters(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points [N, 3], density_raw [N], sh [N, K, 3]) as the device holds them now."""
        import pyopencl as cl

        queue, n, shape = self.device.queue, self.foam.n_points, self.foam.sh.shape
        points = np.empty((n, 4), dtype=np.float32)
        density = np.empty(n, dtype=np.float32)
        sh = np.empty((n, shape[1] * 3), dtype=np.float32)
        cl.enqueue_copy(queue, points, self.buffers["points"])
        cl.enqueue_copy(queue, density, self.buffers["density_raw"])
        cl.enqueue_copy(queue, sh, self.buffers["sh"])
        queue.finish()
        return points[:, :3].copy(), density, sh.reshape(shape)
