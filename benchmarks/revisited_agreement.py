"""The revisited protocol from 3D against the true bonds, molecule by molecule, on real QM9.

    python benchmarks/revisited_agreement.py [--split test] [--molecules N] [--noise 0.0] [--n-jobs 2]

Each QM9 molecule (EDM's split, from qm9pack) is scored twice by the "revisited" rule
(``stomax.evaluate.revisited``):

* from its coordinates, as ``stomax eval --protocol revisited`` scores a model's output
  (``evaluate(..., protocol="revisited")``: bonds, orders and charges by RDKit's rdDetermineBonds,
  total charge 0, the length-band fallback where RDKit finds none);
* from its true bonds: the molecule's SMILES in qm9pack, read by RDKit, hydrogens added
  (``score_mol``).

It prints the share of molecules whose verdict (stable, valid) is the same, where the bonds came
from, and for the molecules that differ the elements (with charge) of the atoms one side calls
unstable and the other does not count that way, plus up to ``--show`` examples.  GEOM-Drugs is not
part of this benchmark (no copy of it ships with stomax or qm9pack).  ``--noise`` adds Gaussian
noise (Angstrom) to the coordinates: not the >= 99 % figure, which is for the unperturbed geometries.
"""
from __future__ import annotations

import argparse
import collections
import csv
import sys
import time

import numpy as np


def qm9_smiles(indices) -> dict[int, str]:
    """GDB index -> qm9pack's SMILES for the molecules asked for."""
    from stomax.data.qm9 import _csv_files

    want = set(int(i) for i in indices)
    csv.field_size_limit(1 << 30)
    out = {}
    for path in _csv_files():
        with open(path, newline="") as f:
            reader = csv.reader(f)
            head = next(reader)
            ii, js = head.index("Index"), head.index("SMILES")
            for row in reader:
                if row and int(row[ii]) in want:
                    out[int(row[ii])] = row[js]
    return out


def _label(symbol: str, charge: int) -> str:
    return symbol + ("" if charge == 0 else f"{charge:+d}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", default="test")
    ap.add_argument("--molecules", type=int, default=None, help="evenly spaced subset (default: the whole split)")
    ap.add_argument("--noise", type=float, default=0.0, help="Gaussian noise on the coordinates, Angstrom")
    ap.add_argument("--n-jobs", type=int, default=None)
    ap.add_argument("--show", type=int, default=10, help="examples of disagreements to print")
    ap.add_argument("--min-agreement", type=float, default=None,
                    help="exit 1 when the verdict agreement is below this fraction (e.g. 0.99)")
    a = ap.parse_args(argv)

    from rdkit import Chem, RDLogger

    from stomax.data.qm9 import ATOM_DECODER, load_split
    from stomax.evaluate import evaluate
    from stomax.evaluate.revisited import atom_verdicts, score_mol

    RDLogger.DisableLog("rdApp.*")
    data = load_split(a.split)
    M = len(data["index"])
    sel = np.arange(M) if a.molecules is None or a.molecules >= M else \
        np.unique(np.linspace(0, M - 1, a.molecules).astype(int))
    P = data["positions"][sel].astype(np.float64)
    if a.noise:
        P = P + a.noise * np.random.RandomState(0).randn(*P.shape)
    T, mask = data["atom_types"][sel], data["node_mask"][sel]
    smiles = qm9_smiles(data["index"][sel])

    t0 = time.perf_counter()
    rep = evaluate(P, T, mask, dataset="qm9", protocol="revisited", n_jobs=a.n_jobs)
    t_3d = time.perf_counter() - t0

    n_agree = 0
    by_element = collections.Counter()  # atoms unstable on one side only, in disagreeing molecules
    sides = collections.Counter()
    examples = []
    for k, r3 in enumerate(rep.molecules):
        true_mol = Chem.AddHs(Chem.MolFromSmiles(smiles[int(data["index"][sel[k]])]))
        rt = score_mol(true_mol)
        if (r3.stable, r3.valid) == (rt.stable, rt.valid):
            n_agree += 1
            continue
        sides["3D stable, true unstable" if r3.stable and not rt.stable else
              "3D unstable, true stable" if rt.stable and not r3.stable else "validity only"] += 1
        n = r3.n_atoms
        ok3 = rep.atom_stable[k, :n]
        q3 = rep.formal_charges[k, :n]
        syms = [ATOM_DECODER[t] for t in T[k][mask[k]]]
        un3 = collections.Counter(_label(s, int(q)) for s, q, o in zip(syms, q3, ok3) if not o)
        okt, _, _ = atom_verdicts(true_mol)
        unt = collections.Counter(_label(at.GetSymbol(), at.GetFormalCharge())
                                  for at, o in zip(true_mol.GetAtoms(), okt) if not o)
        for lab, c in (un3 - unt).items():
            by_element[f"{lab} unstable from 3D only"] += c
        for lab, c in (unt - un3).items():
            by_element[f"{lab} unstable with the true bonds only"] += c
        if len(examples) < a.show:
            examples.append(f"  GDB {int(data['index'][sel[k]])} {smiles[int(data['index'][sel[k]])]}: "
                            f"3D ({r3.bond_source}) stable={r3.stable} valid={r3.valid} {r3.smiles or ''} "
                            f"[{r3.reason}] | true stable={rt.stable} valid={rt.valid} [{rt.reason}]")

    n = len(rep.molecules)
    m = rep.metrics
    print(f"QM9 {a.split}: {n} molecules, noise {a.noise:g} A; revisited protocol from 3D vs the true bonds")
    print(f"verdict (stable, valid) agreement: {n_agree}/{n} = {100 * n_agree / n:.2f} %")
    print(f"bonds from 3D: {m['n_bonds_rdkit']} by RDKit rdDetermineBonds ({m['n_bonds_rdkit_radii']} on the "
          f"covalent-radius retry), {m['n_bonds_fallback']} by the length-band fallback")
    print(f"mol stability from 3D {100 * m['mol_stability']:.2f} %, validity {100 * m['validity']:.2f} %; "
          f"3D scoring took {t_3d:.1f} s")
    if sides:
        print("disagreements: " + ", ".join(f"{v} {k}" for k, v in sides.most_common()))
        print("per element (atoms in disagreeing molecules):")
        for k, v in by_element.most_common():
            print(f"  {v:5d}  {k}")
        print("examples:")
        print("\n".join(examples))
    fallback = collections.Counter(r.bond_source for r in rep.molecules
                                   if r.bond_source and r.bond_source.startswith("length-bands"))
    for why, c in fallback.most_common(5):
        print(f"fallback {c}x: {why}")
    if a.min_agreement is not None and n_agree / n < a.min_agreement:
        print(f"FAIL: agreement below {100 * a.min_agreement:.1f} %")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
