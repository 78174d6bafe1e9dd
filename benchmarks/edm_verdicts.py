"""The EDM protocol's per-molecule verdicts on a fixed set, saved and compared across code versions.

    python benchmarks/edm_verdicts.py --save before.json      # on the old code
    python benchmarks/edm_verdicts.py --compare before.json   # on the new code: exit 1 on any change

The set: every 4th QM9 test molecule (EDM's split, from qm9pack), unperturbed and with Gaussian
noise of 0.1 and 0.3 Angstrom (seed 0), each scored with ``--dataset qm9`` and with the same
elements under ``--dataset geom``, plus the molecule files in ``tests/fixtures`` and any
``--files`` given (e.g. sample shards).  Saved per molecule: the record (stability, stable-atom
count, validity, SMILES, reason, fragments), the per-atom stability flags and the bonds; and the
metrics.  ``--compare`` reports the first difference of each setting.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures"


def _scored(rep) -> dict:
    return {"metrics": {k: v for k, v in rep.metrics.items() if k != "stomax_version"},
            "molecules": [m.to_dict() for m in rep.molecules],
            "atom_stable": rep.atom_stable.astype(int).tolist(), "bonds": rep.bonds.tolist()}


def settings(files):
    from stomax.data.qm9 import load_split
    from stomax.evaluate import evaluate
    from stomax.evaluate.io import evaluate_file

    te = load_split("test")
    sel = np.arange(0, len(te["index"]), 4)
    P, T, M = te["positions"][sel].astype(np.float64), te["atom_types"][sel], te["node_mask"][sel]
    rng = np.random.RandomState(0)
    geom_index = np.array([0, 2, 3, 4, 5])  # H C N O F in EDM's GEOM decoder
    for noise in (0.0, 0.1, 0.3):
        Pn = P + noise * rng.randn(*P.shape)
        for ds in ("qm9", "geom"):
            rep = evaluate(Pn, T if ds == "qm9" else geom_index[T], M, dataset=ds, protocol="edm", n_jobs=1)
            yield f"qm9-test/4 noise={noise} dataset={ds}", _scored(rep)
    for f in sorted(FIXTURES.glob("qm9_sample.*")) + [Path(x) for x in files]:
        if f.suffix in (".npz", ".xyz", ".sdf"):
            yield f"file {f.name}", _scored(evaluate_file(f, dataset="qm9", protocol="edm", n_jobs=1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", type=Path)
    g.add_argument("--compare", type=Path)
    ap.add_argument("--files", nargs="*", default=[], help="more molecule files to score (QM9 decoder)")
    a = ap.parse_args(argv)
    now = dict(settings(a.files))
    n = sum(len(v["molecules"]) for v in now.values())
    if a.save:
        a.save.write_text(json.dumps(now))
        print(f"saved the EDM verdicts of {n} molecule scorings in {len(now)} settings to {a.save}")
        return 0
    before = json.loads(a.compare.read_text())
    changed = 0
    for name in sorted(set(before) | set(now)):
        x, y = before.get(name), now.get(name)
        if x is None or y is None:
            print(f"{name}: only in {'the new run' if x is None else a.compare}")
            changed += 1
            continue
        for key in ("metrics", "molecules", "atom_stable", "bonds"):
            if x[key] != y[key]:
                k = next((i for i, (u, v) in enumerate(zip(x[key], y[key])) if u != v), None) \
                    if isinstance(x[key], list) else None
                print(f"{name}: {key} differ" + (f" (first at molecule/row {k})" if k is not None else ""))
                changed += 1
                break
    print(f"EDM protocol: {n} molecule scorings in {len(now)} settings; "
          f"{'identical to ' + str(a.compare) if not changed else f'{changed} settings changed'}")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
