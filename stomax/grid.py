"""Time grids: integer timesteps on the model's 1/T lattice, and their checks.

Diffusion time runs from ``T`` (pure noise) to ``0``.  EDM looks its noise schedule up with
``round(t * T)`` while its network receives the unrounded ``t``; a grid built here always lies
on the lattice, so the two never disagree.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .errors import SamplerValueError


def lattice_grid(T: int, n_steps: int | None = None) -> list[int]:
    """Descending integer timesteps ``[T, ..., 0]`` with ``n_steps`` steps (default ``T``).

    ``n_steps`` dividing ``T`` gives the exact strided grid; any other count gives the nearest
    lattice points of an even spacing (all distinct, so ``n_steps <= T``).
    """
    T = int(T)
    n = T if n_steps is None else int(n_steps)
    if n < 1:
        raise SamplerValueError(f"the number of steps must be >= 1, got {n_steps!r}")
    if n > T:
        raise SamplerValueError(f"{n} steps do not fit on a model trained with T={T} timesteps; "
                                f"use at most {T} steps")
    if T % n == 0:
        stride = T // n
        return list(range(T, -1, -stride))
    pts = np.round(np.linspace(T, 0, n + 1)).astype(int)
    return [int(p) for p in pts]


def check_grid(grid: Sequence[int] | Sequence[float]) -> list:
    """A grid must strictly decrease in time and end at 0."""
    g = list(grid)
    if len(g) < 2:
        raise SamplerValueError(f"a time grid needs at least two points, got {g!r}")
    for a, b in zip(g, g[1:]):
        if not b < a:
            raise SamplerValueError(
                f"the time grid must strictly decrease in noise (t then s < t), but {a!r} is "
                f"followed by {b!r}; grids run from pure noise down to 0")
    if g[-1] < 0:
        raise SamplerValueError(f"the time grid ends below 0 ({g[-1]!r})")
    return g


def check_snr_increasing(mu: Sequence[float] | torch.Tensor, sigma: Sequence[float] | torch.Tensor,
                         grid_desc=None) -> None:
    """Along a reverse grid, the signal-to-noise ratio ``mu / sigma`` must strictly increase.

    (Not "sigma decreases": a BFN's sigma_t rises, then falls.)  ``mu`` and ``sigma`` are the
    schedule values at the grid points, in grid order.  ``sigma = 0`` counts as infinite SNR
    and ``mu = sigma = 0`` (a BFN prior) as zero.
    """
    mu = torch.as_tensor(mu, dtype=torch.float64)
    sigma = torch.as_tensor(sigma, dtype=torch.float64)
    snr = torch.where(sigma == 0, torch.where(mu == 0, torch.zeros_like(mu), torch.full_like(mu, float("inf"))),
                      mu / torch.where(sigma == 0, torch.ones_like(sigma), sigma))
    bad = torch.nonzero(~(snr[1:] > snr[:-1])).flatten()
    if len(bad):
        i = int(bad[0])
        where = f" between grid points {grid_desc[i]!r} and {grid_desc[i + 1]!r}" if grid_desc is not None else ""
        raise SamplerValueError(
            f"the signal-to-noise ratio mu/sigma must strictly increase step by step{where}: "
            f"{snr[i].item():.6g} -> {snr[i + 1].item():.6g}. Is the grid reversed or repeated?")
