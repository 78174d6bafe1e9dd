"""Quality against network calls (NFE) for every sampler on the embedded model, EDM protocol.

    python benchmarks/solvers_nfe.py --out nfe.json [--n 100] [--nfe 10,20,50,100]
        [--samplers default,stomax,dpmpp_2m,dpmpp_2m_sde,sa_solver,heun] [--spacings uniform,logsnr]
        [--workers 2]

Each cell (sampler, spacing, NFE) samples the same molecules (indices 0..n-1, seed 0: the same
atom counts and starting noise for every cell) with the number of steps that spends that NFE
(``stomax.solvers.steps_for_nfe``, the t = 0 decode counted), scores them with the shared
evaluator and records atom / molecule stability, validity, the NFE the chain reports and the
sampling time.  Cells run in ``--workers`` processes (one torch thread each); the JSON is
rewritten after every cell, and a rerun skips the cells already in it.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path


def cell(name: str, spacing: str, nfe: int, n: int) -> dict:
    import torch

    torch.set_num_threads(1)
    import stomax
    from stomax.evaluate import evaluate
    from stomax.plugins import get_adapter
    from stomax.solvers import steps_for_nfe

    adapter = get_adapter("embedded")
    model = adapter.load_model()
    sampler = stomax.sampler(name)
    steps = steps_for_nfe(sampler, nfe, adapter.final_calls)
    t0 = time.process_time()
    out = adapter.sample_molecules(model, n, sampler, n_steps=steps, seed=0, batch_size=100, spacing=spacing)
    cpu = time.process_time() - t0
    m = evaluate(out["positions"], out["atom_types"], out["node_mask"], dataset="qm9").metrics
    return {"sampler": sampler.label(), "spacing": spacing, "nfe_budget": nfe, "steps": steps, "nfe": out["nfe"],
            "n": n, "atom_stability": m["atom_stability"], "mol_stability": m["mol_stability"],
            "validity": m["validity"], "cpu_s": round(cpu, 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="nfe.json")
    p.add_argument("--n", type=int, default=100)
    p.add_argument("--nfe", default="10,20,50,100")
    p.add_argument("--samplers", default="default,stomax,dpmpp_2m,dpmpp_2m_sde,sa_solver,heun")
    p.add_argument("--spacings", default="uniform,logsnr")
    p.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    a = p.parse_args(argv)
    out = Path(a.out)
    rows = json.loads(out.read_text()) if out.exists() else []
    done = {(r["sampler"], r["spacing"], r["nfe_budget"], r["n"]) for r in rows}
    todo = [(s, sp, int(k), a.n) for k in a.nfe.split(",") for s in a.samplers.split(",")
            for sp in a.spacings.split(",")]
    import stomax
    todo = [c for c in todo if (stomax.sampler(c[0]).label(), c[1], c[2], c[3]) not in done]
    print(f"{len(todo)} cells to run, {len(rows)} done", flush=True)
    with ProcessPoolExecutor(a.workers) as pool:
        futures = {pool.submit(cell, *c): c for c in todo}
        for f in as_completed(futures):
            r = f.result()
            rows.append(r)
            print(json.dumps(r), flush=True)
            tmp = out.with_name(f".{out.name}.tmp")
            tmp.write_text(json.dumps(rows, indent=1))
            tmp.replace(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
