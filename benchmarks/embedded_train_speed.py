"""Training speed of the embedded model's step on this machine (forward, backward, Adam, EMA).

    python benchmarks/embedded_train_speed.py [--configs "64,64+energy,256"] [--steps 30] \
        [--rounds 3] [--threads 1] [--bf16] [--hidden 128] [--layers 4]

Each config is ``BATCH[+energy][+fp32|+bf16][+ref]`` (``+ref``: the masked reference network
path instead of the dense one).  The configs run in interleaved rounds on the same
real QM9 training batches (the trainer's size-bucketed order), so a busy machine slows them alike;
the report is the median over rounds of steps/s and molecules/s (= steps/s x batch).
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch


def _parse(cfg: str, default_bf16: bool):
    parts = cfg.split("+")
    out = dict(batch=int(parts[0]), energy=0.0, bf16=default_bf16, dense=True)
    for p in parts[1:]:
        if p == "energy":
            out["energy"] = 0.05
        elif p in ("bf16", "fp32"):
            out["bf16"] = p == "bf16"
        elif p == "ref":
            out["dense"] = False
        else:
            raise SystemExit(f"config {cfg!r}: unknown part {p!r} "
                             "(use BATCH[+energy][+bf16|+fp32][+ref])")
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", default="64,64+energy,256")
    p.add_argument("--steps", type=int, default=30, help="timed steps per config and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--bf16", action="store_true", help="bf16 autocast unless a config says +fp32")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from stomax.embedded.model import EGNNDynamics
    from stomax.embedded.schedule import Schedule
    from stomax.embedded.train import NUM_CLASSES, diffusion_loss, epoch_batches, features, load_buckets

    configs = {c: _parse(c, a.bf16) for c in a.configs.split(",")}
    buckets = load_buckets()
    sched = Schedule(1000)
    torch.manual_seed(0)
    model = EGNNDynamics(in_node_nf=NUM_CLASSES + 1, hidden=a.hidden, n_layers=a.layers)
    ema = EGNNDynamics(in_node_nf=NUM_CLASSES + 1, hidden=a.hidden, n_layers=a.layers)
    ema.load_state_dict(model.state_dict())
    opt = torch.optim.Adam(model.parameters(), lr=1e-5, amsgrad=True)
    gen = torch.Generator().manual_seed(0)
    plans = {c: [b for b in epoch_batches(buckets, cfg["batch"], 0, 0)
                 if len(b[1]) == cfg["batch"]][: a.steps + 1] for c, cfg in configs.items()}

    def step(cfg, n, idx):
        P, Ty, Ch = buckets[n]
        it = torch.from_numpy(idx)
        x, h = P[it], features(Ty[it], Ch[it])
        model.dense_path = cfg["dense"]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg["bf16"]):
            loss = diffusion_loss(model, sched, x, h, gen, energy_weight=cfg["energy"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1e3)
        opt.step()
        with torch.no_grad():
            for pe, pm in zip(ema.parameters(), model.parameters()):
                pe.mul_(0.999).add_(pm, alpha=0.001)

    rates = {c: [] for c in configs}
    for _ in range(a.rounds):
        for c, cfg in configs.items():
            step(cfg, *plans[c][0])   # warm-up step (allocator, autocast caches)
            t0 = time.perf_counter()
            for n, idx in plans[c][1:]:
                step(cfg, n, idx)
            rates[c].append(len(plans[c][1:]) / (time.perf_counter() - t0))
    res = {"device": f"CPU {platform.processor() or platform.machine()}, {a.threads} thread(s)",
           "network": f"hidden {a.hidden}, {a.layers} layers", "configs": {}}
    for c, cfg in configs.items():
        sps = statistics.median(rates[c])
        res["configs"][c] = dict(cfg, steps_per_s=sps, molecules_per_s=sps * cfg["batch"],
                                 ms_per_step=1000 / sps, rounds=rates[c])
    if a.json:
        print(json.dumps(res, indent=1))
        return
    print(res["device"], res["network"], f"median of {a.rounds} rounds x {a.steps} steps")
    for c, r in res["configs"].items():
        print(f"  {c:16s} {r['ms_per_step']:7.1f} ms/step  {r['steps_per_s']:6.2f} steps/s  "
              f"{r['molecules_per_s']:7.1f} molecules/s")


if __name__ == "__main__":
    main()
