"""Molecule files: the molecule arrays ``.npz`` (README, "Evaluating molecules"), XYZ and SDF.

``read_molecules(path, dataset=...)`` returns a dict of padded arrays
(``positions`` (M,N,3), ``atom_types`` (M,N) indices into the dataset's atom
decoder, -1 for an element the decoder lacks, ``node_mask`` (M,N) bool,
optionally ``charges`` / ``formal_charges``).  A file that cannot be read exactly as it is
(malformed XYZ block or SDF record, no molecules, no ``node_mask``, a corrupt array, not a
regular file) raises :class:`MoleculeFileError` naming the file and the line, record or array:
nothing is guessed, so no molecule is silently dropped, shifted or invented.
"""
from __future__ import annotations

import os
import pathlib
import stat
import zlib

import numpy as np

from .._io import NPZ_READ_ERRORS as _NPZ_READ_ERRORS
from ..errors import InputFileError, InputValueError, MissingInputError
from . import tables
from .core import evaluate, _norm_dataset, _to_numpy, coerce_inputs

_Z_TO_SYMBOL = {z: s for s, z in tables.ATOMIC_NUMBER.items() if s.isalpha()}


class MoleculeFileError(InputFileError):
    """A molecule file that cannot be read as it is (malformed, empty, not a regular file...)."""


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


def _xyz_atom(ln: str):
    f = ln.split()
    if len(f) < 4:
        raise ValueError("fewer than 4 fields")
    return f[0], [float(v.replace("*^", "e")) for v in f[1:4]]


def _read_xyz(path, decoder):
    """Concatenated XYZ blocks, read strictly: the format is positional, so one wrong atom
    count would shift every later molecule; any structural fault refuses the file, naming the
    line (coordinates that parse, including nan/inf, are scored as they are)."""
    text = pathlib.Path(path).read_text(errors="replace")
    if "\x00" in text:
        raise MoleculeFileError(f"{path}: binary data (NUL bytes): not an XYZ file")
    lines = text.splitlines()
    mols = []
    k, L = 0, len(lines)
    prev = None  # (line number, count) of the previous block's header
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
            if prev is None:
                raise MoleculeFileError(f"{path}: line {k + 1}: expected an atom count, got "
                                        f"{lines[k][:40]!r} (not an XYZ file?)") from None
            raise MoleculeFileError(
                f"{path}: line {k + 1}: expected the atom count of molecule {len(mols) + 1}, got "
                f"{lines[k][:40]!r}: molecule {len(mols)} (line {prev[0]}) has more atom lines than "
                f"its count {prev[1]}; fix the count") from None
        idx = len(mols)
        block = lines[k + 2:k + 2 + n]
        if k + 1 >= L or len(block) < n:
            raise MoleculeFileError(
                f"{path}: line {k + 1}: molecule {idx + 1} announces {n} atoms but the file ends "
                f"after {len(block)} atom line(s) (truncated file?); remove the incomplete last block")
        t, p = [], []
        for off, ln in enumerate(block):
            try:
                sym, xyz = _xyz_atom(ln)
            except ValueError as e:
                hint = (f": molecule {idx + 1} has fewer atom lines than its count {n} (line {k + 1}); "
                        "fix the count") if ln.strip().isdigit() or not ln.strip() else ""
                raise MoleculeFileError(f"{path}: line {k + 3 + off}: expected atom {off + 1} of {n} "
                                        f"as 'SYMBOL X Y Z', got {ln[:60]!r} ({e}){hint}") from None
            t.append(_symbol_index(sym, decoder))
            p.append(xyz)
        mols.append((t, np.asarray(p, dtype=np.float64).reshape(-1, 3), [0] * len(t)))
        prev = (k + 1, n)
        k += 2 + n
    return mols


def _read_sdf(path, decoder):
    """SDF / MOL records, read strictly: an unreadable record refuses the file, naming it."""
    from rdkit import Chem, RDLogger

    RDLogger.DisableLog("rdApp.*")
    mols = []
    text = pathlib.Path(path).read_bytes().decode(errors="replace")
    if "\x00" in text:
        raise MoleculeFileError(f"{path}: binary data (NUL bytes): not an SDF file")
    blocks = text.split("$$$$")
    if not blocks[-1].strip():
        blocks = blocks[:-1]
    line = 1
    for idx, blk in enumerate(blocks):
        start = line
        line += blk.count("\n")
        if idx > 0:  # drop the line break that ended the previous "$$$$" line
            blk = blk[2:] if blk.startswith("\r\n") else blk[1:] if blk.startswith("\n") else blk
            start += 1
        try:
            m = Chem.MolFromMolBlock(blk, sanitize=False, removeHs=False, strictParsing=True)
        except Exception:  # noqa: BLE001 - RDKit raises assorted errors on garbage
            m = None
        if m is None or (m.GetNumConformers() == 0 and m.GetNumAtoms() > 0):
            last = idx == len(blocks) - 1
            what = ("not an SDF file?" if idx == 0 and last else
                    "truncated file? remove the incomplete last record" if last else "fix or remove it")
            raise MoleculeFileError(f"{path}: record {idx + 1} (line {start}): not a readable "
                                    f"molfile record ({what})")
        n = m.GetNumAtoms()
        pos = m.GetConformer().GetPositions() if n else np.zeros((0, 3))
        t = [_symbol_index(a.GetSymbol(), decoder) for a in m.GetAtoms()]
        q = [a.GetFormalCharge() for a in m.GetAtoms()]
        mols.append((t, np.asarray(pos, dtype=np.float64).reshape(-1, 3), q))
    return mols


def _read_npz(path):
    try:
        f = np.load(path, allow_pickle=False)
    except _NPZ_READ_ERRORS as e:
        raise MoleculeFileError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise MoleculeFileError(f"{path}: a single .npy array, not an .npz of molecule arrays")
    with f:
        keys = set(f.files)
        pos_key = "positions" if "positions" in keys else ("x" if "x" in keys else None)
        if pos_key is None:
            raise MoleculeFileError(f"{path}: no 'positions' array (found: {sorted(keys) or 'nothing'})")
        type_key = "atom_types" if "atom_types" in keys else ("one_hot" if "one_hot" in keys else None)
        if type_key is None:
            raise MoleculeFileError(f"{path}: needs 'atom_types' (M,N) or 'one_hot' (M,N,K) (found: {sorted(keys)})")
        if "node_mask" not in keys:
            raise MoleculeFileError(
                f"{path}: no 'node_mask' array: without it every padding slot would count as an atom; "
                "add node_mask (M, N) bool, True for real atoms (np.ones((M, N), bool) if no "
                "molecule is padded)")
        out = {}
        for dst, src in (("positions", pos_key), ("atom_types", type_key), ("node_mask", "node_mask"),
                         ("charges", "charges"), ("formal_charges", "formal_charges")):
            if src not in keys:
                continue
            try:
                out[dst] = f[src]
            except _NPZ_READ_ERRORS as e:
                kind = "zlib.error" if isinstance(e, zlib.error) else type(e).__name__
                raise MoleculeFileError(f"{path}: array {src!r} is corrupt ({kind}: {e}); "
                                        "rewrite the file") from None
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
    check_input_file(path)
    fmt = file_format(path)
    decoder = tables.DECODERS[_norm_dataset(dataset)]
    if fmt == "npz":
        out = _read_npz(path)
        try:  # shapes and dtypes now, so a bad file is refused before any file is scored
            coerce_inputs(out["positions"], out["atom_types"], out["node_mask"], decoder)
        except ValueError as e:
            raise MoleculeFileError(f"{path}: {e}") from None
        M = np.shape(out["positions"])[0] if np.ndim(out["positions"]) else 0
    else:
        try:
            mols = (_read_xyz if fmt == "xyz" else _read_sdf)(path, decoder)
        except OSError as e:
            raise MoleculeFileError(f"{path}: cannot read it ({e.strerror or e})") from None
        P, T, Q, mask = _pad(mols)
        out = {"positions": P, "atom_types": T, "node_mask": mask}
        if fmt == "sdf":
            out["formal_charges"] = Q
        M = len(mols)
    if M == 0:
        raise MoleculeFileError(f"{path}: holds no molecules (empty file?); nothing to score")
    return out


def check_input_file(path) -> None:
    """A molecule file must exist and be a regular file (a FIFO or device would block)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise MissingInputError(f"molecule file not found: {path}") from None
    except OSError as e:
        raise MoleculeFileError(f"{path}: cannot open it ({e.strerror or e})") from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode)
                else "a device or socket")
        raise MoleculeFileError(f"{path}: is {kind}, not a molecule file; name a regular .npz/.xyz/.sdf file")
    if not os.access(path, os.R_OK):
        raise MoleculeFileError(f"{path}: not readable (permission denied); fix its permissions")


def write_npz(path, positions, atom_types, node_mask, charges=None, per_molecule=None) -> None:
    """Write a molecule arrays file (validated first).

    atom_types may be (M,N) indices or an (M,N,K) one-hot (stored as
    ``one_hot``); ``per_molecule``: more (M,) arrays by name (a conditional
    model's targets, ``target_<property>``)."""
    P = np.asarray(_to_numpy(positions))
    A = np.asarray(_to_numpy(atom_types))
    mask = np.asarray(_to_numpy(node_mask))
    if mask.ndim == 3 and mask.shape[-1] == 1:
        mask = mask[..., 0]
    if P.ndim != 3 or P.shape[-1] != 3:
        raise InputValueError(f"positions must be (M, N, 3), got {P.shape}")
    if mask.shape != P.shape[:2]:
        raise InputValueError(f"node_mask shape {mask.shape} does not match positions {P.shape}")
    out = {"positions": P.astype(np.float32 if P.dtype == np.float32 else np.float64),
           "node_mask": mask.astype(bool)}
    if A.ndim == 3:
        if A.shape[:2] != P.shape[:2]:
            raise InputValueError(f"one_hot shape {A.shape} does not match positions {P.shape}")
        out["one_hot"] = A
    else:
        if A.shape != P.shape[:2]:
            raise InputValueError(f"atom_types shape {A.shape} does not match positions {P.shape}")
        out["atom_types"] = A.astype(np.int64)
    if charges is not None:
        C = np.asarray(_to_numpy(charges))
        if C.ndim == 3 and C.shape[-1] == 1:
            C = C[..., 0]
        if C.shape != P.shape[:2]:
            raise InputValueError(f"charges shape {C.shape} does not match positions {P.shape}")
        out["charges"] = C
    for key, v in (per_molecule or {}).items():
        v = np.asarray(_to_numpy(v))
        if v.shape != P.shape[:1] or key in out:
            raise InputValueError(f"per-molecule array {key!r} must be ({P.shape[0]},), got {v.shape}")
        out[key] = v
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
    for key in parts[0]:  # per-molecule values (targets of a conditional model) kept by every part
        if str(key).startswith("target_") and all(key in p for p in parts):
            out[key] = np.concatenate([np.asarray(p[key]) for p in parts])
    return out


def evaluate_file(path, dataset: str = "qm9", protocol: str = "edm", reference_smiles=None,
                  n_jobs: int | None = None, molecules: dict | None = None):
    """Read a molecule file (or take ``molecules``, what :func:`read_molecules` returned for it)
    and score it.  Arrays the evaluator refuses raise :class:`MoleculeFileError` naming the file."""
    d = read_molecules(path, dataset=dataset) if molecules is None else molecules
    fc = d.get("formal_charges")
    try:
        return evaluate(d["positions"], d["atom_types"], d.get("node_mask"), dataset=dataset,
                        protocol=protocol, reference_smiles=reference_smiles, n_jobs=n_jobs,
                        formal_charges=fc if protocol == "revisited" else None)
    except ValueError as e:
        raise MoleculeFileError(f"{path}: {e}") from None
