"""Speed of the shared evaluator.

    python benchmarks/eval_speed.py [--edm-n 1000] [--no-full] [--n-jobs N]

Prints
  1. wall and CPU time for 10,000 QM9 molecules, all metrics (stability,
     RDKit validity, uniqueness);
  2. the CPU-time ratio against EDM's own ``analyze_stability_for_molecules``
     on the same molecules, measured in this run (EDM's code on the first
     ``--edm-n`` of them, extrapolated linearly per molecule; needs
     STOMAX_EDM_REPO).  EDM's novelty scan is disabled on both sides (EDM gets
     an empty training-SMILES list), which only makes EDM look faster;
  3. wall time for the full 100,000-molecule training split.
CPU time = this process + its worker processes.
"""
from __future__ import annotations

import os
import pickle
import resource
import tempfile
import time
import warnings

import click
import numpy as np


def cpu_now() -> float:
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def timed(fn, *a, **k):
    c0, t0 = cpu_now(), time.perf_counter()
    out = fn(*a, **k)
    return out, time.perf_counter() - t0, cpu_now() - c0


def edm_cpu(P, T, mask):
    repo = os.environ.get("STOMAX_EDM_REPO")
    if not repo:
        return None
    import torch

    from stomax.compat import import_checkout

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        analyze, datasets_config = import_checkout(repo, ["qm9.analyze", "configs.datasets_config"])
    analyze_stability_for_molecules = analyze.analyze_stability_for_molecules
    get_dataset_info = datasets_config.get_dataset_info
    from rdkit import RDLogger

    RDLogger.DisableLog("rdApp.*")
    mols = {"one_hot": torch.nn.functional.one_hot(torch.from_numpy(T.astype(np.int64)), 5).float()
            * torch.from_numpy(mask)[..., None],
            "x": torch.from_numpy(P), "node_mask": torch.from_numpy(mask)[..., None].float()}
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as d:
        os.makedirs(os.path.join(d, "qm9", "temp"))
        with open(os.path.join(d, "qm9", "temp", "qm9_smiles.pickle"), "wb") as f:
            pickle.dump([], f)
        os.chdir(d)
        try:
            import contextlib
            import io

            with contextlib.redirect_stdout(io.StringIO()):
                res, wall, cpu = timed(analyze_stability_for_molecules, mols, get_dataset_info("qm9", False))
        finally:
            os.chdir(cwd)
    return res, wall, cpu


@click.command()
@click.option("--n", default=10_000, show_default=True, help="molecules in the main measurement")
@click.option("--edm-n", default=1000, show_default=True, help="molecules given to EDM's code (0: skip)")
@click.option("--no-full", is_flag=True, help="skip the 100k training-split run")
@click.option("--n-jobs", default=None, type=int)
def main(n, edm_n, no_full, n_jobs):
    from stomax.data.qm9 import load_split
    from stomax.evaluate import evaluate

    d = load_split("train")
    rng = np.random.default_rng(0)
    rows = np.sort(rng.choice(len(d["index"]), size=n, replace=False))
    P, T, M = d["positions"][rows], d["atom_types"][rows], d["node_mask"][rows]
    evaluate(P[:50], T[:50], M[:50], n_jobs=1)  # imports, RDKit warm-up
    rep, wall, cpu = timed(evaluate, P, T, M, n_jobs=n_jobs)
    m = rep.metrics
    print(f"[1] {n} QM9 training molecules, all metrics: wall {wall:.2f} s, CPU {cpu:.2f} s "
          f"(target <= 3 s wall)  -> atom {100 * m['atom_stability']:.2f}  mol {100 * m['mol_stability']:.2f}  "
          f"valid {100 * m['validity']:.2f}  unique {100 * m['uniqueness']:.2f}")
    if edm_n:
        k = min(edm_n, n)
        e = edm_cpu(P[:k], T[:k], M[:k])
        if e is None:
            print("[2] STOMAX_EDM_REPO not set: EDM comparison skipped")
        else:
            (stab, (rd, _unique)), ewall, ecpu = e
            sub, swall, scpu = timed(evaluate, P[:k], T[:k], M[:k], n_jobs=n_jobs)
            per_edm, per_ours = ecpu / k, cpu / n
            print(f"[2] EDM analyze_stability_for_molecules on {k} of them: CPU {ecpu:.2f} s "
                  f"({1e3 * per_edm:.2f} ms/molecule, {per_edm * n:.0f} CPU-s extrapolated to {n}); "
                  f"stomax {1e3 * per_ours:.3f} ms/molecule -> CPU ratio {per_edm / per_ours:.0f}x (target >= 50x)")
            same = (abs(stab["mol_stable"] - sub.metrics["mol_stability"]) < 1e-12
                    and abs(rd[0] - sub.metrics["validity"]) < 1e-12)
            print(f"    same numbers on those {k}: {'yes' if same else 'NO'} "
                  f"(EDM mol {stab['mol_stable']:.4f} valid {rd[0]:.4f}; stomax {sub.metrics['mol_stability']:.4f} "
                  f"{sub.metrics['validity']:.4f}); on those {k} alone stomax took {swall:.2f} s wall, {scpu:.2f} s CPU")
    if not no_full:
        rep, wall, cpu = timed(evaluate, d["positions"], d["atom_types"], d["node_mask"], n_jobs=n_jobs)
        print(f"[3] full training split ({rep.metrics['n_molecules']} molecules): wall {wall:.2f} s, CPU {cpu:.2f} s "
              f"(target < 30 s)")
    print(f"    machine: {os.cpu_count()} CPUs visible, load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
