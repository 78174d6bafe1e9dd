"""The shared evaluator: EDM's metrics, vectorised, molecule by molecule."""
from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import Any, Iterable, Sequence

import numpy as np

from ..errors import InputValueError
from . import tables
from . import _rdkit
from .bonds import BondModel, perceive_group, atom_stable, PAIR_BUDGET, single_torch_thread

PROTOCOLS = ("edm", "revisited")
DATASETS = ("qm9", "geom")
_DATASET_ALIASES = {"qm9": "qm9", "qm9_with_h": "qm9", "geom": "geom", "geom-drugs": "geom",
                    "geom_drugs": "geom", "drugs": "geom"}

# Aromatic bond lengths (pm) of the opt-in "revisited" protocol's named fallback (bond source
# "length-bands", counted per run) for a molecule RDKit's rdDetermineBonds finds no bonds for: a
# ring bond within +-AROMATIC_BAND pm of these counts as aromatic (typical values for benzene,
# pyridine/pyrrole, pyrazole, furan, thiophene rings).
AROMATIC_LENGTHS_PM = {("C", "C"): 139.5, ("C", "N"): 135.0, ("N", "N"): 134.0,
                       ("C", "O"): 136.5, ("C", "S"): 171.5, ("N", "O"): 139.0,
                       ("N", "S"): 165.0, ("B", "C"): 152.0, ("C", "P"): 175.0}
AROMATIC_BAND_PM = 5.0
#: coordinates beyond this (Angstrom) are no molecule's: scored as they are, with a warning
FAR_COORDINATE = 1e3


def _version() -> str:
    try:
        import stomax

        return getattr(stomax, "__version__", "unknown")
    except Exception:  # pragma: no cover
        return "unknown"


@dataclasses.dataclass
class MoleculeRecord:
    """Per-molecule outcome.  ``smiles`` is the SMILES EDM's validity uses
    (largest fragment under the EDM protocol, the whole molecule under
    "revisited"); ``full_smiles`` is the whole sanitised molecule (the form of
    EDM's training-set SMILES list)."""
    stable: bool
    n_stable_atoms: int
    n_atoms: int
    valid: bool
    smiles: str | None
    reason: str | None = None
    full_smiles: str | None = None
    n_fragments: int = 0
    #: revisited protocol only: where the bonds came from — "rdkit" (RDKit's rdDetermineBonds),
    #: "rdkit-radii" (the same, retried with covalent-radius connectivity) or "length-bands (why)"
    #: (the named fallback where RDKit found no bonds); None under the EDM protocol
    bond_source: str | None = None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if d["bond_source"] is None:  # EDM records: the fields they always had
            del d["bond_source"]
        return d


@dataclasses.dataclass
class Report:
    metrics: dict
    molecules: list
    dataset: str = "qm9"
    protocol: str = "edm"
    #: things the numbers do not show (e.g. coordinates far beyond molecular size), one line each
    warnings: list = dataclasses.field(default_factory=list)
    #: the evaluator's bonds, (E, 5) int rows (molecule, i, j, order, aromatic) with atom indices
    #: counted over each molecule's masked atoms, and per-atom stability (M, N) bool (same
    #: indexing); set by :func:`evaluate`, None on reports rebuilt from JSON
    bonds: Any = dataclasses.field(default=None, repr=False, compare=False)
    atom_stable: Any = dataclasses.field(default=None, repr=False, compare=False)
    #: revisited protocol: the formal charges (M, N) int the scored graphs carry (RDKit's
    #: assignment from 3D, or the input's on the fallback), same indexing; None otherwise
    formal_charges: Any = dataclasses.field(default=None, repr=False, compare=False)

    def to_dict(self, molecules: bool = False) -> dict:
        d = dict(self.metrics)
        if molecules:
            d["molecules"] = [m.to_dict() for m in self.molecules]
        return d

    def to_json(self, molecules: bool = False, **kw) -> str:
        return json.dumps(self.to_dict(molecules), **kw)

    @classmethod
    def from_dict(cls, d: dict) -> "Report":
        """Inverse of ``to_dict(molecules=True)`` (e.g. shards saved as JSON)."""
        if "molecules" not in d:
            raise InputValueError("this report was saved without per-molecule records; "
                             "save shards with to_json(molecules=True) to merge them")
        mols = [MoleculeRecord(**m) for m in d["molecules"]]
        metrics = {k: v for k, v in d.items() if k != "molecules"}
        return cls(metrics, mols, metrics.get("dataset", "qm9"), metrics.get("protocol", "edm"))

    @classmethod
    def from_json(cls, text: str) -> "Report":
        return cls.from_dict(json.loads(text))

    def table(self) -> str:
        m = self.metrics
        rows = [("atom stability", "atom_stability"), ("molecule stability", "mol_stability"),
                ("validity", "validity"), ("uniqueness", "uniqueness"),
                ("valid x unique", "valid_and_unique"), ("novelty", "novelty")]
        lines = [f"stomax eval  dataset={m['dataset']}  protocol={m['protocol']}  "
                 f"molecules={m['n_molecules']}  atoms={m['n_atoms']}"]
        for label, key in rows:
            if key in m and m[key] is not None:
                lines.append(f"  {label:<20s} {100 * m[key]:7.2f} %")
        reasons = {}
        for r in self.molecules:
            if not r.valid and r.reason:
                k = r.reason.split(":")[0]
                reasons[k] = reasons.get(k, 0) + 1
        if m.get("protocol") == "revisited" and "n_bonds_fallback" in m:
            lines.append(f"  bonds from 3D: {m['n_bonds_rdkit']} by RDKit rdDetermineBonds "
                         f"({m['n_bonds_rdkit_radii']} on the covalent-radius retry), "
                         f"{m['n_bonds_fallback']} by the length-band fallback")
        if reasons:
            lines.append("  invalid molecules by reason:")
            for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])[:8]:
                lines.append(f"    {v:6d}  {k}")
        return "\n".join(lines)

    def __repr__(self) -> str:  # keep it short: molecules can be 100k
        return f"Report({self.metrics!r}, molecules=<{len(self.molecules)}>)"


# --------------------------------------------------------------------------
# input handling

def _to_numpy(a):
    if a is None:
        return None
    try:
        import torch

        if isinstance(a, torch.Tensor):
            return a.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    return np.asarray(a)


def _norm_dataset(dataset: str) -> str:
    key = str(dataset).lower()
    if key not in _DATASET_ALIASES:
        raise InputValueError(f"unknown dataset {dataset!r}; choose one of {DATASETS}")
    return _DATASET_ALIASES[key]


def _norm_protocol(protocol: str) -> str:
    p = str(protocol).lower()
    if p not in PROTOCOLS:
        raise InputValueError(f"unknown protocol {protocol!r}; choose one of {PROTOCOLS}")
    return p


def coerce_inputs(positions, atom_types, node_mask, decoder):
    """-> positions (M,N,3) float32/64, types (M,N) int64, mask (M,N) bool."""
    P = _to_numpy(positions)
    T = _to_numpy(atom_types)
    if P is None or T is None:
        raise InputValueError("positions and atom_types are required")
    P = np.asarray(P)
    if P.dtype == object:
        raise InputValueError("positions must be a numeric array (pad variable-size molecules and pass node_mask)")
    if P.dtype.kind not in "fiu":
        raise InputValueError(f"positions must be real numbers (float), got dtype {P.dtype}"
                         + (" (complex: the imaginary part would be dropped)" if P.dtype.kind == "c" else ""))
    if P.ndim == 2:  # one molecule
        P = P[None]
        T = np.asarray(T)[None]
        if node_mask is not None:
            node_mask = _to_numpy(node_mask)[None]
    if P.ndim != 3 or P.shape[-1] != 3:
        raise InputValueError(f"positions must have shape (M, N, 3), got {P.shape}")
    if P.dtype != np.float32 and P.dtype != np.float64:
        P = P.astype(np.float32 if P.dtype == np.float16 else np.float64)
    M, N = P.shape[:2]
    T = np.asarray(T)
    if T.dtype.kind not in "fiub" or (T.dtype.kind == "b" and T.ndim != 3):
        raise InputValueError(f"atom_types must be integer indices into the atom decoder ({'/'.join(decoder)}) "
                         f"or a one-hot (M, N, K), got a {T.dtype} array of shape {T.shape}")
    if T.ndim == 3:  # one-hot (M, N, K): EDM takes the argmax
        if T.shape[:2] != (M, N):
            raise InputValueError(f"one_hot shape {T.shape} does not match positions {P.shape}")
        if T.shape[2] != len(decoder):
            raise InputValueError(f"one_hot has {T.shape[2]} classes but the atom decoder has {len(decoder)} ({', '.join(decoder)})")
        T = T.argmax(axis=2) if T.shape[2] else np.zeros((M, N), dtype=np.int64)
    if T.shape != (M, N):
        raise InputValueError(f"atom_types shape {T.shape} does not match positions {P.shape}")
    if not np.issubdtype(T.dtype, np.integer):
        Tf = T.astype(np.float64)
        if not np.all(np.isfinite(Tf) & (Tf == np.round(Tf))):
            raise InputValueError("atom_types must be integer indices into the atom decoder (or a one-hot array)")
        T = Tf.astype(np.int64)
    T = T.astype(np.int64)
    if node_mask is None:
        mask = np.ones((M, N), dtype=bool)
    else:
        mask = np.asarray(_to_numpy(node_mask))
        if mask.ndim == 3 and mask.shape[2] == 1:  # EDM's (M, N, 1)
            mask = mask[..., 0]
        if mask.shape != (M, N):
            raise InputValueError(f"node_mask shape {mask.shape} does not match positions {P.shape}")
        if mask.dtype != bool:
            if mask.dtype.kind not in "fiu" or not np.isin(mask, (0, 1)).all():
                raise InputValueError(f"node_mask must be bool (or 0/1), got a {mask.dtype} array with other values")
        mask = mask.astype(bool)
    return P, T, mask


def _compact(P, T, mask, extra=None):
    """Move masked atoms to the front of each row, keeping their order."""
    order = np.argsort(~mask, axis=1, kind="stable")
    Pc = np.take_along_axis(P, order[..., None], axis=1)
    Tc = np.take_along_axis(T, order, axis=1)
    Ec = None if extra is None else np.take_along_axis(extra, order, axis=1)
    return Pc, Tc, Ec


# --------------------------------------------------------------------------
# reference SMILES for novelty

class _ListOfStringsUnpickler:
    """Unpickles plain data only (lists, tuples, sets, dicts, strings, numbers): any pickle
    that names a class or function — the way a pickle runs code — is refused."""

    @staticmethod
    def load(fh):
        import pickle

        class Restricted(pickle.Unpickler):
            def find_class(self, module, name):
                if (module, name) in (("builtins", "set"), ("builtins", "frozenset"), ("__builtin__", "set")):
                    return set if name == "set" else frozenset
                raise pickle.UnpicklingError(f"it refers to {module}.{name}; only a plain list of "
                                             "SMILES strings is read")

        return Restricted(fh).load()


def _reference_file(p: pathlib.Path) -> list:
    from ..errors import InputFileError

    what = f"--reference {p}"
    try:
        if p.suffix in (".pickle", ".pkl"):
            with open(p, "rb") as f:
                obj = _ListOfStringsUnpickler.load(f)
        elif p.suffix == ".json":
            obj = json.loads(p.read_text())
        else:
            obj = [ln.split()[0] for ln in p.read_text().splitlines() if ln.strip()]
    except OSError as e:
        raise InputFileError(f"{what}: cannot read it ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise InputFileError(f"{what}: not a text file of SMILES (one per line); use .pickle or "
                             ".json for those formats") from None
    except Exception as e:  # noqa: BLE001 - unpickling / JSON errors of every kind
        kind = "pickle" if p.suffix in (".pickle", ".pkl") else "JSON"
        raise InputFileError(f"{what}: not a {kind} list of SMILES strings ({type(e).__name__}: {e})") from None
    if isinstance(obj, (set, frozenset, tuple)):
        obj = list(obj)
    if not isinstance(obj, list) or not all(isinstance(x, str) for x in obj):
        bad = f"a {type(obj).__name__}" if not isinstance(obj, list) else \
            f"a list with a {type(next(x for x in obj if not isinstance(x, str))).__name__} entry"
        raise InputFileError(f"{what}: expected a list of SMILES strings, found {bad}")
    if not obj:
        raise InputFileError(f"{what}: holds no SMILES; novelty against nothing would be 100 %")
    return obj


def load_reference(reference) -> set | None:
    """Novelty reference: None, a collection of SMILES, or a file: ``.txt`` (one SMILES per line,
    first field), ``.json`` list, or ``.pickle`` list such as EDM's ``qm9_smiles.pickle`` (read
    with a restricted unpickler: plain data only).  The QM9 training SMILES are the caller's to
    fetch (``stomax.data.qm9.train_smiles()``): the evaluator does not reach into the data."""
    if reference is None:
        return None
    if isinstance(reference, (set, frozenset)):
        return set(reference)
    if isinstance(reference, (str, os.PathLike)):
        s = str(reference)
        p = pathlib.Path(s)
        from ..errors import InputFileError, MissingInputError

        if not p.exists():
            raise MissingInputError(f"--reference {s}: no such file (give 'qm9' or a SMILES file)")
        if not p.is_file():
            raise InputFileError(f"--reference {s}: not a regular file; name a .txt, .json or .pickle file")
        return set(_reference_file(p))
    return set(reference)


# --------------------------------------------------------------------------
# metrics

def compute_metrics(records: Sequence[MoleculeRecord], *, dataset: str, protocol: str,
                    reference: set | None = None) -> dict:
    M = len(records)
    n_atoms = int(sum(r.n_atoms for r in records))
    n_stable_atoms = int(sum(r.n_stable_atoms for r in records))
    n_stable = int(sum(bool(r.stable) for r in records))
    valid = [r.smiles for r in records if r.valid]
    n_valid = len(valid)
    unique = set(valid)
    m = {
        "atom_stability": n_stable_atoms / n_atoms if n_atoms else 0.0,
        "mol_stability": n_stable / M if M else 0.0,
        "validity": n_valid / M if M else 0.0,
        "uniqueness": len(unique) / n_valid if n_valid else 0.0,
    }
    m["valid_and_unique"] = m["validity"] * m["uniqueness"]
    if reference is not None:
        m["novelty"] = (sum(1 for s in unique if s not in reference) / len(unique)) if unique else 0.0
    if protocol == "revisited":  # where the bonds came from; the fallback is never silent
        from ._rdkit import BONDS_FALLBACK, BONDS_RDKIT, BONDS_RDKIT_RETRY

        src = [r.bond_source or "" for r in records]
        m["n_bonds_rdkit"] = sum(s in (BONDS_RDKIT, BONDS_RDKIT_RETRY) for s in src)
        m["n_bonds_rdkit_radii"] = sum(s == BONDS_RDKIT_RETRY for s in src)
        m["n_bonds_fallback"] = sum(s.startswith(BONDS_FALLBACK) for s in src)
    m.update({
        "n_molecules": M, "n_atoms": n_atoms, "n_stable_molecules": n_stable,
        "n_stable_atoms": n_stable_atoms, "n_valid": n_valid, "n_unique": len(unique),
        "dataset": dataset, "protocol": protocol, "stomax_version": _version(),
    })
    return m


def merge_reports(reports: Iterable[Report], reference_smiles=None) -> Report:
    """Merge shards: metrics are recomputed on the union of molecules, so
    uniqueness (and novelty) are over the merged set, never per shard."""
    reports = list(reports)
    if not reports:
        raise InputValueError("merge_reports needs at least one report")
    ds = {r.dataset for r in reports}
    pr = {r.protocol for r in reports}
    if len(ds) != 1 or len(pr) != 1:
        raise InputValueError(f"cannot merge reports of different datasets/protocols: {ds} {pr}")
    mols = [m for r in reports for m in r.molecules]
    ref = load_reference(reference_smiles)
    rep = Report({}, mols, ds.pop(), pr.pop(), [w for r in reports for w in r.warnings])
    if all(r.bonds is not None and r.atom_stable is not None for r in reports):
        offsets = np.cumsum([0] + [len(r.molecules) for r in reports])
        rep.bonds = np.concatenate([r.bonds + np.array([o, 0, 0, 0, 0]) for r, o in zip(reports, offsets)])
        width = max(r.atom_stable.shape[1] for r in reports)
        rep.atom_stable = np.concatenate([np.pad(r.atom_stable, [(0, 0), (0, width - r.atom_stable.shape[1])])
                                          for r in reports])
        if all(r.formal_charges is not None for r in reports):
            rep.formal_charges = np.concatenate([np.pad(r.formal_charges, [(0, 0), (0, width - r.formal_charges.shape[1])])
                                                 for r in reports])
    rep.metrics = compute_metrics(mols, dataset=rep.dataset, protocol=rep.protocol, reference=ref)
    return rep


# --------------------------------------------------------------------------
# the evaluator

def _default_jobs() -> int:
    try:
        n = len(os.sched_getaffinity(0))
    except Exception:  # pragma: no cover
        n = os.cpu_count() or 1
    return max(1, min(n, 8))


def _aromatic_band(decoder, dtype):
    K = len(decoder)
    lo = np.full((K + 1, K + 1), np.inf)
    hi = np.full((K + 1, K + 1), -np.inf)
    for (a, b), v in AROMATIC_LENGTHS_PM.items():
        if a in decoder and b in decoder:
            i, j = decoder.index(a), decoder.index(b)
            for x, y in ((i, j), (j, i)):
                lo[x, y], hi[x, y] = v - AROMATIC_BAND_PM, v + AROMATIC_BAND_PM
    return lo.astype(dtype), hi.astype(dtype)


def _perceive_all(Pc, Tk, nat, model, single_graph, protocol, n_stable, bond_parts, arom_lo, arom_hi,
                  atom_ok=None):
    """Bond perception for all molecules, grouped by atom count (EDM's torch
    distance path depends on the atom count, so a group holds one size)."""
    for n in np.unique(nat):
        n = int(n)
        if n == 0:
            continue
        rows = np.nonzero(nat == n)[0]
        step = max(1, PAIR_BUDGET // (n * n))
        for s in range(0, len(rows), step):
            r = rows[s:s + step]
            Pg = np.ascontiguousarray(Pc[r, :n])
            Tg = Tk[r, :n]
            valence, og, dg = perceive_group(Pg, Tg, model, single_graph)
            ok = atom_stable(valence, Tg, model)
            n_stable[r] = ok.sum(axis=1)
            if atom_ok is not None:
                atom_ok[r, :n] = ok
            b, i, j = np.nonzero(og)
            o = og[b, i, j]
            if protocol == "revisited":
                d = dg[b, i, j]
                ti, tj = Tg[b, i], Tg[b, j]
                ar = (d >= arom_lo[ti, tj]) & (d <= arom_hi[ti, tj])
            else:
                ar = np.zeros(len(b), dtype=bool)
            bond_parts.append(np.stack([r[b], i, j, o, ar], axis=1).astype(np.int64))


def evaluate(positions, atom_types, node_mask=None, *, dataset: str = "qm9", protocol: str = "edm",
             reference_smiles=None, n_jobs: int | None = None, formal_charges=None) -> Report:
    """Score molecules with EDM's definitions (or the opt-in "revisited" protocol).

    positions: (M, N, 3) Angstrom; atom_types: (M, N) indices into the
    dataset's atom decoder (QM9: H,C,N,O,F; GEOM: EDM's 16 elements) or a
    one-hot (M, N, K); node_mask: (M, N) or (M, N, 1) bool (None = all atoms).
    numpy arrays or torch tensors.  formal_charges (M, N) int is used by the
    "revisited" protocol only: their sum is the molecule's total charge given to RDKit's
    bond perception (which places the charges itself), and they are the atoms' charges on the
    length-band fallback.
    """
    dataset = _norm_dataset(dataset)
    protocol = _norm_protocol(protocol)
    decoder = tables.DECODERS[dataset]
    K = len(decoder)
    P, T, mask = coerce_inputs(positions, atom_types, node_mask, decoder)
    FC = None
    if formal_charges is not None:
        FC = np.asarray(_to_numpy(formal_charges))
        if FC.ndim == 2 and P.shape[0] == 1 and FC.shape[0] != 1 and FC.shape[0] == P.shape[1]:
            FC = FC.reshape(1, -1)
        if FC.shape != T.shape:
            raise InputValueError(f"formal_charges shape {FC.shape} does not match atom_types {T.shape}")
        FC = FC.astype(np.int64)
    ref = load_reference(reference_smiles)
    n_jobs = _default_jobs() if n_jobs is None else max(1, int(n_jobs))

    M, N = T.shape
    Pc, Tc, FCc = _compact(P, T, mask, FC)
    nat = mask.sum(axis=1).astype(np.int64)
    slot = np.arange(N)[None, :] < nat[:, None]
    known = (Tc >= 0) & (Tc < K)
    Tk = np.where(known, Tc, K)
    with np.errstate(all="ignore"):
        finite_atom = np.isfinite(Pc).all(axis=2)
    nonfinite = (~finite_atom & slot).any(axis=1)
    with np.errstate(all="ignore"):
        extent = np.where(slot & finite_atom, np.abs(Pc).max(axis=2, initial=0.0), 0.0).max(axis=1, initial=0.0)
    notes = []
    far = extent > FAR_COORDINATE
    if far.any():
        notes.append(f"{int(far.sum())} of {M} molecules have coordinates beyond {FAR_COORDINATE:g} A "
                     f"(largest |x| {float(extent.max()):.3g} A): scored as EDM's protocol does — atoms that far "
                     "apart have no bonds, and validity counts the largest fragment, so such molecules can "
                     "count as valid; check the sampler's output and its units")
    unknown = (~known & slot).any(axis=1)

    model = BondModel(decoder, Pc.dtype)
    single_graph = dataset == "geom" and protocol == "edm"
    if protocol == "revisited":
        arom_lo, arom_hi = _aromatic_band(decoder, Pc.dtype)

    n_stable = np.zeros(M, dtype=np.int64)
    atom_ok = np.zeros((M, N), dtype=bool)
    bond_parts = []  # (mol, i, j, order, aromatic)
    with single_torch_thread():
        _perceive_all(Pc, Tk, nat, model, single_graph, protocol, n_stable, bond_parts,
                      arom_lo if protocol == "revisited" else None, arom_hi if protocol == "revisited" else None,
                      atom_ok)

    # RDKit jobs: every molecule with atoms, finite coordinates, known elements.
    todo = np.nonzero((nat > 0) & ~nonfinite & ~unknown)[0]
    if bond_parts:
        allb = np.concatenate(bond_parts)
        allb = allb[np.argsort(allb[:, 0], kind="stable")]
    else:
        allb = np.zeros((0, 5), dtype=np.int64)
    is_todo = np.zeros(M, dtype=bool)
    is_todo[todo] = True
    allb = allb[is_todo[allb[:, 0]]]
    counts = np.bincount(allb[:, 0], minlength=M)[todo]
    boff = np.concatenate([[0], np.cumsum(counts)])
    toff = np.concatenate([[0], np.cumsum(nat[todo])])
    types_flat = Tk[todo][slot[todo]]
    fc_flat = None if FCc is None else FCc[todo][slot[todo]]
    # the revisited protocol perceives bonds from the coordinates with RDKit (in the workers)
    xyz_flat = Pc[todo][slot[todo]].astype(np.float64) if protocol == "revisited" else None
    packed = (decoder, types_flat, toff, allb[:, 1:], boff, protocol, fc_flat, xyz_flat)
    results = _rdkit.score_packed(packed, n_jobs)

    records = []
    res_iter = iter(results)
    nat_l, todo_l, nst_l = nat.tolist(), is_todo.tolist(), n_stable.tolist()
    Rec = MoleculeRecord
    revisited = protocol == "revisited"
    rev_bonds, rev_charges = [], None
    if revisited:  # the input's charges, replaced by RDKit's where it bonds the molecule
        rev_charges = np.zeros((M, N), dtype=np.int64) if FCc is None else FCc.copy()
    for m in range(M):
        n = nat_l[m]
        if todo_l[m]:
            valid, smi, full, nfrag, reason, rev_stable, extra = next(res_iter)
            if rev_stable is None:
                ns = nst_l[m]
            else:  # the revisited rule's per-atom flags, from the RDKit workers
                ns = int(sum(rev_stable))
                atom_ok[m, :n] = rev_stable
            source = None
            if revisited:
                if rev_stable is None:  # RDKit failed on it: no atom counts as stable
                    ns = 0
                    atom_ok[m, :n] = False
                if extra is not None:  # the graph that was scored: bonds and formal charges
                    source, rows, q = extra
                    rev_bonds.extend((m, i, j, o, a) for i, j, o, a in rows)
                    rev_charges[m, :n] = q
            records.append(Rec(ns == n, ns, n, bool(valid), smi, reason, full, nfrag, source))
            continue
        if revisited:  # not scored: the revisited table counts none of its atoms as stable
            nst_l[m] = 0
            atom_ok[m, :n] = False
        if n == 0:
            reason = "no atoms"
        elif nonfinite[m]:
            bad = np.nonzero(~finite_atom[m, :n])[0]
            reason = f"non-finite coordinates (atom {int(bad[0])}{' and others' if len(bad) > 1 else ''})"
        else:
            bad = np.nonzero(~known[m, :n])[0]
            reason = (f"unknown element: type index {int(Tc[m, bad[0]])} at atom {int(bad[0])} "
                      f"(decoder {'/'.join(decoder)})")
            if revisited:
                reason += ("; the revisited protocol cannot bond or score an element the decoder lacks "
                           "(none of its atoms counts as stable)")
        records.append(Rec(False, nst_l[m], n, False, None, reason, None, 0))

    if revisited:
        allb = np.array(rev_bonds, dtype=np.int64).reshape(-1, 5)
    metrics = compute_metrics(records, dataset=dataset, protocol=protocol, reference=ref)
    if notes:
        import warnings

        from ..errors import StomaxWarning

        for note in notes:
            warnings.warn(f"stomax.evaluate: {note}", StomaxWarning, stacklevel=2)
    return Report(metrics, records, dataset, protocol, notes, bonds=allb, atom_stable=atom_ok,
                  formal_charges=rev_charges)


def evaluate_edm(molecules: dict | None = None, *, one_hot=None, x=None, node_mask=None, charges=None,
                 dataset: str = "qm9", **kw) -> Report:
    """Score an upstream sampler's output: EDM's ``one_hot`` (M,N,K), ``x``
    (M,N,3), ``node_mask`` (M,N,1) (and ``charges``, which EDM's metrics do
    not use), as tensors or as the dict EDM's ``analyze_stability_for_molecules``
    takes."""
    if molecules is not None:
        one_hot = molecules.get("one_hot", one_hot)
        x = molecules.get("x", x)
        node_mask = molecules.get("node_mask", node_mask)
    if isinstance(one_hot, (list, tuple)):  # EDM's eval loop collects lists of batches
        import torch

        one_hot, x, node_mask = (torch.cat(list(v), 0) for v in (one_hot, x, node_mask))
    return evaluate(x, one_hot, node_mask, dataset=dataset, **kw)
