"""The paper's "Data" row: the shared evaluator (EDM protocol) on QM9's own
molecules, per split, next to what EDM's released code gives on the same
split (EDM's qm9/analyze.py + rdkit_functions.py, RDKit 2026.09)."""
from __future__ import annotations

import math
import time

# EDM's released code on the exact split, percent.  Train and test: the
# QM9 split facts (test re-measured here); valid: measured here with
# EDM's analyze_stability_for_molecules on the same arrays (atm 0.993530,
# mol 0.952220, validity 0.976899, uniqueness 0.999942).
EDM_CODE = {
    "train": {"atom_stability": 99.36, "mol_stability": 95.29, "validity": 97.67, "uniqueness": 99.96,
              "valid_and_unique": 97.63},
    "valid": {"atom_stability": 99.35, "mol_stability": 95.22, "validity": 97.69, "uniqueness": 99.99,
              "valid_and_unique": 97.68},
    "test": {"atom_stability": 99.34, "mol_stability": 95.22, "validity": 97.74, "uniqueness": 100.0,
             "valid_and_unique": 97.74},
}
PAPER = {"atom_stability": 99.0, "mol_stability": 95.2, "validity": 97.7, "valid_and_unique": 97.7}
KEYS = ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique")
LABELS = ("atom stab.", "mol stab.", "valid", "unique", "V*U")


def r2(x: float) -> float:
    """Round half up to 2 decimals (97.625 -> 97.63, as a table would)."""
    return math.floor(x * 100 + 0.5 + 1e-9) / 100


def data_row(splits=("train", "valid", "test"), n_jobs=None) -> dict:
    """Metrics (percent) of each QM9 split scored by our evaluator."""
    from stomax.data.qm9 import evaluate_split

    rows = {}
    for s in splits:
        t = time.perf_counter()
        rep = evaluate_split(s, n_jobs=n_jobs)
        rows[s] = {k: 100 * rep.metrics[k] for k in KEYS}
        rows[s]["n_molecules"] = rep.metrics["n_molecules"]
        rows[s]["seconds"] = time.perf_counter() - t
    return rows


def format_row(rows) -> str:
    out = ["QM9 Data row (stomax evaluator, EDM protocol), percent",
           f"{'':18s}" + "".join(f"{lab:>11s}" for lab in LABELS)]
    for s, r in rows.items():
        out.append(f"{'stomax ' + s:18s}" + "".join(f"{r2(r[k]):11.2f}" for k in KEYS)
                   + f"   ({r['n_molecules']} molecules, {r['seconds']:.1f} s)")
        if s in EDM_CODE:
            e = EDM_CODE[s]
            out.append(f"{'EDM code ' + s:18s}" + "".join(f"{e[k]:11.2f}" for k in KEYS))
            ok = all(abs(r2(r[k]) - e[k]) <= 0.01 + 1e-9 for k in KEYS)
            out.append(f"{'':18s}match to 0.01: {'yes' if ok else 'NO'}")
    out.append(f"{'paper (Data row)':18s}" + "".join(
        f"{PAPER[k]:11.1f}" if k in PAPER else f"{'-':>11s}" for k in KEYS))
    out.append("(the paper's 99.0 atom stability is not what EDM's released code computes on QM9: "
               "99.36 on train, 99.34 on test)")
    return "\n".join(out)
