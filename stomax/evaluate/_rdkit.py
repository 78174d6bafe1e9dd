"""RDKit part of the evaluator (validity / SMILES), run in worker processes.

Molecules are passed as flat arrays (atom symbols by index, bonds as
(i, j, order) rows with i > j in row-major order, which is the order EDM adds
them in; under the revisited protocol also the coordinates, from which RDKit's
``rdDetermineBonds`` finds the bonds) so that chunks are cheap to ship to workers.
"""
from __future__ import annotations

import numpy as np

_BT = None
_ATOMS: dict = {}
_SHARED = None  # set by the parent before forking workers


def _init():
    global _BT
    if _BT is None:
        from rdkit import Chem, RDLogger

        RDLogger.DisableLog("rdApp.*")
        _BT = {1: Chem.BondType.SINGLE, 2: Chem.BondType.DOUBLE,
               3: Chem.BondType.TRIPLE, 4: Chem.BondType.AROMATIC}
    return _BT


def _sanitize_smiles(mol):
    """EDM's ``mol2smiles``: sanitize in place, SMILES or (None, error)."""
    from rdkit import Chem

    try:
        Chem.SanitizeMol(mol)
    except ValueError as e:  # RDKit's sanitization errors derive from ValueError
        return None, str(e) or type(e).__name__
    return Chem.MolToSmiles(mol), None


#: the revisited protocol from 3D: molecules larger than this are not given to RDKit's bond-order
#: search (its cost grows with the size of a conjugated system); they take the length-band fallback
REVISITED_MAX_ATOMS = 300
#: per-molecule bound on RDKit's bond-order search (``DetermineBondOrders(maxIterations=...)``);
#: the QM9 test set needs far fewer (none reaches 1,000)
REVISITED_MAX_ITERATIONS = 100_000
#: the retry's connectivity: RDKit's covalent-radius ("van der Waals") method with this factor on
#: the radii (tighter than connect-the-dots, which bonds the bridgeheads of strained cages)
RETRY_COV_FACTOR = 1.1
#: where a molecule's revisited bonds came from (``MoleculeRecord.bond_source``)
BONDS_RDKIT, BONDS_RDKIT_RETRY, BONDS_FALLBACK = "rdkit", "rdkit-radii", "length-bands"


def determine_bonds(symbols, xyz, charge: int = 0):
    """Bonds, bond orders and formal charges of a molecule from its coordinates by RDKit's
    ``rdDetermineBonds`` (xyz2mol: ``DetermineConnectivity``, then ``DetermineBondOrders`` with the
    molecule's total charge).  Connectivity by RDKit's default (connect-the-dots) first; where no
    bond orders fit it or the result does not sanitise (strained cages, where a 1-3 distance
    passes for a bond), by covalent radii times :data:`RETRY_COV_FACTOR`; where neither sanitises,
    the first assignment found.  (RDKit's extended-Hueckel connectivity is not used: it ends the
    process on a molecule with no valence electrons, e.g. ``[H+]``, or with atoms at one point.)
    -> (molecule, source) or (None, why no assignment was found)."""
    from rdkit import Chem
    from rdkit.Chem import rdDetermineBonds
    from rdkit.Geometry import Point3D

    n = len(symbols)
    if n > REVISITED_MAX_ATOMS:
        return None, f"{n} atoms, more than the {REVISITED_MAX_ATOMS} given to RDKit's bond-order search"
    base = Chem.RWMol()
    for s in symbols:
        base.AddAtom(Chem.Atom(s))
    conf = Chem.Conformer(n)
    for k in range(n):
        conf.SetAtomPosition(k, Point3D(*map(float, xyz[k])))
    base.AddConformer(conf, assignId=True)
    why = first = None
    for source in (BONDS_RDKIT, BONDS_RDKIT_RETRY):
        mol = Chem.Mol(base)
        try:
            if source == BONDS_RDKIT:
                rdDetermineBonds.DetermineConnectivity(mol)
            else:
                rdDetermineBonds.DetermineConnectivity(mol, useVdw=True, covFactor=RETRY_COV_FACTOR)
            rdDetermineBonds.DetermineBondOrders(mol, charge=int(charge), embedChiral=False,
                                                 maxIterations=REVISITED_MAX_ITERATIONS)
        except Exception as e:  # noqa: BLE001 - RDKit raises ValueError / RuntimeError / its own
            why = why or f"{' '.join(str(e).split()) or type(e).__name__}"
            continue
        if _sanitize_smiles(Chem.Mol(mol))[0] is not None:
            return mol, source
        first = first or (mol, source)
    return first or (None, f"rdDetermineBonds: {why}")


def _bond_rows(mol):
    """RDKit bonds -> (i, j, order, aromatic) rows (aromatic bonds: order 1, flag 1)."""
    rows = []
    for b in mol.GetBonds():
        ar = b.GetIsAromatic() or b.GetBondType() == _init()[4]
        rows.append((b.GetBeginAtomIdx(), b.GetEndAtomIdx(), 1 if ar else int(b.GetBondTypeAsDouble()), int(ar)))
    return rows


def _score_determined(mol, source):
    """Score RDKit's bonded molecule: stability on the graph RDKit's sanitisation gives it
    (aromatic bonds perceived, the form of the reference's sanitised GEOM molecules; the bonds as
    determined where sanitisation fails), validity = sanitises and is one fragment."""
    from rdkit import Chem

    from .revisited import atom_verdicts, is_valid

    m = Chem.Mol(mol)
    full, _ = _sanitize_smiles(m)
    if full is None:
        m = mol
    ok, _, why = atom_verdicts(m)
    valid, reason = is_valid(m)
    nfrag = len(Chem.GetMolFrags(m))
    extra = (source, _bond_rows(m), [a.GetFormalCharge() for a in m.GetAtoms()])
    return valid, (full if valid else None), full, nfrag, reason or why, ok, extra


def _revisited_graph(mol, symbols, bonds, formal_charges):
    """The revisited protocol's fallback where RDKit finds no bonds from 3D: a ring bond whose
    length lies in the aromatic band becomes an aromatic bond of ``mol`` (in place, so RDKit
    sanitises that graph) and each atom's (aromatic bonds, other valence) must be in the
    revisited table for its element and formal charge.
    -> (per-atom stability, bond rows, why the first unstable atom is unstable or None)."""
    from .revisited import atom_tuples, mark_aromatic, ring_aromatic, stable_atoms, why_unstable

    rows = bonds.tolist() if hasattr(bonds, "tolist") else list(bonds)
    arom = ring_aromatic(mol, [r[3] for r in rows])
    mark_aromatic(mol, arom)
    rows = [(int(i), int(j), int(o), int(ar)) for (i, j, o, _), ar in zip(rows, arom)]
    ok = stable_atoms(symbols, formal_charges, rows)
    bad = next((k for k, o in enumerate(ok) if not o), None)
    why = None
    if bad is not None:
        q = 0 if formal_charges is None else int(formal_charges[bad])
        why = f"unstable atom {bad}: {why_unstable(symbols[bad], q, atom_tuples(len(symbols), rows)[bad])}"
    return ok, rows, why


def score_one(symbols, bonds, protocol="edm", formal_charges=None, xyz=None):
    """-> (valid, smiles, full_smiles, n_fragments, reason, revisited per-atom stability|None,
    revisited (bond source, bond rows, formal charges)|None).

    Under the revisited protocol with coordinates ``xyz`` the bonds come from RDKit
    (:func:`determine_bonds`); where it finds none, from ``bonds`` (EDM's distance bonds) and the
    aromatic length bands, with the source saying so."""
    from rdkit import Chem

    bt = _init()
    rev = extra = None
    fallback = BONDS_FALLBACK
    try:
        if protocol == "revisited" and xyz is not None:
            q = 0 if formal_charges is None else int(sum(int(c) for c in formal_charges))
            det, how = determine_bonds(symbols, xyz, q)
            if det is not None:
                return _score_determined(det, how)
            fallback = f"{BONDS_FALLBACK} ({how})"
        mol = Chem.RWMol()
        for k, s in enumerate(symbols):
            if formal_charges is not None and formal_charges[k]:
                a = Chem.Atom(s)
                a.SetFormalCharge(int(formal_charges[k]))
            else:
                a = _ATOMS.get(s)
                if a is None:
                    a = _ATOMS[s] = Chem.Atom(s)
            mol.AddAtom(a)  # RDKit copies the atom
        blist = bonds.tolist() if hasattr(bonds, "tolist") else list(bonds)
        add = mol.AddBond
        for b in blist:
            add(b[0], b[1], bt[b[2]])
        if protocol == "revisited":
            rev, rows, why = _revisited_graph(mol, symbols, bonds, formal_charges)
            q = [0] * len(symbols) if formal_charges is None else [int(c) for c in formal_charges]
            extra = (fallback, rows, q)
        full, err = _sanitize_smiles(mol)
        if full is None:
            return False, None, None, 0, f"RDKit sanitization failed: {err}", rev, extra
        nfrag = len(Chem.GetMolFrags(mol))
        if protocol == "revisited":
            if nfrag != 1:
                return (False, None, full, nfrag, f"disconnected: {nfrag} fragments (the revisited protocol needs one)",
                        rev, extra)
            return True, full, full, 1, why, rev, extra
        if nfrag <= 1:
            # The largest fragment is the molecule itself; re-sanitising the
            # copy gives the same SMILES (checked against EDM's code).
            return True, full, full, nfrag, None, rev, extra
        frags = Chem.GetMolFrags(mol, asMols=True)
        largest = max(frags, default=mol, key=lambda m: m.GetNumAtoms())
        smiles, err = _sanitize_smiles(largest)
        # EDM counts the molecule valid even if the fragment's SMILES fails.
        return True, smiles, full, nfrag, (None if smiles is not None else f"largest fragment: {err}"), rev, extra
    except Exception as e:  # never let one molecule crash the batch
        return False, None, None, 0, f"RDKit error: {type(e).__name__}: {e}", rev, extra


def score_range(lo, hi, data=None):
    """Score molecules lo..hi-1 of the packed job arrays."""
    d = data if data is not None else _SHARED
    decoder, types, toff, bonds, boff, protocol, charges, coords = d
    out = []
    for m in range(lo, hi):
        t = types[toff[m]:toff[m + 1]]
        syms = [decoder[x] for x in t]
        b = bonds[boff[m]:boff[m + 1]]
        fc = None if charges is None else charges[toff[m]:toff[m + 1]]
        xyz = None if coords is None else coords[toff[m]:toff[m + 1]]
        out.append(score_one(syms, b, protocol, fc, xyz))
    return out


def score_packed(data, n_jobs: int, min_parallel: int = 1500):
    """Score all packed molecules, in parallel processes when worthwhile."""
    n = len(data[2]) - 1
    if n == 0:
        return []
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    if n_jobs <= 1 or n < min_parallel or mp.current_process().daemon:
        # daemonic processes (e.g. inside another pool's worker) cannot fork workers
        return score_range(0, n, data)
    try:
        return _score_parallel(data, n, n_jobs, mp, ProcessPoolExecutor)
    except Exception as e:  # broken pool, fork refused, ...: score serially
        import warnings

        warnings.warn(f"stomax.evaluate: parallel RDKit scoring failed ({type(e).__name__}: {e}); "
                      "scoring in this process", RuntimeWarning)
        return score_range(0, n, data)


def _die_with_parent(parent_pid: int) -> None:
    """Worker initializer: a scoring worker must not outlive the process that started it, also
    when that one is SIGKILLed or OOM-killed (then no pool shutdown ever runs).  Linux: the
    kernel sends SIGKILL when the parent dies (``PR_SET_PDEATHSIG``); everywhere: a daemon thread
    exits the worker once its parent pid has changed (the worker was re-parented)."""
    import os
    import signal
    import threading

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except Exception:  # noqa: BLE001 - not Linux / no libc: the watchdog below still works
        pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)

    def watch():
        import time

        while True:
            time.sleep(WATCHDOG_SECONDS)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="stomax-parent-watchdog", daemon=True).start()


#: how often a worker checks that its parent is alive (the fallback to PR_SET_PDEATHSIG)
WATCHDOG_SECONDS = 1.0


def _score_parallel(data, n, n_jobs, mp, ProcessPoolExecutor):
    import os

    global _SHARED

    n_chunks = max(n_jobs * 4, 1)
    edges = np.linspace(0, n, n_chunks + 1).astype(int)
    ranges = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]
    methods = mp.get_all_start_methods()
    if "fork" in methods:
        # Workers inherit the job arrays copy-on-write: only ranges travel.
        _SHARED = data
        try:
            with ProcessPoolExecutor(max_workers=n_jobs, mp_context=mp.get_context("fork"),
                                     initializer=_die_with_parent, initargs=(os.getpid(),)) as ex:
                futs = [ex.submit(score_range, a, b) for a, b in ranges]
                results = [f.result() for f in futs]
        finally:
            _SHARED = None
    else:  # pragma: no cover - spawn platforms
        with ProcessPoolExecutor(max_workers=n_jobs, initializer=_die_with_parent,
                                 initargs=(os.getpid(),)) as ex:
            futs = [ex.submit(score_range, 0, b - a, _slice(data, a, b)) for a, b in ranges]
            results = [f.result() for f in futs]
    return [r for part in results for r in part]


def _slice(data, a, b):
    decoder, types, toff, bonds, boff, protocol, charges, coords = data
    t = types[toff[a]:toff[b]]
    bb = bonds[boff[a]:boff[b]]
    c = None if charges is None else charges[toff[a]:toff[b]]
    x = None if coords is None else coords[toff[a]:toff[b]]
    return decoder, t, toff[a:b + 1] - toff[a], bb, boff[a:b + 1] - boff[a], protocol, c, x
