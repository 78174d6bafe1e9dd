"""Size buckets for upstreams that pad every molecule to the dataset's largest (EDM, UniGEM):
group the rows of a padded batch by atom count, run each group at its own size, join the
outputs back into the padded shapes the caller expects.  Used by the EDM family's patched
``sample``; nothing here knows an upstream."""
from __future__ import annotations

import torch


def buckets(node_mask: torch.Tensor, enabled: bool = True):
    """``[(rows, n_atoms), ...]``: the molecules of a padded batch grouped by atom count (real
    atoms first in every row, as upstream builds its masks), or None when there is nothing to
    gain (bucketing off, or every molecule already fills the padded size) or the masks are not
    prefix masks."""
    if not enabled:
        return None
    m = node_mask.reshape(node_mask.shape[0], -1) > 0.5
    counts = m.sum(dim=1)
    N = m.shape[1]
    if bool((counts == N).all()) or not torch.equal(m, torch.arange(N, device=m.device) < counts[:, None]):
        return None
    return [(torch.nonzero(counts == n).flatten().cpu(), int(n)) for n in torch.unique(counts).tolist() if n > 0] \
        if bool((counts > 0).all()) else None


def unbucket(parts, plan, B: int, N: int):
    """Join the buckets' outputs into what one padded call returns: per-atom tensors (bucket,
    n, ...) padded with zeros to (B, N, ...) in the original row order, per-molecule tensors
    (bucket, ...) in row order; tuples, lists and dicts member by member."""
    first = parts[0]
    if isinstance(first, torch.Tensor):
        if first.dim() >= 2 and all(p.shape[1] == n for p, (_, n) in zip(parts, plan)):
            out = first.new_zeros((B, N, *first.shape[2:]))
            for p, (rows, n) in zip(parts, plan):
                out[rows.to(out.device), :n] = p
            return out
        out = first.new_zeros((B, *first.shape[1:]))
        for p, (rows, _) in zip(parts, plan):
            out[rows.to(out.device)] = p
        return out
    if isinstance(first, dict):
        return {k: unbucket([p[k] for p in parts], plan, B, N) for k in first}
    if isinstance(first, (tuple, list)):
        return type(first)(unbucket([p[i] for p in parts], plan, B, N) for i in range(len(first)))
    return first
