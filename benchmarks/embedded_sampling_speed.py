"""Sampling speed of the embedded default model on this machine.

    python benchmarks/embedded_sampling_speed.py [--batch 100] [--time-steps 20] [--threads 1] \
        [--variants reference,dense,dense+bf16] [--rounds 1] [--weights W.pt]

Times ``--time-steps`` reverse steps (plus the t = 0 decode) for a batch of ``--batch`` QM9-sized
molecules drawn from the training histogram, and extrapolates linearly to the native 1000 steps
(each step is one network call with the same cost, so the extrapolation is the per-step time
x 1000).  Prints molecules per second at 1000 steps, per network variant and sampler:
``reference`` = the masked network path, ``dense`` = the no-padding path (the default),
``+bf16`` = bfloat16 autocast (``EmbeddedModel.autocast_dtype``).  The variants run in
interleaved rounds on the same weights (median over rounds), so a busy machine slows them alike.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--time-steps", type=int, default=20, help="steps actually timed (>= 2)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--samplers", default="default,stomax")
    p.add_argument("--variants", default="dense", help="comma list of reference, dense, "
                                                        "reference+bf16, dense+bf16")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--weights", default=None, help="weights-only state dict (default: packaged)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from stomax.embedded.loader import load_embedded
    from stomax.embedded.sample import sample
    model = load_embedded(path=a.weights)
    variants = a.variants.split(",")
    for v in variants:
        if v not in ("reference", "dense", "reference+bf16", "dense+bf16"):
            raise SystemExit(f"--variants: unknown variant {v!r} (reference, dense, reference+bf16, "
                             "dense+bf16)")
    res = {"device": f"CPU {platform.processor() or platform.machine()}, {a.threads} thread(s)",
           "batch": a.batch, "timed_steps": a.time_steps, "extrapolated_to": 1000, "rounds": a.rounds,
           "results": {}}
    per = {(v, s): [] for v in variants for s in a.samplers.split(",")}
    for _ in range(a.rounds):
        for (v, name) in per:
            model.net.dense_path = v.startswith("dense")
            model.autocast_dtype = torch.bfloat16 if v.endswith("+bf16") else None
            # two runs with k and 2k steps: the difference is the per-step cost, the rest is
            # overhead (t = 0 decode, batching), counted once
            t0 = time.perf_counter()
            sample(model, a.batch, name, n_steps=a.time_steps, seed=0, batch_size=a.batch)
            t1 = time.perf_counter()
            sample(model, a.batch, name, n_steps=2 * a.time_steps, seed=0, batch_size=a.batch)
            t2 = time.perf_counter()
            per_step = ((t2 - t1) - (t1 - t0)) / a.time_steps
            overhead = max(0.0, (t1 - t0) - per_step * a.time_steps)
            per[(v, name)].append((per_step, per_step * 1000 + overhead))
    for (v, name), runs in per.items():
        per_step = statistics.median(r[0] for r in runs)
        total = statistics.median(r[1] for r in runs)
        res["results"][f"{v}/{name}"] = {"variant": v, "sampler": name, "s_per_step_per_batch": per_step,
                                         "s_for_1000_steps": total,
                                         "molecules_per_s_1000_steps": a.batch / total}
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        print(res["device"], f"batch {a.batch}, timed {a.time_steps} and {2 * a.time_steps} steps, "
              f"extrapolated to 1000, median of {a.rounds} round(s)")
        for k, v in res["results"].items():
            print(f"  {k:24s} {v['s_per_step_per_batch'] * 1000:.1f} ms/step/batch  "
                  f"{v['s_for_1000_steps']:.0f} s per 1000 steps  "
                  f"{v['molecules_per_s_1000_steps']:.3f} molecules/s")


if __name__ == "__main__":
    main()
