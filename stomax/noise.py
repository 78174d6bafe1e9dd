"""Where each step's noise comes from, and the zero-centre-of-mass projection.

* :class:`GlobalNoise` draws from the global torch RNG, in the order the caller asks, so an
  adapter that asks in the upstream order reproduces the native sampler bit for bit.
* :class:`PerMoleculeNoise` gives every molecule its own generator seeded from
  ``(run seed, molecule index)`` and draws only its real atoms: a molecule's noise does not
  depend on batch size, batch order, padding or the number of workers.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .errors import SamplerValueError


def as_mask(node_mask: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor | None:
    """``node_mask`` as a (B, N, 1) tensor of ``x``'s dtype (accepts (B, N) or (B, N, 1))."""
    if node_mask is None:
        return None
    m = node_mask
    if m.dim() == x.dim() - 1:
        m = m.unsqueeze(-1)
    return m.to(dtype=x.dtype)


def remove_mean(x: torch.Tensor, node_mask: torch.Tensor | None = None, n_dims: int | None = None) -> torch.Tensor:
    """Project the first ``n_dims`` channels (default all) of (B, N, D) ``x`` to zero centre of
    mass over the real atoms; other channels are returned unchanged."""
    n_dims = x.shape[-1] if n_dims is None else n_dims
    if n_dims == 0:
        return x
    pos = x[..., :n_dims]
    m = as_mask(node_mask, x)
    if m is None:
        pos = pos - pos.mean(dim=-2, keepdim=True)
    else:
        n = m.sum(dim=-2, keepdim=True).clamp(min=1)
        pos = (pos - (pos * m).sum(dim=-2, keepdim=True) / n) * m
    if n_dims == x.shape[-1]:
        return pos
    return torch.cat([pos, x[..., n_dims:]], dim=-1)


def molecule_seed(run_seed: int, index: int) -> int:
    """A 63-bit seed for molecule ``index`` of a run seeded ``run_seed`` (SeedSequence hash)."""
    state = np.random.SeedSequence([int(run_seed) & 0xFFFFFFFF, int(index) & 0xFFFFFFFF,
                                    int(index) >> 32]).generate_state(2, dtype=np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


def draw_num_atoms(sizes: Sequence[int], probs: Sequence[float], run_seed: int,
                   indices: Sequence[int]) -> np.ndarray:
    """Atom count of each molecule ``indices[k]`` from the histogram ``(sizes, probs)`` (probs
    summing to 1), one uniform draw per molecule from its own seed: independent of batching
    and workers."""
    sizes = np.asarray(sizes, dtype=np.int64)
    cdf = np.cumsum(np.asarray(probs, dtype=np.float64))
    out = np.empty(len(indices), dtype=np.int64)
    for k, i in enumerate(indices):
        u = np.random.default_rng([molecule_seed(run_seed, int(i)), 0x5A5E]).random()
        out[k] = sizes[min(int(np.searchsorted(cdf, u, side="right")), len(sizes) - 1)]
    return out


def to_device(x: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A host tensor on ``device`` without stalling the device's stream: CUDA gets a
    non-blocking copy out of pinned memory (a copy from pageable memory waits for the stream)."""
    device = torch.device(device)
    if device.type == "cpu":
        return x
    if device.type == "cuda":
        return x.pin_memory().to(device, non_blocking=True)
    return x.to(device)


class GlobalNoise:
    """Standard normal noise from the global torch RNG, masked and CoM-projected."""

    def __call__(self, like: torch.Tensor, node_mask=None, n_com_dims: int = 3) -> torch.Tensor:
        z = torch.randn(like.shape, dtype=like.dtype, device=like.device)
        m = as_mask(node_mask, like)
        if m is not None:
            z = z * m
        return remove_mean(z, node_mask, n_com_dims)


class FlatNoise:
    """Noise for a flat ``(n_nodes, D)`` layout where ``segment_ids[j]`` is the molecule of node
    ``j`` (BFN codebases).  ``rng="global"``: ``torch.randn`` from the global RNG in the
    caller's order; ``rng="per_molecule"``: molecule ``first_index + k`` (segment ``k``) draws
    only its own atoms from its own generator.  No masking or projection (the caller's)."""

    def __init__(self, rng: str, run_seed: int, segment_ids: torch.Tensor, first_index: int = 0):
        self.generators = None
        if rng == "per_molecule":
            seg = segment_ids.cpu()
            n_mol = int(seg.max().item()) + 1 if seg.numel() else 0
            self.rows = [torch.nonzero(seg == k).flatten() for k in range(n_mol)]
            self.generators = [torch.Generator(device="cpu").manual_seed(molecule_seed(run_seed, first_index + k))
                               for k in range(n_mol)]

    def __call__(self, like: torch.Tensor) -> torch.Tensor:
        if self.generators is None:
            return torch.randn(like.shape, dtype=like.dtype, device=like.device)
        out = torch.zeros(like.shape, dtype=like.dtype)
        for g, rows in zip(self.generators, self.rows):
            if len(rows):
                out[rows] = torch.randn((len(rows), *like.shape[1:]), generator=g, dtype=like.dtype)
        return to_device(out, like.device)


class PerMoleculeNoise:
    """Per-molecule generators: row ``b`` of every draw comes from molecule ``indices[b]``."""

    def __init__(self, run_seed: int, indices: Sequence[int]):
        self.run_seed = int(run_seed)
        self.indices = [int(i) for i in indices]
        self.generators = []
        for i in self.indices:
            g = torch.Generator(device="cpu")
            g.manual_seed(molecule_seed(self.run_seed, i))
            self.generators.append(g)
        self._mask, self._counts = None, None  # the last node mask seen and its atom counts

    def counts(self, node_mask, like: torch.Tensor) -> list[int]:
        """Real atoms per molecule of ``node_mask``, read once per mask (a chain passes the same
        mask every step, so the device is read once per chain, not per step)."""
        if node_mask is None:
            return [like.shape[-2]] * like.shape[0]
        if node_mask is not self._mask:
            first = as_mask(node_mask, like)[..., 0].cpu()
            counts = first.sum(dim=-1).round().to(torch.long)
            # real atoms must come first (padding at the end), as in every upstream codebase
            if not torch.equal(first.bool(), torch.arange(like.shape[-2]).unsqueeze(0) < counts.unsqueeze(1)):
                raise SamplerValueError("per-molecule noise needs node masks with the real atoms first "
                                        "(padding at the end of each molecule's row)")
            self._mask, self._counts = node_mask, counts.tolist()
        return self._counts

    def __call__(self, like: torch.Tensor, node_mask=None, n_com_dims: int = 3) -> torch.Tensor:
        if like.shape[0] != len(self.generators):
            raise SamplerValueError(f"noise for {like.shape[0]} molecules requested, "
                             f"but this source holds {len(self.generators)}")
        out = torch.zeros(like.shape, dtype=like.dtype)
        counts = self.counts(node_mask, like)
        rest = like.shape[-1:] if like.dim() == 3 else like.shape[2:]
        for b, (g, n) in enumerate(zip(self.generators, counts)):
            if n:
                z = torch.randn((n, *rest), generator=g, dtype=like.dtype)
                # project per molecule: bit-identical whatever the padding
                out[b, :n] = remove_mean(z, None, n_com_dims) if n_com_dims else z
        return to_device(out, like.device)
