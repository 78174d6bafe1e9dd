"""Where along the chain does the embedded model lose stability?  A partial-chain diagnostic.

    python benchmarks/embedded_denoise_from_t.py [--weights W.pt] [--n 100] [--size 17] \
        [--from-t 10,30,100,300] [--sampler default]

Takes ``--n`` QM9 validation molecules with ``--size`` atoms, noises them to step ``t0`` of the
forward process (``z = mu_t0 [x, h] + sigma_t0 eps``), runs the sampler back over the native
steps t0, t0 - 1, ..., 1, 0 plus EDM's t = 0 decode, and scores the result with the EDM
protocol.  Starting from clean data isolates the part of the chain below ``t0``: if stability
from small ``t0`` is already low, the model's low-noise denoising (bond lengths) is the limit;
if it is high, the loss happens earlier in the chain.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def denoise_from(model, z0, t0, sampler, seed=0):
    """Noise the clean states ``z0`` (B, n, 9) to ``t0`` and sample them back to t = 0 (the
    embedded sampler's own batch loop and t = 0 decode, native steps t0, t0 - 1, ..., 0)."""
    from stomax.embedded.sample import _sample_batch

    mu, sigma = float(model.schedule.mu[t0]), float(model.schedule.sigma[t0])
    pos, types, _ = _sample_batch(model, z0.shape[1], list(range(z0.shape[0])), list(range(t0, -1, -1)),
                                  sampler, seed, start=lambda e: mu * z0 + sigma * e)
    return pos, types


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", default=None, help="weights-only state dict (default: packaged)")
    p.add_argument("--n", type=int, default=100)
    p.add_argument("--size", type=int, default=17, help="atom count of the molecules used")
    p.add_argument("--from-t", default="10,30,100,300")
    p.add_argument("--sampler", default="default")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast network calls")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    import stomax
    from stomax.data.qm9 import load_split
    from stomax.embedded.loader import load_embedded
    from stomax.embedded.train import features
    from stomax.evaluate import evaluate

    model = load_embedded(path=a.weights, autocast="bf16" if a.bf16 else None)
    q = load_split("valid")
    rows = np.nonzero(q["node_mask"].astype(bool).sum(1) == a.size)[0][:a.n]
    if not len(rows):
        raise SystemExit(f"no validation molecule has {a.size} atoms")
    n = a.size
    x = torch.tensor(q["positions"][rows][:, :n], dtype=torch.float32)
    x = x - x.mean(1, keepdim=True)
    types = torch.tensor(q["atom_types"][rows][:, :n])
    z0 = torch.cat([x, features(types, torch.tensor(q["charges"][rows][:, :n]))], dim=-1)
    sampler = stomax.sampler(a.sampler)
    full = np.ones((len(rows), n), dtype=bool)
    out = {"weights": a.weights or "packaged", "n": len(rows), "size": n, "sampler": a.sampler,
           "bf16": a.bf16,
           "data_atom_stability": evaluate(x.numpy(), types.numpy(), full, dataset="qm9").metrics["atom_stability"],
           "from_t": {}}
    for t0 in (int(v) for v in a.from_t.split(",")):
        t_start = time.perf_counter()
        pos, ty = denoise_from(model, z0, t0, sampler, a.seed)
        m = evaluate(pos, ty, full, dataset="qm9").metrics
        out["from_t"][t0] = dict(sigma=float(model.schedule.sigma[t0]),
                                 atom_stability=m["atom_stability"], mol_stability=m["mol_stability"],
                                 validity=m["validity"], wall_s=round(time.perf_counter() - t_start, 1))
        if not a.json:
            r = out["from_t"][t0]
            print(f"from t={t0:4d} (sigma {r['sigma']:.3f}): atom {100 * r['atom_stability']:.1f} %  "
                  f"mol {100 * r['mol_stability']:.1f} %  valid {100 * r['validity']:.1f} %", flush=True)
    if a.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"({out['n']} validation molecules of {n} atoms; data itself: atom "
              f"{100 * out['data_atom_stability']:.1f} %)")


if __name__ == "__main__":
    main()
