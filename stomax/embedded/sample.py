"""Sampling from the embedded model with any member of the sampler family.

* Node counts are drawn from the QM9 train histogram, one draw per molecule from that molecule's
  own seed; molecules are then grouped by atom count, so a batch has no padding at all.
* Every molecule owns a generator seeded from ``(run seed, molecule index)``
  (:class:`stomax.noise.PerMoleculeNoise`), used for its initial noise, every step's noise and the
  t = 0 decode noise, in that order: its sample does not depend on batch size or order.
* The grid lies on the 1/T lattice (``stomax.grid.lattice_grid``): the native 1000 steps, a step
  count K, or an explicit descending list of integer timesteps (or of floats k/T).
* The final t = 0 decode is EDM's ``sample_p_xh_given_z0``: one more network call at t = 0,
  x ~ N(x0_hat, (sigma_0/alpha_0)^2), atom types = argmax of z_0's one-hot channels, charges =
  round(10 z_0 charge channel).
"""
from __future__ import annotations

import numbers
from typing import Callable, Sequence

import numpy as np
import torch

from stomax import loop
from stomax.errors import InputValueError, SamplerValueError

from .layout import MAX_N_NODES, NORM_CHARGE, NORM_ONEHOT, NORM_X, n_nodes_distribution


__all__ = ["sample", "draw_num_atoms", "make_grid"]


def draw_num_atoms(seed: int, indices: Sequence[int]) -> np.ndarray:
    """Atom count of each molecule, from the QM9 histogram, seeded per molecule."""
    from stomax.noise import draw_num_atoms as draw
    return draw(*n_nodes_distribution(), seed, indices)


def make_grid(T: int, n_steps: int | None = None, grid=None, spacing: str = "uniform",
              schedule=None) -> list[int]:
    """Descending integer timesteps from T to 0 on the 1/T lattice; ``spacing`` (``uniform``,
    ``logsnr``, ``karras``) spreads ``n_steps`` of them by ``schedule``'s lambda."""
    from stomax.grid import check_grid, spaced_lattice_grid
    if grid is None:
        lam = None if spacing == "uniform" else np.log(schedule.mu) - np.log(schedule.sigma)
        return spaced_lattice_grid(T, n_steps, spacing, lam)
    g = list(grid)
    if g and all(isinstance(v, float) for v in g) and max(g) <= 1.0:
        k = [round(v * T) for v in g]
        if any(abs(v * T - kk) > 1e-6 for v, kk in zip(g, k)):
            raise SamplerValueError("grid times must lie on the 1/T lattice (t = k/T); the schedule is a "
                             f"table on that lattice (T={T})")
        g = k
    g = [int(v) for v in g]
    check_grid(g)
    if g[0] != T or g[-1] != 0:
        raise SamplerValueError(f"the grid must run from T={T} (pure noise) to 0, got {g[0]}..{g[-1]}")
    return g


def _as_sampler(sampler):
    import stomax
    if sampler is None:
        sampler = "default"
    if isinstance(sampler, str):
        return stomax.sampler(sampler)
    return sampler


@torch.no_grad()
def _sample_batch(model: torch.nn.Module, n: int, indices, grid, sampler, seed, progress=None,
                  start=None, state=None):
    """One same-size batch over ``grid`` (integer timesteps) through :func:`stomax.loop.sample`,
    then the t = 0 decode, on the model's device; the results come to the host once, at the end.
    ``start(noise)`` maps the first per-molecule noise draw to the starting state (default: the
    noise itself, the prior at t = T; a partial chain passes ``lambda e: mu_t0 z0 + sigma_t0 e``).
    ``state``: the :class:`stomax.loop.ChainState` to run with (its ``nfe`` counts the decode)."""
    from stomax.noise import PerMoleculeNoise, remove_mean

    B, device = len(indices), model.device
    noise = PerMoleculeNoise(seed, indices)
    mask = torch.ones(B, n, dtype=torch.bool, device=device)
    like = torch.empty(B, n, model.state_dim, device=device)
    T = model.schedule.T
    # the network sees no mask: a same-size batch has no padding (its dense path, no mask read)
    chain = loop.Chain(model, sampler, noise=lambda _like: noise(like, mask, 3),
                       context={"node_mask": None}, project=loop.masked_projection(mask, 3))
    z = noise(like, mask, 3)
    if start is not None:
        z = start(z)
    state = loop.ChainState() if state is None else state
    z = loop.sample(chain, z, [t / T for t in grid], state=state,
                    callback=None if progress is None else (lambda info: progress(0)))
    # t = 0 decode (EDM sample_p_xh_given_z0)
    mu0, sigma0 = (float(v) for v in model.schedule.at(0, torch.float64))
    eps = model.predict_eps(z, 0.0, None)
    state.nfe += 1
    x0 = (z - sigma0 * eps) / mu0
    xh = x0 + (sigma0 / mu0) * noise(like, mask, 3)
    pos = remove_mean(xh[..., :3], mask) * NORM_X
    onehot = z[..., 3:3 + model.num_classes] * NORM_ONEHOT
    types = onehot.argmax(-1)
    charges = torch.round(z[..., -1] * NORM_CHARGE)
    # to the host once: positions, types and charges side by side (small integers are exact)
    out = torch.cat([pos, types.unsqueeze(-1).to(pos.dtype), charges.unsqueeze(-1).to(pos.dtype)], -1)
    out = out.cpu().numpy()
    return out[..., :3].astype(np.float32), out[..., 3].astype(np.int64), out[..., 4].astype(np.int64)


def sample(model: torch.nn.Module, n_samples: int, sampler="default", *, n_steps: int | None = None,
           grid=None, spacing: str = "auto", seed: int = 0, first_index: int = 0, batch_size: int = 100,
           num_atoms: Sequence[int] | None = None, max_n_nodes: int = MAX_N_NODES,
           progress: Callable[[int], None] | None = None) -> dict:
    """Sample ``n_samples`` molecules; molecule ``k`` is global molecule ``first_index + k``.

    ``sampler``: a :class:`stomax.samplers.Sampler` or a name for ``stomax.sampler`` (``"default"``
    = the native Markov + posterior rule).  The noise is always per-molecule, seeded from
    ``seed`` (the sampler's ``rng`` setting is not used: this model has no upstream RNG order).
    Returns numpy ``positions`` (M, max_n_nodes, 3) float32 Angstrom, ``atom_types`` (M, N) int64
    (H, C, N, O, F = 0..4), ``node_mask`` (M, N) bool, ``charges`` (M, N) int64 (decoded charge
    channel), ``num_atoms`` (M,), and ``nfe``: the network calls of one chain (its steps and the
    t = 0 decode).  ``spacing``: how ``n_steps`` lattice points are spread (``uniform``,
    ``logsnr``, ``karras``; :func:`stomax.grid.spaced_lattice_grid`; ``auto``: the sampler's own).  ``progress(k)`` is called
    with the number of molecules done.
    """
    sampler = _as_sampler(sampler)
    if n_steps is not None and (isinstance(n_steps, bool) or not isinstance(n_steps, numbers.Integral)
                                or n_steps < 1):
        raise SamplerValueError(f"n_steps must be a whole number of steps >= 1 (or None for the "
                                f"native {model.T}), got {n_steps!r}")
    from stomax.grid import resolve_spacing
    grid = make_grid(model.T, n_steps, grid, resolve_spacing(spacing, sampler), model.schedule)
    indices = np.arange(first_index, first_index + n_samples, dtype=np.int64)
    if num_atoms is None:
        num_atoms = draw_num_atoms(seed, indices)
    num_atoms = np.asarray(num_atoms, dtype=np.int64)
    if len(num_atoms) != n_samples:
        raise InputValueError(f"num_atoms must have one entry per molecule ({n_samples}), got {len(num_atoms)}")
    N = max(int(max_n_nodes), int(num_atoms.max()) if n_samples else 0)
    positions = np.zeros((n_samples, N, 3), dtype=np.float32)
    atom_types = np.zeros((n_samples, N), dtype=np.int64)
    charges = np.zeros((n_samples, N), dtype=np.int64)
    node_mask = np.zeros((n_samples, N), dtype=bool)
    done, nfe = 0, 0
    for n in np.unique(num_atoms):
        rows = np.nonzero(num_atoms == n)[0]
        for b in range(0, len(rows), batch_size):
            r = rows[b:b + batch_size]
            state = loop.ChainState()
            p, ty, ch = _sample_batch(model, int(n), indices[r].tolist(), grid, sampler, seed, state=state)
            nfe = state.nfe
            positions[r, :n] = p
            atom_types[r, :n] = ty
            charges[r, :n] = ch
            node_mask[r, :n] = True
            done += len(r)
            if progress is not None:
                progress(done)
    return dict(positions=positions, atom_types=atom_types, node_mask=node_mask,
                charges=charges, num_atoms=num_atoms, nfe=nfe)
