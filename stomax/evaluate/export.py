"""Molecules a person can look at: an SDF with the evaluator's bonds and verdicts, and a PNG
grid of 2D depictions.

``write_sdf`` writes one record per molecule, in input order, with the bonds the evaluator
built the RDKit molecule from (EDM's distance bonds; under ``--dataset geom --protocol edm``
these are single bonds, as EDM gives RDKit) and, as SDF properties:

* ``stomax_index`` (0-based molecule index), ``stomax_stable``, ``stomax_valid`` (1/0),
  ``stomax_n_stable_atoms``, ``stomax_n_atoms``, ``stomax_smiles`` (RDKit's canonical SMILES
  without explicit hydrogens; empty when invalid),
* ``stomax_reason``: why the molecule is invalid (absent when valid), ``stomax_unstable_atoms``:
  the unstable atoms as ``index:element`` (0-based atom indices; absent when stable),
* ``stomax_dataset``, ``stomax_protocol``.

Under the revisited protocol the graph it scored is written — RDKit's bonds from 3D (or the
length-band fallback's), aromatic bonds as SDF bond type 4, the formal charges RDKit assigned —
so the reference's own
``compute_molecule_stability.py --sdf`` reads the same graph and gives the same stability.  Non-finite coordinates are written
as 0 (the reason says so); an element the decoder lacks is written as a dummy atom ``*``
(without a charge, which RDKit cannot write on a dummy atom; the reason names the element's index).

``write_png`` draws the first molecules (hydrogens shown in their heavy atom's label, as NH2, OH, except
those that are unstable or not bound to exactly one heavy atom, which are drawn as atoms), unstable atoms highlighted, each legend ``#index stable|unstable,
valid|invalid``.
"""
from __future__ import annotations

import os
from typing import Iterator

import numpy as np

from .._io import atomic_path
from ..errors import InputValueError
from . import tables
from .core import Report, _compact, _norm_dataset, coerce_inputs, _to_numpy
from .revisited import mark_aromatic, ring_aromatic

#: molecules drawn in the PNG grid by default, and per row
PNG_MOLECULES = 24
PNG_PER_ROW = 6


def _rdkit():
    from rdkit import Chem, RDLogger

    RDLogger.DisableLog("rdApp.*")
    return Chem


def _bond_type(Chem, order: int):
    return {1: Chem.BondType.SINGLE, 2: Chem.BondType.DOUBLE, 3: Chem.BondType.TRIPLE}.get(
        int(order), Chem.BondType.AROMATIC)


def report_mols(report: Report, positions, atom_types, node_mask=None, formal_charges=None, *,
                limit: int | None = None, aromatic_bond_type: bool = False) -> Iterator:
    """RDKit molecules (unsanitised, explicit hydrogens, one conformer) of an evaluated set,
    built from ``report``'s bonds, with the per-molecule verdicts as properties.

    ``positions``/``atom_types``/``node_mask`` are the arrays ``report`` was computed from.
    ``aromatic_bond_type=True`` writes the bonds the revisited protocol counts as aromatic as
    RDKit AROMATIC bonds (the form the reference's stability code reads) instead of their
    distance order."""
    Chem = _rdkit()
    from rdkit.Geometry import Point3D

    if report.bonds is None or report.atom_stable is None:
        raise InputValueError("this report carries no bonds (it was rebuilt from JSON or merged); "
                         "evaluate the molecules again to export them")
    decoder = tables.DECODERS[_norm_dataset(report.dataset)]
    P, T, mask = coerce_inputs(positions, atom_types, node_mask, decoder)
    if len(P) != len(report.molecules):
        raise InputValueError(f"{len(P)} molecules given but the report scored {len(report.molecules)}")
    FC = None if formal_charges is None else np.asarray(_to_numpy(formal_charges)).astype(np.int64)
    Pc, Tc, FCc = _compact(P, T, mask, FC)
    if report.formal_charges is not None:  # revisited: the charges of the graph it scored
        FCc = report.formal_charges
    bonds = report.bonds
    starts = np.searchsorted(bonds[:, 0], np.arange(len(P)))
    ends = np.searchsorted(bonds[:, 0], np.arange(len(P)), side="right")
    M = len(P) if limit is None else min(len(P), int(limit))
    for m in range(M):
        rec = report.molecules[m]
        n = rec.n_atoms
        mol = Chem.RWMol()
        for k in range(n):
            t = int(Tc[m, k])
            atom = Chem.Atom(decoder[t] if 0 <= t < len(decoder) else 0)
            if FCc is not None and FCc[m, k] and atom.GetAtomicNum():  # RDKit cannot write a charged dummy
                atom.SetFormalCharge(int(FCc[m, k]))
            atom.SetNoImplicit(True)
            mol.AddAtom(atom)
        rows = bonds[starts[m]:ends[m]].tolist()
        for _, i, j, o, _ in rows:
            mol.AddBond(int(i), int(j), _bond_type(Chem, o))
        if aromatic_bond_type and rows:  # the bonds the revisited rule counted as aromatic
            mark_aromatic(mol, ring_aromatic(mol, [r[4] for r in rows]))
        conf = Chem.Conformer(n)
        xyz = np.where(np.isfinite(Pc[m, :n]), Pc[m, :n], 0.0)
        for k in range(n):
            conf.SetAtomPosition(k, Point3D(*map(float, xyz[k])))
        mol.AddConformer(conf, assignId=True)
        out = mol.GetMol()
        out.SetProp("_Name", f"stomax molecule {m}")
        out.SetIntProp("stomax_index", m)
        out.SetIntProp("stomax_stable", int(bool(rec.stable)))
        out.SetIntProp("stomax_valid", int(bool(rec.valid)))
        out.SetIntProp("stomax_n_stable_atoms", int(rec.n_stable_atoms))
        out.SetIntProp("stomax_n_atoms", int(n))
        out.SetProp("stomax_smiles", _plain_smiles(Chem, rec.smiles))
        if rec.reason:
            out.SetProp("stomax_reason", rec.reason)
        bad = [k for k in range(n) if not report.atom_stable[m, k]]
        if bad:
            out.SetProp("stomax_unstable_atoms", " ".join(
                f"{k}:{out.GetAtomWithIdx(k).GetSymbol()}" for k in bad))
        out.SetProp("stomax_dataset", report.dataset)
        out.SetProp("stomax_protocol", report.protocol)
        yield out


def _plain_smiles(Chem, smiles: str | None) -> str:
    """RDKit's canonical SMILES without explicit hydrogens (the evaluator's SMILES keep EDM's
    form, ``[H]`` atoms included, for novelty against EDM's training list)."""
    if not smiles:
        return ""
    mol = Chem.MolFromSmiles(smiles)  # sanitises and removes the explicit hydrogens
    return Chem.MolToSmiles(mol) if mol is not None else smiles


def write_sdf(path, report: Report, positions, atom_types, node_mask=None, formal_charges=None,
              properties=None) -> int:
    """Write every molecule of ``report`` (see the module docstring); returns the count.
    ``properties``: more SDF properties, name -> one value per molecule (a conditional
    model's ``stomax_target_<property>``)."""
    Chem = _rdkit()
    count = 0
    with atomic_path(path, suffix=".sdf") as tmp:
        w = Chem.SDWriter(os.fspath(tmp))
        w.SetKekulize(False)
        w.SetForceV3000(False)
        try:
            for mol in report_mols(report, positions, atom_types, node_mask, formal_charges,
                                   aromatic_bond_type=report.protocol == "revisited"):
                for name, values in (properties or {}).items():
                    mol.SetProp(name, f"{float(values[mol.GetIntProp('stomax_index')]):.6g}")
                w.write(mol)
                count += 1
        finally:
            w.close()
    return count


def _depiction(Chem, mol):
    """2D copy without the hydrogens a reader can infer; -> (mol, kept old indices)."""
    unstable = {int(s.split(":")[0]) for s in (mol.GetProp("stomax_unstable_atoms").split()
                                                if mol.HasProp("stomax_unstable_atoms") else [])}
    drop = [a.GetIdx() for a in mol.GetAtoms()
            if a.GetAtomicNum() == 1 and a.GetIdx() not in unstable and a.GetDegree() == 1
            and a.GetNeighbors()[0].GetAtomicNum() > 1]
    rw = Chem.RWMol(mol)
    rw.RemoveAllConformers()
    for k in drop:  # the heavy atom shows its hydrogens in its label (NH2, OH)
        a = rw.GetAtomWithIdx(k).GetNeighbors()[0]
        a.SetNumExplicitHs(a.GetNumExplicitHs() + 1)
    for k in sorted(drop, reverse=True):
        rw.RemoveAtom(k)
    keep = [k for k in range(mol.GetNumAtoms()) if k not in set(drop)]
    d = rw.GetMol()
    d.UpdatePropertyCache(strict=False)
    from rdkit.Chem import rdDepictor

    rdDepictor.Compute2DCoords(d)
    return d, keep, unstable


def _drawable(Draw, mol, highlight, size: int) -> bool:
    try:
        Draw.MolsToGridImage([mol], molsPerRow=1, subImgSize=(size, size), highlightAtomLists=[highlight],
                             returnPNG=False)
        return True
    except RuntimeError:
        return False


def write_png(path, report: Report, positions, atom_types, node_mask=None, formal_charges=None, *,
              n: int = PNG_MOLECULES, per_row: int = PNG_PER_ROW, size: int = 260) -> int:
    """Draw the first ``n`` molecules as a grid; returns how many were drawn.  A molecule RDKit
    cannot lay out or draw gets an empty cell whose legend gives the reason."""
    Chem = _rdkit()
    from rdkit.Chem import Draw

    mols, legends, highlights = [], [], []
    for mol in report_mols(report, positions, atom_types, node_mask, formal_charges, limit=n):
        label = f"#{mol.GetIntProp('stomax_index')} "
        try:  # a molecule RDKit cannot lay out (e.g. atoms on top of each other): an empty cell, why
            d, keep, unstable = _depiction(Chem, mol)
        except Exception as exc:  # noqa: BLE001 - RDKit raises bare RuntimeErrors; the cell says why
            mols.append(Chem.Mol())
            highlights.append([])
            legends.append(label + f"not drawn: {str(exc)[:60]}")
            continue
        marked = [keep.index(k) for k in sorted(unstable) if k in keep]
        # RDKit cannot draw some broken geometries (highlighting a zero-length bond): drop what fails
        marked = marked if _drawable(Draw, d, marked, size) else []
        drawable = bool(marked) or _drawable(Draw, d, [], size)
        mols.append(d if drawable else Chem.Mol())
        highlights.append(marked)
        legends.append(label + f"{'stable' if mol.GetIntProp('stomax_stable') else 'unstable'}, "
                       f"{'valid' if mol.GetIntProp('stomax_valid') else 'invalid'}"
                       + ("" if drawable else " (not drawn: RDKit cannot draw it)"))
    if not mols:
        return 0
    drawn = sum(m.GetNumAtoms() > 0 for m in mols)
    img = Draw.MolsToGridImage(mols, molsPerRow=min(per_row, len(mols)), subImgSize=(size, size),
                               legends=legends, highlightAtomLists=highlights, returnPNG=False)
    with atomic_path(path, suffix=".png") as tmp:
        img.save(tmp, format="PNG")
    return drawn
