"""Print the paper's "Data" row: the shared evaluator (EDM protocol) on QM9's
own molecules, per split, next to what EDM's released code gives.

    python benchmarks/data_row.py [--split train --split test] [--json]

Reference values: EDM's evaluation code (qm9/analyze.py + rdkit_functions.py,
RDKit 2026.09) run on the same split files.
"""
from __future__ import annotations

import json
import sys
import time

import click

# EDM's released code on the exact split (percent).  Train/test from the
# project's split note (test also re-measured here); valid measured here with
# EDM's analyze_stability_for_molecules on the same arrays.
EDM_CODE = {
    "train": {"atom_stability": 99.36, "mol_stability": 95.29, "validity": 97.67, "uniqueness": 99.96,
              "valid_and_unique": 97.63},
    # measured here: EDM's analyze_stability_for_molecules on the valid split
    # (atm 0.993530, mol 0.952220, validity 0.976899, uniqueness 0.999942)
    "valid": {"atom_stability": 99.35, "mol_stability": 95.22, "validity": 97.69, "uniqueness": 99.99,
              "valid_and_unique": 97.68},
    "test": {"atom_stability": 99.34, "mol_stability": 95.22, "validity": 97.74, "uniqueness": 100.0,
             "valid_and_unique": 97.74},
}
PAPER = {"atom_stability": 99.0, "mol_stability": 95.2, "validity": 97.7, "valid_and_unique": 97.7}
def r2(x: float) -> float:
    """Round half up to 2 decimals (97.625 -> 97.63, as a table would)."""
    import math

    return math.floor(x * 100 + 0.5 + 1e-9) / 100


KEYS = ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique")


def data_row(splits=("train", "valid", "test"), n_jobs=None):
    from stomax.data.qm9 import evaluate_split

    rows = {}
    for s in splits:
        t = time.perf_counter()
        rep = evaluate_split(s, n_jobs=n_jobs)
        rows[s] = {k: 100 * rep.metrics[k] for k in KEYS}
        rows[s]["n_molecules"] = rep.metrics["n_molecules"]
        rows[s]["seconds"] = time.perf_counter() - t
    return rows


@click.command()
@click.option("--split", "splits", multiple=True, type=click.Choice(["train", "valid", "test"]))
@click.option("--json", "as_json", is_flag=True)
@click.option("--n-jobs", type=int, default=None)
def main(splits, as_json, n_jobs):
    rows = data_row(splits or ("train", "valid", "test"), n_jobs=n_jobs)
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    head = f"{'':18s}" + "".join(f"{k.replace('_', ' ')[:12]:>13s}" for k in KEYS)
    click.echo("QM9 Data row (stomax evaluator, EDM protocol), percent")
    click.echo(head)
    for s, r in rows.items():
        click.echo(f"{'stomax ' + s:18s}" + "".join(f"{r2(r[k]):13.2f}" for k in KEYS)
                   + f"   ({r['n_molecules']} molecules, {r['seconds']:.1f} s)")
        if s in EDM_CODE:
            e = EDM_CODE[s]
            click.echo(f"{'EDM code ' + s:18s}" + "".join(f"{e[k]:13.2f}" for k in KEYS))
            ok = all(abs(r2(r[k]) - e[k]) <= 0.01 + 1e-9 for k in KEYS)
            click.echo(f"{'':18s}match to 0.01: {'yes' if ok else 'NO'}")
    click.echo(f"{'paper (Data row)':18s}" + "".join(
        f"{PAPER[k]:13.1f}" if k in PAPER else f"{'-':>13s}" for k in KEYS))


if __name__ == "__main__":
    sys.exit(main())
