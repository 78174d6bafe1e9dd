"""Wall-time overhead of the stomax EDM patch: patched ``sample`` vs native ``sample``.

Same upstream model (random weights, built by the checkout's own ``qm9.models.get_model``),
same batch, same seed; native and patched runs alternate and the minimum over ``--reps`` is
compared (robust against a busy machine).  The patched run uses ``sampler="default"`` (the
native rule through stomax: network + family step + masks), so the ratio is pure overhead.

    python benchmarks/overhead_edm.py --repo $STOMAX_EDM_REPO            # tiny: nf 32, 2 layers
    python benchmarks/overhead_edm.py --nf 256 --layers 9 --batch 16     # EDM's QM9 size
"""
from __future__ import annotations

import argparse
import os
import statistics
import time


def main(argv=None) -> float:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repo", default=os.environ.get("STOMAX_EDM_REPO"), help="EDM checkout ($STOMAX_EDM_REPO)")
    p.add_argument("--nf", type=int, default=32)
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--steps", type=int, default=200, help="diffusion steps T of the model")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--n-nodes", type=int, default=19)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--sampler", default="default")
    a = p.parse_args(argv)
    if not a.repo:
        p.error("pass --repo or set STOMAX_EDM_REPO to an EDM checkout")

    import torch

    import stomax
    import upstream_models

    torch.set_num_threads(a.threads)
    args = upstream_models.tiny_args("edm", nf=a.nf, n_layers=a.layers, timesteps=a.steps)
    model, _, _ = upstream_models.build_model(a.repo, args)
    B, N = a.batch, a.n_nodes
    nm = torch.ones(B, N, 1)
    for i in range(B):  # a spread of molecule sizes, padded like qm9.sampling.sample
        nm[i, max(2, N - i):] = 0
    em = (nm.view(B, N, 1) * nm.view(B, 1, N) * (1 - torch.eye(N))).view(-1, 1)
    smp = stomax.sampler(a.sampler)

    def native():
        torch.manual_seed(0)
        return model.sample(B, N, nm, em, None)

    def patched():
        torch.manual_seed(0)
        with stomax.use(model, smp):
            return model.sample(B, N, nm, em, None)

    patched(), native()  # warm up (plugin manager, allocator)
    times = {"native": [], "patched": []}
    for _ in range(a.reps):
        for name, fn in (("native", native), ("patched", patched)):
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    tn, tp = min(times["native"]), min(times["patched"])
    ratio = tp / tn
    print(f"EDM model nf={a.nf} layers={a.layers} T={a.steps}, batch {B} x {N} nodes, "
          f"{a.threads} thread(s), sampler {smp.label()}, {a.reps} alternating reps")
    print(f"  native  sample: min {tn:.3f} s  median {statistics.median(times['native']):.3f} s  "
          f"({tn / a.steps * 1e3:.2f} ms/step)")
    print(f"  patched sample: min {tp:.3f} s  median {statistics.median(times['patched']):.3f} s  "
          f"({tp / a.steps * 1e3:.2f} ms/step)")
    print(f"  overhead ratio patched/native (min over reps): {ratio:.3f}  "
          f"(median ratio {statistics.median(times['patched']) / statistics.median(times['native']):.3f}; "
          f"target <= 1.02)")
    return ratio


if __name__ == "__main__":
    main()
