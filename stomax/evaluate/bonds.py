"""Vectorised bond perception of the EDM protocol.

Two distance computations are reproduced bit for bit, because EDM's own code
uses two different ones:

* stability (``check_stability``): float distance per pair computed as
  ``sqrt(((dx*dx + dy*dy) + dz*dz))`` in the input precision, times 100;
* the RDKit graph for validity (``build_xae_molecule``): ``torch.cdist`` on
  the (n, 3) molecule, which switches to a matrix-product formula for more
  than 25 atoms.  We call ``torch.cdist`` on batches of molecules of the same
  size, which gives the same numbers as one call per molecule, and read the
  lower triangle ``[i, j]`` with ``i > j`` as EDM does.

A pair bonds with order ``k`` when ``100 * d < length_k + margin_k`` for all
orders up to ``k`` (see :mod:`stomax.evaluate.tables`).
"""
from __future__ import annotations

import numpy as np
import torch

from . import tables

PAIR_BUDGET = 1_500_000  # pairs per vectorised chunk (memory bound)


class BondModel:
    """Lookup tables for one atom decoder (index K = unknown element)."""

    def __init__(self, decoder, dtype):
        self.decoder = tuple(decoder)
        self.K = len(decoder)
        T = tables.threshold_tables(decoder)  # (3, K, K)
        full = np.full((3, self.K + 1, self.K + 1), -np.inf)
        full[:, : self.K, : self.K] = T
        self.thr = full.astype(dtype)
        self.allowed = tables.valence_table(decoder)  # (K+1, C+1)

    def pair_index(self, t: np.ndarray) -> np.ndarray:
        return t[:, :, None] * (self.K + 1) + t[:, None, :]

    def orders(self, d100: np.ndarray, t: np.ndarray, pt: np.ndarray | None = None) -> np.ndarray:
        """Bond orders (int8) from distances in pm (B,n,n) and types (B,n)."""
        if pt is None:
            pt = self.pair_index(t)
        o = (d100 < self.thr[0].ravel().take(pt)).view(np.int8)
        o2 = (d100 < self.thr[1].ravel().take(pt)).view(np.int8)
        o3 = (d100 < self.thr[2].ravel().take(pt)).view(np.int8)
        o = o * (1 + o2 * (1 + o3))
        n = o.shape[1]
        idx = np.arange(n)
        o[:, idx, idx] = 0
        return o


def stability_distances(P: np.ndarray) -> np.ndarray:
    """(B,n,3) -> (B,n,n) distances in pm, EDM ``check_stability`` arithmetic:
    ``sqrt((dx*dx + dy*dy) + dz*dz) * 100`` in the input precision."""
    one_hundred = P.dtype.type(100)
    with np.errstate(all="ignore"):
        X = np.ascontiguousarray(P.transpose(2, 0, 1))  # (3, B, n)
        d = X[0][:, :, None] - X[0][:, None, :]
        s = d * d
        for c in (1, 2):
            np.subtract(X[c][:, :, None], X[c][:, None, :], out=d)
            np.multiply(d, d, out=d)
            np.add(s, d, out=s)
        np.sqrt(s, out=s)
        np.multiply(s, one_hundred, out=s)
        return s


def graph_distances(P: np.ndarray) -> np.ndarray:
    """(B,n,3) -> (B,n,n) distances in pm, EDM ``build_xae_molecule`` arithmetic."""
    x = torch.from_numpy(np.ascontiguousarray(P))
    with torch.no_grad():
        d = torch.cdist(x, x, p=2)
    # EDM multiplies the float tensor by 100: the same IEEE operation.
    return d.numpy() * P.dtype.type(100)


class single_torch_thread:
    """Run torch single-threaded inside (many small cdist calls are 10x
    cheaper without the intra-op thread pool)."""

    def __enter__(self):
        self.n = torch.get_num_threads()
        if self.n != 1:
            torch.set_num_threads(1)
        return self

    def __exit__(self, *exc):
        if self.n != 1:
            torch.set_num_threads(self.n)
        return False


def perceive_group(P, T, model: BondModel, single_bonds_for_graph: bool, full_graph_orders: bool = False):
    """Molecules of equal size n.

    Returns (valence (B,n) int, graph_orders (B,n,n) int8, lower triangle,
    used for the RDKit graph, graph distances (B,n,n) in pm).
    """
    pt = model.pair_index(T)
    d_stab = stability_distances(P)
    o_stab = model.orders(d_stab, T, pt)
    valence = o_stab.sum(axis=2, dtype=np.int64)
    d_graph = graph_distances(P)
    o_graph = model.orders(d_graph, T, pt)
    if single_bonds_for_graph and not full_graph_orders:
        o_graph = np.minimum(o_graph, 1)
    n = P.shape[1]
    o_graph = o_graph * np.tril(np.ones((n, n), dtype=np.int8), -1)[None]
    return valence, o_graph, d_graph


def atom_stable(valence: np.ndarray, T: np.ndarray, model: BondModel) -> np.ndarray:
    cap = model.allowed.shape[1] - 1
    return model.allowed[T, np.minimum(valence, cap)]
