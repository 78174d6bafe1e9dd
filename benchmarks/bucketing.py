"""Padded vs size-bucketed sampling of EDM / UniGEM(EDM), through the code path `stomax bench`
uses (``Adapter.sample_molecules`` -> the checkout's ``qm9.sampling.sample`` -> the patched
``sample``), at the upstream's full network size with random weights.

    python benchmarks/bucketing.py --checkout $STOMAX_EDM_REPO [--repo edm] [--molecules 100]
        [--geom-molecules 16] [--nf 256 --layers 9] [--threads 1]

For each dataset (QM9: molecules padded to 29 atoms; GEOM-Drugs: 181) it prints the time per
reverse step (the difference between a 1-step and a 2-step run, so loading, masks and the t = 0
decode cancel) and the peak resident memory of the process, padded and bucketed, and their
ratios.  Every configuration runs in a fresh subprocess (peak RSS is per process); atom counts
are drawn per molecule from the dataset's histogram (EDM's config), the same in both runs.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def worker(a) -> dict:
    import torch

    import stomax
    from stomax.demo import build_model, save_model_dir, tiny_args
    from stomax.plugins import get_adapter

    torch.set_num_threads(a.threads)
    args = tiny_args(a.repo, a.dataset, nf=a.nf, n_layers=a.layers, timesteps=1000)
    model = build_model(a.checkout, args, seed=0, flavour=a.repo)[0]
    adapter = get_adapter(a.repo)
    with tempfile.TemporaryDirectory() as tmp:
        save_model_dir(model, args, Path(tmp) / "m")
        loaded = adapter.load_model(Path(tmp) / "m", checkout=a.checkout, device=a.device)
    sampler = stomax.sampler("default")
    times = {}
    with torch.no_grad():
        for k in (1, 2):
            if a.device == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            out = adapter.sample_molecules(loaded, a.molecules, sampler, n_steps=k, seed=0, batch_size=a.molecules,
                                           bucket=a.mode == "bucketed")
            if a.device == "cuda":
                torch.cuda.synchronize()
            times[k] = time.perf_counter() - t0
    counts = out["node_mask"].sum(1)
    return {"per_step_s": times[2] - times[1], "one_step_run_s": times[1],
            "peak_rss_mb": (torch.cuda.max_memory_allocated() / 2**20 if a.device == "cuda"
                            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
            "padded_to": int(out["node_mask"].shape[1]), "mean_atoms": float(counts.mean()),
            "distinct_sizes": int(len(set(counts.tolist())))}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkout", required=True, help="EDM (or UniGEM) repository root")
    p.add_argument("--repo", default="edm", choices=["edm", "unigem"])
    p.add_argument("--molecules", type=int, default=100, help="QM9 molecules per run")
    p.add_argument("--geom-molecules", type=int, default=16, help="GEOM molecules per run (181 atoms padded)")
    p.add_argument("--nf", type=int, default=256)
    p.add_argument("--layers", type=int, default=9)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu", help="cpu or cuda (peak memory: RSS on cpu, allocated on cuda)")
    p.add_argument("--datasets", default="qm9,geom")
    p.add_argument("--worker", nargs=2, metavar=("DATASET", "MODE"), help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        a.dataset, a.mode = a.worker
        if a.dataset == "geom":
            a.molecules = a.geom_molecules
        print("RESULT " + json.dumps(worker(a)))
        return
    print(f"stomax bucketing benchmark: {a.repo} network nf={a.nf} x {a.layers} layers, random weights, "
          f"{a.device}, {a.threads} torch thread(s); per step = time(2 steps) - time(1 step)")
    for dataset in a.datasets.split(","):
        res = {}
        for mode in ("padded", "bucketed"):
            cmd = [sys.executable, __file__, "--checkout", a.checkout, "--repo", a.repo, "--molecules",
                   str(a.molecules), "--geom-molecules", str(a.geom_molecules), "--nf", str(a.nf), "--layers",
                   str(a.layers), "--threads", str(a.threads), "--device", a.device, "--worker", dataset, mode]
            run = subprocess.run(cmd, capture_output=True, text=True)
            line = next((ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")), None)
            if line is None:
                sys.exit(f"{dataset} {mode} failed:\n{run.stderr[-3000:]}")
            res[mode] = json.loads(line[len("RESULT "):])
        pd, bk = res["padded"], res["bucketed"]
        n = a.molecules if dataset == "qm9" else a.geom_molecules
        print(f"\n{dataset}: {n} molecules, padded to {pd['padded_to']} atoms, mean {pd['mean_atoms']:.1f}, "
              f"{pd['distinct_sizes']} distinct sizes")
        print(f"  padded    {pd['per_step_s']:8.2f} s/step   peak RSS {pd['peak_rss_mb']:8.0f} MB")
        print(f"  bucketed  {bk['per_step_s']:8.2f} s/step   peak RSS {bk['peak_rss_mb']:8.0f} MB")
        print(f"  speed-up  {pd['per_step_s'] / bk['per_step_s']:8.2f}x          peak memory "
              f"{pd['peak_rss_mb'] / bk['peak_rss_mb']:.2f}x less")


if __name__ == "__main__":
    main()
