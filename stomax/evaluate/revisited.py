"""The "revisited" protocol's atom stability and validity (Nikitin et al. 2025).

Reference: F. Nikitin, I. Dunn, D. R. Koes, O. Isayev, "GEOM-Drugs Revisited: Toward More
Chemically Accurate Benchmarks for 3D Molecule Generation", arXiv:2505.00169 (2025), and its
evaluation code, https://github.com/isayevlab/geom-drugs-3dgen-evaluation
(``geom_utils/molecule_stability.py``, ``geom_utils/geom_drugs_valency_table.py``).

The rule, as defined there: for each atom count its aromatic bonds ``a`` and sum the orders of
its other bonds ``v`` (hydrogens are atoms of the graph, so ``v`` includes them); the atom is
stable iff ``(a, v)`` is listed for its element and formal charge in the valency table below.
An element or charge state the table lacks is unstable.  A molecule is stable iff all its atoms
are; it is valid iff RDKit sanitises it and it is one fragment.  A dummy atom (atomic number 0)
is skipped, as the reference skips it; a quadruple bond adds 4 to ``v``.

The reference reads the bonds of an SDF; from 3D coordinates stomax takes them from RDKit's
``rdDetermineBonds`` (:func:`stomax.evaluate._rdkit.determine_bonds`), with a named, counted
length-band fallback where RDKit finds no assignment.

:data:`VALENCE_TUPLES` is that table (``geom_drugs_h_tuple_valencies``, derived by the authors
from the cleaned GEOM-Drugs set), carried over as data.  The functions here are stomax's own.
"""
from __future__ import annotations

import dataclasses
from typing import Iterable, Sequence

#: element -> formal charge -> allowed (number of aromatic bonds, sum of the other bond orders)
VALENCE_TUPLES: dict[str, dict[int, tuple[tuple[int, int], ...]]] = {
    "Br": {0: ((0, 1),), 1: ((0, 2),)},
    "C": {0: ((0, 4), (2, 2), (2, 1), (3, 0)), -1: ((0, 3), (2, 1), (3, 0)), 1: ((0, 3), (2, 1), (3, 0))},
    "N": {0: ((0, 3), (2, 0), (2, 1), (3, 0)), 1: ((0, 4), (2, 0), (2, 1), (2, 2), (3, 0)),
          -1: ((0, 2), (2, 0)), -2: ((0, 1),)},
    "H": {0: ((0, 1),)},
    "S": {0: ((0, 2), (0, 3), (0, 6), (2, 0)), 1: ((0, 3), (2, 0), (2, 1), (3, 0)),
          2: ((0, 4), (2, 1), (2, 2)), 3: ((0, 2), (0, 5)), -1: ((0, 1),)},
    "O": {0: ((0, 2), (2, 0)), -1: ((0, 1),), 1: ((0, 3),)},
    "F": {0: ((0, 1),)},
    "Cl": {0: ((0, 1),), 1: ((0, 2),)},
    "P": {0: ((0, 3), (0, 5)), 1: ((0, 4),)},
    "I": {0: ((0, 1),), 1: ((0, 2),), 2: ((0, 3),)},
    "Si": {0: ((0, 4),), 1: ((0, 5),)},
    "B": {-1: ((0, 4),), 0: ((0, 3),)},
    "Bi": {0: ((0, 3),), 2: ((0, 5),)},
}

#: bond order of an aromatic bond in the ``(i, j, order)`` rows below (RDKit's
#: GetBondTypeAsDouble()); an order of 4 is a quadruple bond (valence 4), as in the reference
AROMATIC = 1.5


def _charge_label(q: int) -> str:
    return "" if q == 0 else f"{q:+d}"


def atom_tuples(n_atoms: int, bonds: Iterable[Sequence]) -> list[tuple[int, int]]:
    """(aromatic bond count, sum of the other bond orders) per atom.

    ``bonds``: rows ``(i, j, order)`` or ``(i, j, order, aromatic)``; a bond is aromatic when
    its order is :data:`AROMATIC` (1.5) or its fourth field is true.  Any other order counts
    towards the valence as it is (a quadruple bond, order 4, adds 4), as in the reference."""
    a = [0] * n_atoms
    v = [0.0] * n_atoms
    for b in bonds:
        i, j, o = int(b[0]), int(b[1]), float(b[2])
        arom = o == AROMATIC or (len(b) > 3 and bool(b[3]))
        for k in (i, j):
            if arom:
                a[k] += 1
            else:
                v[k] += o
    return [(a[k], int(v[k])) for k in range(n_atoms)]


def ring_aromatic(mol, flags: Sequence[bool]) -> list[bool]:
    """Keep the aromatic flag of bond ``k`` of ``mol`` only where that bond is in a ring (the 3D
    path flags bonds by length; a chain bond of aromatic length is not aromatic)."""
    from rdkit import Chem

    try:
        m2 = Chem.Mol(mol)
        m2.UpdatePropertyCache(strict=False)
        Chem.FastFindRings(m2)
        ri = m2.GetRingInfo()
        return [bool(f) and ri.NumBondRings(k) > 0 for k, f in enumerate(flags)]
    except Exception:  # noqa: BLE001 - no ring information: nothing counts as aromatic
        return [False] * len(flags)


def mark_aromatic(mol, flags: Sequence[bool]) -> None:
    """Make bond ``k`` of the RDKit (RW)Mol ``mol`` an aromatic bond, atoms included, where
    ``flags[k]`` is true: the graph the revisited rule scores, and what RDKit sanitises."""
    from rdkit import Chem

    for k, ar in enumerate(flags):
        if ar:
            bond = mol.GetBondWithIdx(k)
            bond.SetBondType(Chem.BondType.AROMATIC)
            bond.SetIsAromatic(True)
            bond.GetBeginAtom().SetIsAromatic(True)
            bond.GetEndAtom().SetIsAromatic(True)


def atom_stable(symbol: str, charge: int, combo: tuple[int, int]) -> bool:
    """Is ``combo`` = (aromatic bonds, other valence) allowed for this element and charge?"""
    return tuple(combo) in VALENCE_TUPLES.get(symbol, {}).get(int(charge), ())


def why_unstable(symbol: str, charge: int, combo: tuple[int, int]) -> str:
    """One line saying why an atom is unstable under the revisited table."""
    allowed = VALENCE_TUPLES.get(symbol)
    name = f"{symbol}{_charge_label(int(charge))}"
    if allowed is None:
        return f"{symbol} is not in the revisited valency table"
    if int(charge) not in allowed:
        return f"{name}: charge {int(charge)} is not in the revisited valency table for {symbol}"
    opts = ", ".join(f"({x},{y})" for x, y in allowed[int(charge)])
    return f"{name} has {combo[0]} aromatic bond(s) + valence {combo[1]}; allowed (aromatic, valence): {opts}"


def stable_atoms(symbols: Sequence[str], charges: Sequence[int] | None,
                 bonds: Iterable[Sequence]) -> list[bool]:
    """Per-atom stability of a bonded molecule under the revisited rule."""
    n = len(symbols)
    q = [0] * n if charges is None else [int(c) for c in charges]
    return [atom_stable(s, c, t) for s, c, t in zip(symbols, q, atom_tuples(n, bonds))]


@dataclasses.dataclass
class RevisitedResult:
    valid: bool
    stable: bool
    n_stable_atoms: int
    n_atoms: int
    reason: str | None = None


def mol_bonds(mol) -> list[tuple[int, int, float]]:
    """The bonds of an RDKit molecule as ``(i, j, order)`` rows (aromatic: 1.5)."""
    return [(b.GetBeginAtomIdx(), b.GetEndAtomIdx(), b.GetBondTypeAsDouble()) for b in mol.GetBonds()]


def is_valid(mol) -> tuple[bool, str | None]:
    """Sanitises (on a copy) and is a single fragment -> (valid, reason)."""
    from rdkit import Chem

    m = Chem.Mol(mol)
    try:
        Chem.SanitizeMol(m)
    except ValueError as e:  # RDKit's sanitisation errors derive from ValueError
        return False, f"RDKit sanitization failed: {e}"
    nfrag = len(Chem.GetMolFrags(m))
    if nfrag > 1:
        return False, f"disconnected: {nfrag} fragments (the revisited protocol needs one)"
    return True, None


def atom_verdicts(mol) -> tuple[list[bool], list[int], str | None]:
    """Per-atom stability of an RDKit molecule with its own bonds -> (stable per atom, the atoms
    counted (a dummy atom, atomic number 0, is skipped, as the reference skips it), why the
    first counted unstable atom is unstable or None)."""
    atoms = list(mol.GetAtoms())
    symbols = [a.GetSymbol() for a in atoms]
    charges = [a.GetFormalCharge() for a in atoms]
    tuples = atom_tuples(len(atoms), mol_bonds(mol))
    ok = [atom_stable(s, q, t) for s, q, t in zip(symbols, charges, tuples)]
    counted = [k for k, a in enumerate(atoms) if a.GetAtomicNum() != 0]
    bad = next((k for k in counted if not ok[k]), None)
    why = None if bad is None else f"unstable atom {bad}: {why_unstable(symbols[bad], charges[bad], tuples[bad])}"
    return ok, counted, why


def score_mol(mol) -> RevisitedResult:
    """Score an RDKit molecule with its own bonds (aromatic bonds as RDKit AROMATIC bonds;
    explicit hydrogens as atoms), as the reference's ``compute_molecules_stability`` does:
    stability from the bonds as given, validity from sanitising a copy."""
    ok, counted, why = atom_verdicts(mol)
    n_stable = sum(ok[k] for k in counted)
    valid, reason = is_valid(mol)
    return RevisitedResult(valid, n_stable == len(counted), n_stable, len(counted), reason or why)
