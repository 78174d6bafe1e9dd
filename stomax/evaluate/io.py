"""Molecule files: the molecule arrays ``.npz`` of SPEC 3, XYZ and SDF.

``read_molecules(path, dataset=...)`` returns a dict of padded arrays
(``positions`` (M,N,3), ``atom_types`` (M,N) indices into the dataset's atom
decoder, -1 for an element the decoder lacks, ``node_mask`` (M,N) bool,
optionally ``charges`` / ``formal_charges``) plus ``errors``: {molecule index:
reason} for entries that could not be parsed (they are scored as invalid).
"""
from __future__ import annotations

import os
import pathlib
import zipfile

import numpy as np

from . import tables
from .core import evaluate, _norm_dataset, _to_numpy, coerce_inputs

_Z_TO_SYMBOL = {z: s for s, z in tables.ATOMIC_NUMBER.items() if s.isalpha()}


class MoleculeFileError(ValueError):
    """A molecule file that cannot be read at all."""


def _symbol_index(sym: str, decoder) -> int:
    s = sym.strip()
    if s.isdigit():
        s = _Z_TO_SYMBOL.get(int(s), s)
    s = s[:1].upper() + s[1:].lower()
    try:
        return decoder.index(s)
    except ValueError:
        return -1


def _pad(mols, dtype=np.float64):
    M = len(mols)
    N = max([len(m[0]) for m in mols], default=0)
    P = np.zeros((M, N, 3), dtype=dtype)
    T = np.zeros((M, N), dtype=np.int64)
    Q = np.zeros((M, N), dtype=np.int64)
    mask = np.zeros((M, N), dtype=bool)
    for k, (t, p, q) in enumerate(mols):
        n = len(t)
        if n:
            P[k, :n] = p
            T[k, :n] = t
            Q[k, :n] = q
            mask[k, :n] = True
    return P, T, Q, mask


def _read_xyz(path, decoder):
    text = pathlib.Path(path).read_text(errors="replace")
    lines = text.splitlines()
    mols, errors = [], {}
    k = 0
    L = len(lines)
    while k < L:
        if not lines[k].strip():
            k += 1
            continue
        head = lines[k].split()
        try:
            n = int(head[0])
            if n < 0 or len(head) != 1:
                raise ValueError
        except ValueError:
            if not mols and not errors:
                raise MoleculeFileError(f"{path}: line {k + 1}: expected an atom count, got {lines[k][:40]!r} (not an XYZ file?)")
            errors[len(mols)] = f"parse error: line {k + 1}: expected an atom count, got {lines[k][:40]!r}; rest of file skipped"
            mols.append(([], np.zeros((0, 3)), []))
            break
        block = lines[k + 2:k + 2 + n]
        idx = len(mols)
        if len(block) < n or k + 1 >= L:
            errors[idx] = f"parse error: truncated XYZ block at line {k + 1} ({len(block)} of {n} atom lines)"
            mols.append(([], np.zeros((0, 3)), []))
            break
        t, p, bad = [], [], None
        for off, ln in enumerate(block):
            f = ln.split()
            try:
                if len(f) < 4:
                    raise ValueError("fewer than 4 fields")
                xyz = [float(v.replace("*^", "e")) for v in f[1:4]]
            except ValueError as e:
                bad = f"parse error: line {k + 3 + off}: {e}: {ln[:60]!r}"
                break
            t.append(_symbol_index(f[0], decoder))
            p.append(xyz)
        if bad:
            errors[idx] = bad
            mols.append(([], np.zeros((0, 3)), []))
        else:
            mols.append((t, np.asarray(p, dtype=np.float64).reshape(-1, 3), [0] * len(t)))
        k += 2 + n
    return mols, errors


def _read_sdf(path, decoder):
    from rdkit import Chem, RDLogger

    RDLogger.DisableLog("rdApp.*")
    mols, errors = [], {}
    raw = pathlib.Path(path).read_bytes()
    if not raw.strip():
        return mols, errors
    blocks = raw.decode(errors="replace").split("$$$$")
    if not blocks[-1].strip():
        blocks = blocks[:-1]
    for idx, blk in enumerate(blocks):
        if idx > 0:  # drop the line break that ended the previous "$$$$" line
            blk = blk[2:] if blk.startswith("\r\n") else blk[1:] if blk.startswith("\n") else blk
        m = None
        try:
            m = Chem.MolFromMolBlock(blk, sanitize=False, removeHs=False, strictParsing=True)
        except Exception:
            m = None
        if m is None or m.GetNumConformers() == 0 and m.GetNumAtoms() > 0:
            errors[idx] = "parse error: unreadable SDF record" + (" (truncated file?)" if idx == len(blocks) - 1 else "")
            mols.append(([], np.zeros((0, 3)), []))
            continue
        n = m.GetNumAtoms()
        pos = m.GetConformer().GetPositions() if n else np.zeros((0, 3))
        t = [_symbol_index(a.GetSymbol(), decoder) for a in m.GetAtoms()]
        q = [a.GetFormalCharge() for a in m.GetAtoms()]
        mols.append((t, np.asarray(pos, dtype=np.float64).reshape(-1, 3), q))
    return mols, errors


def _read_npz(path):
    try:
        f = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise MoleculeFileError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from None
    with f:
        keys = set(f.files)
        try:
            pos_key = "positions" if "positions" in keys else ("x" if "x" in keys else None)
            if pos_key is None:
                raise MoleculeFileError(f"{path}: no 'positions' array (found: {sorted(keys)})")
            out = {"positions": f[pos_key]}
            if "atom_types" in keys:
                out["atom_types"] = f["atom_types"]
            elif "one_hot" in keys:
                out["atom_types"] = f["one_hot"]
            else:
                raise MoleculeFileError(f"{path}: needs 'atom_types' (M,N) or 'one_hot' (M,N,K) (found: {sorted(keys)})")
            if "node_mask" in keys:
                out["node_mask"] = f["node_mask"]
            for k in ("charges", "formal_charges"):
                if k in keys:
                    out[k] = f[k]
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
            if isinstance(e, MoleculeFileError):
                raise
            raise MoleculeFileError(f"{path}: corrupt .npz member ({type(e).__name__}: {e})") from None
    return out


def file_format(path) -> str:
    s = str(path).lower()
    for suf, fmt in ((".npz", "npz"), (".xyz", "xyz"), (".sdf", "sdf"), (".sd", "sdf"), (".mol", "sdf")):
        if s.endswith(suf):
            return fmt
    raise MoleculeFileError(f"{path}: unknown molecule file type (expected .npz, .xyz or .sdf)")


def read_molecules(path, dataset: str = "qm9") -> dict:
    """Read a molecule file into padded arrays (see the module docstring)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"molecule file not found: {path}")
    fmt = file_format(path)
    decoder = tables.DECODERS[_norm_dataset(dataset)]
    if fmt == "npz":
        d = _read_npz(path)
        d["errors"] = {}
        return d
    mols, errors = (_read_xyz if fmt == "xyz" else _read_sdf)(path, decoder)
    P, T, Q, mask = _pad(mols)
    out = {"positions": P, "atom_types": T, "node_mask": mask, "errors": errors}
    if fmt == "sdf":
        out["formal_charges"] = Q
    return out


def write_npz(path, positions, atom_types, node_mask, charges=None) -> None:
    """Write the molecule arrays file of SPEC 3 (validated first).

    atom_types may be (M,N) indices or an (M,N,K) one-hot (stored as
    ``one_hot``)."""
    P = np.asarray(_to_numpy(positions))
    A = np.asarray(_to_numpy(atom_types))
    mask = np.asarray(_to_numpy(node_mask))
    if mask.ndim == 3 and mask.shape[-1] == 1:
        mask = mask[..., 0]
    if P.ndim != 3 or P.shape[-1] != 3:
        raise ValueError(f"positions must be (M, N, 3), got {P.shape}")
    if mask.shape != P.shape[:2]:
        raise ValueError(f"node_mask shape {mask.shape} does not match positions {P.shape}")
    out = {"positions": P.astype(np.float32 if P.dtype == np.float32 else np.float64),
           "node_mask": mask.astype(bool)}
    if A.ndim == 3:
        if A.shape[:2] != P.shape[:2]:
            raise ValueError(f"one_hot shape {A.shape} does not match positions {P.shape}")
        out["one_hot"] = A
    else:
        if A.shape != P.shape[:2]:
            raise ValueError(f"atom_types shape {A.shape} does not match positions {P.shape}")
        out["atom_types"] = A.astype(np.int64)
    if charges is not None:
        C = np.asarray(_to_numpy(charges))
        if C.ndim == 3 and C.shape[-1] == 1:
            C = C[..., 0]
        if C.shape != P.shape[:2]:
            raise ValueError(f"charges shape {C.shape} does not match positions {P.shape}")
        out["charges"] = C
    path = os.fspath(path)
    if not path.endswith(".npz"):
        path += ".npz"
    np.savez_compressed(path, **out)


def write_xyz(path, positions, atom_types, node_mask=None, dataset: str = "qm9") -> None:
    """Concatenated XYZ blocks (element symbols from the dataset decoder)."""
    decoder = tables.DECODERS[_norm_dataset(dataset)]
    P, T, mask = coerce_inputs(positions, atom_types, node_mask, decoder)
    with open(path, "w") as f:
        for m in range(len(P)):
            idx = np.nonzero(mask[m])[0]
            f.write(f"{len(idx)}\nmolecule {m}\n")
            for i in idx:
                x, y, z = P[m, i]
                f.write(f"{decoder[T[m, i]]} {x:.8f} {y:.8f} {z:.8f}\n")


def write_sdf(path, positions, atom_types, node_mask=None, dataset: str = "qm9") -> None:
    """SDF without bonds (the evaluator perceives bonds from distances)."""
    from rdkit import Chem
    from rdkit.Geometry import Point3D

    decoder = tables.DECODERS[_norm_dataset(dataset)]
    P, T, mask = coerce_inputs(positions, atom_types, node_mask, decoder)
    w = Chem.SDWriter(os.fspath(path))
    try:
        for m in range(len(P)):
            idx = np.nonzero(mask[m])[0]
            mol = Chem.RWMol()
            for i in idx:
                mol.AddAtom(Chem.Atom(decoder[T[m, i]]))
            conf = Chem.Conformer(len(idx))
            for k, i in enumerate(idx):
                conf.SetAtomPosition(k, Point3D(*map(float, P[m, i])))
            mol.AddConformer(conf, assignId=True)
            w.write(mol)
    finally:
        w.close()


def concat_arrays(parts) -> dict:
    """Concatenate molecule arrays of different padded widths N (pads with masked zeros);
    ``charges`` / ``formal_charges`` are kept when every part has them."""
    parts = list(parts)
    if not parts:
        return {"positions": np.zeros((0, 1, 3), np.float32), "atom_types": np.zeros((0, 1), np.int64),
                "node_mask": np.zeros((0, 1), bool)}
    N = max(p["positions"].shape[1] for p in parts)
    out = {}
    for key, fill in (("positions", 0.0), ("atom_types", 0), ("node_mask", False), ("charges", 0),
                      ("formal_charges", 0)):
        if not all(p.get(key) is not None for p in parts):
            continue
        arrs = []
        for p in parts:
            a = np.asarray(p[key])
            pad = [(0, 0), (0, N - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
            arrs.append(np.pad(a, pad, constant_values=fill) if N != a.shape[1] else a)
        out[key] = np.concatenate(arrs, axis=0)
    return out


def evaluate_file(path, dataset: str = "qm9", protocol: str = "edm", reference_smiles=None,
                  n_jobs: int | None = None, return_arrays: bool = False):
    """Read a molecule file and score it; unreadable entries count as invalid.
    ``return_arrays=True`` -> (report, the arrays read), e.g. to export the molecules."""
    d = read_molecules(path, dataset=dataset)
    fc = d.get("formal_charges")
    try:
        rep = evaluate(d["positions"], d["atom_types"], d.get("node_mask"), dataset=dataset,
                       protocol=protocol, reference_smiles=reference_smiles, n_jobs=n_jobs,
                       formal_charges=fc if protocol == "revisited" else None)
    except ValueError as e:
        raise MoleculeFileError(f"{path}: {e}") from None
    for idx, reason in d["errors"].items():
        if idx < len(rep.molecules):
            rep.molecules[idx].reason = reason
    return (rep, d) if return_arrays else rep
