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


# ------------------------------------------------------------------------- step spacing

#: how a grid of n steps is spread: evenly in model time, in lambda = log(mu/sigma), or Karras
#: et al.'s rho = 7 spacing in sigma/mu (dense near the data)
SPACINGS = ("uniform", "logsnr", "karras")
KARRAS_RHO = 7.0


def check_spacing(spacing) -> str:
    """A spacing name; ``auto`` (or None) is the sampler's own (:func:`resolve_spacing`)."""
    if spacing is None or spacing == "auto":
        return "auto"
    if spacing not in SPACINGS:
        raise SamplerValueError(f"spacing must be one of {', '.join(SPACINGS)} or auto, got {spacing!r}")
    return spacing


def resolve_spacing(spacing, sampler) -> str:
    """``spacing``, or for ``auto`` / None the sampler's ``default_spacing``: ``uniform`` for the
    family (the model's native grid, strided), ``logsnr`` for the few-step solvers (measured:
    README, "Few-step solvers")."""
    if check_spacing(spacing) == "auto":
        return getattr(sampler, "default_spacing", "uniform")
    return spacing


def _targets(lam_start: float, lam_end: float, n: int, spacing: str) -> np.ndarray:
    """``n + 1`` lambda values from ``lam_start`` (noisiest) to ``lam_end``."""
    if spacing == "logsnr":
        return np.linspace(lam_start, lam_end, n + 1)
    # karras: sigma~ = exp(-lambda), evenly spaced in sigma~^(1/rho)
    hi, lo = np.exp(-lam_start) ** (1 / KARRAS_RHO), np.exp(-lam_end) ** (1 / KARRAS_RHO)
    return -KARRAS_RHO * np.log(hi + np.linspace(0.0, 1.0, n + 1) * (lo - hi))


def spaced_lattice_grid(T: int, n_steps: int | None, spacing: str, lam) -> list[int]:
    """``lattice_grid`` with another ``spacing``: ``lam[k]`` is lambda at lattice point ``k``
    (k = 0..T, decreasing in k).  The points are the lattice points nearest the spacing's
    lambda targets, made distinct (a point already taken moves to the next free one on the way
    to the data), from ``T`` to ``0``."""
    if check_spacing(spacing) in ("uniform", "auto"):
        return lattice_grid(T, n_steps)
    pts = lattice_grid(T, n_steps)  # checks n_steps against T
    n = len(pts) - 1
    lam = np.asarray(lam, dtype=np.float64)
    if lam.shape != (T + 1,) or not np.all(np.isfinite(lam)) or not np.all(np.diff(lam) < 0):
        raise SamplerValueError("spaced grids need lambda = log(mu/sigma) finite and decreasing in t on the lattice")
    targets = _targets(lam[T], lam[0], n, spacing)
    order = np.argsort(lam)  # increasing lambda <-> decreasing k
    ks = np.interp(targets, lam[order], np.arange(T + 1)[order])
    out = [T]
    for i, k in enumerate(np.round(ks[1:-1]).astype(int), start=1):
        k = min(int(k), out[-1] - 1)          # strictly below the previous point
        k = max(k, n - i)                      # leave room for the points still to come
        out.append(k)
    out.append(0)
    return out


def spaced_times(n_steps: int, spacing: str, lam_of, t_first: float, t_last: float) -> list[float]:
    """Model times ``[t_first, ..., t_last]`` (``n_steps`` steps) for a continuous schedule whose
    ``lam_of(t)`` is monotone between them, spread by ``spacing`` (uniform in t, logsnr, karras);
    the ends are kept exactly."""
    n = int(n_steps)
    ts = np.linspace(t_first, t_last, n + 1)
    if check_spacing(spacing) in ("uniform", "auto"):
        return [float(v) for v in ts]
    fine = np.linspace(t_first, t_last, 20001)
    lam = np.array([lam_of(float(v)) for v in fine])
    if not np.all(np.isfinite(lam)) or not (np.all(np.diff(lam) > 0) or np.all(np.diff(lam) < 0)):
        raise SamplerValueError("spaced grids need lambda = log(mu/sigma) finite and monotone along the grid")
    targets = _targets(lam[0], lam[-1], n, spacing)
    order = np.argsort(lam)
    out = np.interp(targets, lam[order], fine[order])
    out[0], out[-1] = t_first, t_last
    return [float(v) for v in out]
