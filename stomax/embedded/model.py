"""A compact dense E(n)-equivariant GNN (Satorras et al. 2021) that predicts the noise eps.

Written for padded batches: positions ``x`` (B, N, 3), features ``h`` (B, N, F), node mask
(B, N) and a fully connected edge mask (no self loops, no padding).  The first edge linear layer
is split into source / target / edge parts (W [h_i, h_j, e] = W_s h_i + W_t h_j + W_e e), so the
per-edge cost is one H x H matrix product for the message and one for the coordinate weight.

Layout follows EDM's dynamics: h gets the time t (in [0, 1]) as one extra input feature, the
edge attributes are the current and the initial squared distance, the coordinate update is
``x_i += sum_j (x_i - x_j) / (|x_i - x_j| + 1) * tanh(phi_x(m_ij)) * range``, and the coordinate
output is ``x_final - x`` projected to zero centre of mass.  Rotating / translating the input
rotates (resp. leaves unchanged) the coordinate output; the feature output is invariant.

Batches without padding (every batch the embedded trainer and sampler build) take a dense path
with the same weights and the same function up to float round-off: the coordinate-weight and
attention projections share one matrix product, no edge mask is multiplied in (a self loop
has x_i - x_j = 0, and its message is subtracted from the aggregate instead), and without
autograd the activations run in place.  ``EGNNDynamics.dense_path = False`` forces the masked
reference path (the way to time the two against each other).
"""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

from ..noise import remove_mean  # noqa: F401 - one implementation; part of this module's names

__all__ = ["EGNNLayer", "EGNNDynamics", "remove_mean", "edge_mask_from_nodes"]


def edge_mask_from_nodes(node_mask: torch.Tensor) -> torch.Tensor:
    """(B, N) bool -> (B, N, N) bool: both atoms real and i != j."""
    nm = node_mask.bool()
    em = nm.unsqueeze(1) & nm.unsqueeze(2)
    eye = torch.eye(nm.shape[1], dtype=torch.bool, device=nm.device)
    return em & ~eye


class EGNNLayer(nn.Module):
    def __init__(self, hidden: int, coords_range: float, edge_in: int = 2):
        super().__init__()
        self.e_src = nn.Linear(hidden, hidden)
        self.e_dst = nn.Linear(hidden, hidden, bias=False)
        self.e_attr = nn.Linear(edge_in, hidden, bias=False)
        self.e_2 = nn.Linear(hidden, hidden)
        self.att = nn.Linear(hidden, 1)
        self.n_1 = nn.Linear(2 * hidden, hidden)
        self.n_2 = nn.Linear(hidden, hidden)
        self.c_1 = nn.Linear(hidden, hidden)
        self.c_2 = nn.Linear(hidden, 1, bias=False)
        nn.init.xavier_uniform_(self.c_2.weight, gain=0.001)
        self.coords_range = float(coords_range)

    def forward(self, h, x, d0, node_mask_f, edge_mask_f):
        # h (B,N,H), x (B,N,3), d0 (B,N,N,1), node_mask_f (B,N,1), edge_mask_f (B,N,N,1);
        # node_mask_f None = no padding (the dense path)
        if node_mask_f is None:
            return self._forward_dense(h, x, d0)
        diff = x.unsqueeze(2) - x.unsqueeze(1)                      # (B,N,N,3)  x_i - x_j
        d2 = (diff * diff).sum(-1, keepdim=True)                    # (B,N,N,1)
        e = torch.cat([d2, d0], dim=-1)
        m = self.e_src(h).unsqueeze(2) + self.e_dst(h).unsqueeze(1) + self.e_attr(e)
        m = F.silu(self.e_2(F.silu(m)))                             # (B,N,N,H)
        # coordinate update from the message
        w = torch.tanh(self.c_2(F.silu(self.c_1(m)))) * self.coords_range
        unit = diff / (torch.sqrt(d2 + 1e-8) + 1.0)
        x = x + (unit * w * edge_mask_f).sum(2)
        # invariant update (attention-gated sum aggregation, EDM normalisation factor 1)
        agg = (m * torch.sigmoid(self.att(m)) * edge_mask_f).sum(2)
        h = h + self.n_2(F.silu(self.n_1(torch.cat([h, agg], dim=-1))))
        return h * node_mask_f, x * node_mask_f

    def _forward_dense(self, h, x, d0):
        """The same layer for a batch without padding (all atoms real, self loops excluded)."""
        inplace = not torch.is_grad_enabled()
        H = h.shape[-1]
        diff = x.unsqueeze(2) - x.unsqueeze(1)
        d2 = (diff * diff).sum(-1, keepdim=True)
        m = self.e_attr(torch.cat([d2, d0], dim=-1))
        m = m + self.e_src(h).unsqueeze(2)
        m = m + self.e_dst(h).unsqueeze(1)
        m = F.silu(self.e_2(F.silu(m, inplace=inplace)), inplace=inplace)
        # one product for the coordinate MLP's first layer and the attention logit
        ca = F.linear(m, torch.cat([self.c_1.weight, self.att.weight]),
                      torch.cat([self.c_1.bias, self.att.bias]))
        w = torch.tanh(self.c_2(F.silu(ca[..., :H])))
        unit = diff / (torch.sqrt(d2 + 1e-8) + 1.0)   # zero on the diagonal: no self term
        x = x + (unit * w).sum(2) * self.coords_range
        g = m * torch.sigmoid(ca[..., H:])
        agg = g.sum(2) - torch.diagonal(g, dim1=1, dim2=2).transpose(1, 2)
        h = h + self.n_2(F.silu(self.n_1(torch.cat([h, agg.to(h.dtype)], dim=-1))))
        return h, x


class EGNNDynamics(nn.Module):
    """eps-prediction network: (x_t, h_t, t) -> (eps_x, eps_h).

    ``in_node_nf`` counts the diffused feature channels (5 one-hot + 1 charge for QM9); the time
    is appended internally.
    """

    def __init__(self, in_node_nf: int = 6, hidden: int = 96, n_layers: int = 5,
                 coords_range: float = 15.0):
        super().__init__()
        self.config = dict(in_node_nf=in_node_nf, hidden=hidden, n_layers=n_layers,
                           coords_range=coords_range)
        self.in_node_nf = in_node_nf
        self.embed = nn.Linear(in_node_nf + 1, hidden)
        self.layers = nn.ModuleList(
            [EGNNLayer(hidden, coords_range / n_layers) for _ in range(n_layers)])
        self.out = nn.Linear(hidden, in_node_nf)

    #: take the dense path for batches without padding (False: always the masked reference)
    dense_path = True

    def forward(self, x, h, t, node_mask):
        """x (B,N,3), h (B,N,F), t (B,) or scalar in [0,1], node_mask (B,N) bool or None (no
        padding: the dense path, with no read of the mask; a given mask is read once to choose)."""
        if node_mask is None:
            return self._forward_dense(x, h, t)
        if self.dense_path and bool(node_mask.all()):
            return self._forward_dense(x, h, t)
        B, N, _ = x.shape
        nm = node_mask.to(x.dtype)
        nmf = nm.unsqueeze(-1)
        emf = edge_mask_from_nodes(node_mask).to(x.dtype).unsqueeze(-1)
        x = x * nmf
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
        if t.dim() == 0:
            t = t.expand(B)
        ht = t.view(B, 1, 1).expand(B, N, 1)
        hh = self.embed(torch.cat([h * nmf, ht], dim=-1)) * nmf
        diff = x.unsqueeze(2) - x.unsqueeze(1)
        d0 = (diff * diff).sum(-1, keepdim=True)
        xx = x
        for layer in self.layers:
            hh, xx = layer(hh, xx, d0, nmf, emf)
        eps_h = self.out(hh) * nmf
        eps_x = remove_mean(xx - x, node_mask)
        return eps_x, eps_h

    def _forward_dense(self, x, h, t):
        B, N, _ = x.shape
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
        if t.dim() == 0:
            t = t.expand(B)
        hh = self.embed(torch.cat([h, t.view(B, 1, 1).expand(B, N, 1)], dim=-1))
        diff = x.unsqueeze(2) - x.unsqueeze(1)
        d0 = (diff * diff).sum(-1, keepdim=True)
        xx = x
        for layer in self.layers:
            hh, xx = layer(hh, xx, d0, None, None)
        eps_x = xx - x
        return eps_x - eps_x.mean(1, keepdim=True), self.out(hh)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
