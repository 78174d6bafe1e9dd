"""EDM's ``polynomial_2`` noise schedule (Hoogeboom et al. 2022, App. B), written from the paper.

The schedule is defined on the integer lattice t = 0..T (T = 1000 by default):

    f(t)      = (1 - (t / T)^2)^2                # squared signal, power 2
    clipped   : alpha^2_t / alpha^2_{t-1} clipped to >= 0.001, then re-accumulated
    precision : alpha^2_t <- (1 - 2 s) alpha^2_t + s,   s = 1e-5

so alpha_t ~= (1 - 2s)(1 - (t/T)^2) + s  in the notation of the brief (alpha^2 as above),
mu_t = alpha_t = sqrt(alpha^2_t), sigma_t = sqrt(1 - alpha^2_t), and EDM's
``gamma_t = log(sigma_t^2 / alpha_t^2)``.  The lattice
(EDM's ``linspace(0, T+1, T+1) / (T+1)``, which is exactly t/T) reproduces EDM's table
entry by entry.
"""
from __future__ import annotations

import numpy as np
import torch

from ..errors import SamplerValueError
__all__ = ["polynomial_alphas2", "Schedule"]


def polynomial_alphas2(T: int = 1000, s: float = 1e-5, power: float = 2.0, clip: float = 1e-3) -> np.ndarray:
    """alpha_t^2 for t = 0..T (float64, length T+1)."""
    steps = T + 1
    x = np.linspace(0, steps, steps) / steps
    a2 = (1.0 - np.power(x, power)) ** 2
    # clip the per-step ratio alpha^2_t / alpha^2_{t-1} from below, then re-accumulate
    a2 = np.concatenate([np.ones(1), a2])
    ratio = np.clip(a2[1:] / a2[:-1], clip, 1.0)
    a2 = np.cumprod(ratio)
    # precision nudge: keeps alpha^2 in [s, 1 - s]
    return (1.0 - 2.0 * s) * a2 + s


class Schedule:
    """Lookup tables mu_t (= alpha_t) and sigma_t on the lattice t = 0..T."""

    def __init__(self, T: int = 1000, s: float = 1e-5, power: float = 2.0):
        self.T = int(T)
        self.s = s
        self.power = power
        a2 = polynomial_alphas2(self.T, s, power)
        self.alphas2 = a2
        self.mu = np.sqrt(a2)
        self.sigma = np.sqrt(1.0 - a2)
        self.gamma = np.log(1.0 - a2) - np.log(a2)
        self._mu_t = torch.from_numpy(self.mu)
        self._sigma_t = torch.from_numpy(self.sigma)

    def index(self, t) -> torch.Tensor:
        """Map continuous t in [0, 1] to the lattice index round(t*T); refuse off-lattice t."""
        t = torch.as_tensor(t, dtype=torch.float64)
        k = torch.round(t * self.T)
        if torch.any((t * self.T - k).abs() > 1e-6):
            raise SamplerValueError("time off the 1/T lattice: the polynomial_2 table is defined only "
                             "at t = k/T (got %s)" % (t.flatten()[:4].tolist(),))
        return k.long()

    def __call__(self, t, dtype=torch.float32):
        """(mu_t, sigma_t) at continuous time t (tensor or float, on the 1/T lattice)."""
        k = self.index(t)
        return self._mu_t[k].to(dtype), self._sigma_t[k].to(dtype)

    def at(self, k, dtype=torch.float32):
        """(mu, sigma) at integer lattice index k."""
        k = torch.as_tensor(k).long()
        return self._mu_t[k].to(dtype), self._sigma_t[k].to(dtype)
