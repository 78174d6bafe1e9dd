"""Validation eps-MSE of embedded-model weights, by noise level: a cheap, paired A/B metric.

    python benchmarks/embedded_val_loss.py [--weights W.pt ...] [--n 2000] [--bf16] [--json]

Takes the first ``--n`` QM9 validation molecules, and for every molecule the same timestep and
noise for every set of weights (one generator, seed ``--seed``; t uniform on {0..T}), and
reports the trainer's eps-MSE (per-molecule squared error / (N (3 + F)), the position and the
feature part) averaged within the bands t < 100, 100 <= t < 300, t >= 300 and overall.  Each
weights file is scored on identical inputs, so differences between files are not sampling
noise.  Without ``--weights`` the packaged weights are scored.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

BANDS = ((0, 100), (100, 300), (300, 1001))


def inputs(n_mol, seed, T):
    """(size, x, h, t, eps_x, eps_h) batches of same-size validation molecules, fixed draws."""
    from stomax.data.qm9 import load_split
    from stomax.embedded.model import remove_mean
    from stomax.embedded.train import features

    q = load_split("valid")
    sizes = q["node_mask"].astype(bool).sum(1)
    rows = np.arange(min(n_mol, len(sizes)))
    gen = torch.Generator().manual_seed(seed)
    out = []
    for n in np.unique(sizes[rows]):
        r = rows[sizes[rows] == n]
        for i in range(0, len(r), 128):
            b = r[i:i + 128]
            x = torch.tensor(q["positions"][b][:, :n], dtype=torch.float32)
            x = x - x.mean(1, keepdim=True)
            h = features(torch.tensor(q["atom_types"][b][:, :n]), torch.tensor(q["charges"][b][:, :n]))
            t = torch.randint(0, T + 1, (len(b),), generator=gen)
            ex = remove_mean(torch.randn(len(b), n, 3, generator=gen), torch.ones(len(b), n, dtype=torch.bool))
            eh = torch.randn(len(b), n, h.shape[-1], generator=gen)
            out.append((int(n), x, h, t, ex, eh))
    return out


@torch.no_grad()
def score(model, batches):
    sched = model.schedule
    rec = {"t": [], "mse_x": [], "mse_h": []}
    for n, x, h, t, ex, eh in batches:
        mu, sigma = (v.view(-1, 1, 1) for v in sched.at(t))
        z = torch.cat([mu * x + sigma * ex, mu * h + sigma * eh], -1)
        eps = model.predict_eps(z, t.double() / sched.T)
        d = n * (3 + h.shape[-1])
        rec["t"].append(t)
        rec["mse_x"].append(((eps[..., :3] - ex) ** 2).sum((1, 2)) / d)
        rec["mse_h"].append(((eps[..., 3:] - eh) ** 2).sum((1, 2)) / d)
    t, mx, mh = (torch.cat(rec[k]) for k in ("t", "mse_x", "mse_h"))
    res = {}
    for lo, hi in BANDS + ((0, 1001),):
        sel = (t >= lo) & (t < hi)
        key = "all" if (lo, hi) == (0, 1001) else f"t{lo}-{hi - 1}"
        res[key] = {"n": int(sel.sum()), "eps_mse": float((mx + mh)[sel].mean()),
                    "eps_mse_x": float(mx[sel].mean()), "eps_mse_h": float(mh[sel].mean())}
    return res


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", nargs="*", default=[None])
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast network calls")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from stomax.embedded.loader import load_embedded

    batches = None
    out = {}
    for w in [w or None for w in (a.weights or [None])]:
        model = load_embedded(path=w, autocast="bf16" if a.bf16 else None)
        if batches is None:
            batches = inputs(a.n, a.seed, model.T)
        out[w or "packaged"] = score(model, batches)
        if not a.json:
            r = out[w or "packaged"]
            print(f"{w or 'packaged'}: " + "  ".join(f"{k} {v['eps_mse']:.4f}" for k, v in r.items()),
                  flush=True)
    if a.json:
        print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
