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


def report(rows: list[dict], figure: str | None = None, figure_spacing: str = "logsnr") -> str:
    """A markdown table (one row per sampler x spacing, ``atom / mol / valid %`` per NFE) and,
    with ``figure``, metric vs NFE (log x) in three panels with binomial error bars."""
    rows = [r for r in rows if r["nfe_budget"] <= 1001]
    nfes = sorted({r["nfe"] for r in rows})
    keys = sorted({(r["sampler"], r["spacing"]) for r in rows})
    cell = {(r["sampler"], r["spacing"], r["nfe"]): r for r in rows}
    lines = ["| sampler | spacing | " + " | ".join(f"NFE {k}" for k in nfes) + " |",
             "|---|---|" + "---:|" * len(nfes)]
    for smp, sp in keys:
        vals = []
        for k in nfes:
            r = cell.get((smp, sp, k))
            vals.append("" if r is None else f"{100 * r['atom_stability']:.1f} / {100 * r['mol_stability']:.0f} / "
                                                 f"{100 * r['validity']:.0f}")
        lines.append(f"| {smp} | {sp} | " + " | ".join(vals) + " |")
    if figure:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np

        fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
        for ax, (key, title) in zip(axes, [("atom_stability", "atom stability (%)"),
                                           ("mol_stability", "molecule stability (%)"), ("validity", "validity (%)")]):
            for smp, sp in keys:
                if sp != figure_spacing:
                    continue
                pts = sorted((r["nfe"], r[key], r["n"], r.get("atoms", None)) for r in rows
                             if (r["sampler"], r["spacing"]) == (smp, sp) and r["nfe"] < 1000)
                if not pts:
                    continue
                x = np.array([q[0] for q in pts])
                y = np.array([q[1] for q in pts])
                n = np.array([q[2] for q in pts])
                err = np.sqrt(y * (1 - y) / n)  # binomial; atoms within a molecule correlate (an underestimate)
                ax.errorbar(x, 100 * y, yerr=100 * err, marker="o", ms=3, capsize=2,
                            label=smp)
            for r in rows:  # the 1000-step references as dashed lines
                if r["nfe"] >= 1000:
                    ax.axhline(100 * r[key], ls="--", lw=0.8, color="grey")
                    ax.text(10, 100 * r[key], f" {r['sampler']}@1000 steps", fontsize=7, va="bottom", color="grey")
            ax.set_xscale("log")
            ax.set_xlabel("network calls (NFE)")
            ax.set_title(f"{title}, {figure_spacing} spacing")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(figure, dpi=110)
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="nfe.json")
    p.add_argument("--n", type=int, default=100)
    p.add_argument("--nfe", default="10,20,50,100")
    p.add_argument("--samplers", default="default,stomax,dpmpp_2m,dpmpp_2m_sde,sa_solver,heun")
    p.add_argument("--spacings", default="uniform,logsnr")
    p.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    p.add_argument("--report", action="store_true", help="print the table of --out (and --figure) only")
    p.add_argument("--figure", default=None, help="with --report: draw metric vs NFE to this PNG")
    a = p.parse_args(argv)
    out = Path(a.out)
    if a.report:
        print(report(json.loads(out.read_text()), a.figure))
        return 0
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
