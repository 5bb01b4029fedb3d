"""Float64 reference of torch.optim.Adam's update, tests only."""

import numpy as np


class ReferenceAdam:
    def __init__(self, param, beta1=0.9, beta2=0.999, eps=1e-15):
        self.param = np.array(param, dtype=np.float64)
        self.m = np.zeros_like(self.param)
        self.v = np.zeros_like(self.param)
        self.beta1, self.beta2, self.eps, self.t = beta1, beta2, eps, 0

    def step(self, grad, lr, relative_above=0.0, decay=0.0):
        """``lr`` is a scalar or an array broadcasting against the parameter;
        ``relative_above`` > 0: the rate times max(1, param / relative_above);
        ``decay``: rate x decay subtracted beside the Adam step (not seen by the moments)."""
        self.t += 1
        if relative_above > 0:
            lr = lr * np.maximum(1.0, self.param / relative_above)
        self.m = self.beta1 * self.m + (1 - self.beta1) * grad
        self.v = self.beta2 * self.v + (1 - self.beta2) * grad * grad
        m_hat = self.m / (1 - self.beta1**self.t)
        v_hat = self.v / (1 - self.beta2**self.t)
        self.param = self.param - lr * (m_hat / (np.sqrt(v_hat) + self.eps) + decay)

    def permute(self, index):
        """Row i takes old row index[i] (-1: new row, zero parameter and moments)."""
        for name in ("param", "m", "v"):
            old = getattr(self, name)
            new = np.zeros((len(index),) + old.shape[1:])
            new[index >= 0] = old[index[index >= 0]]
            setattr(self, name, new)
