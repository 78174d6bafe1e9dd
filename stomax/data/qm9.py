"""QM9 from the ``qm9pack`` PyPI package, split exactly like EDM.

qm9pack ships QM9 (130,831 molecules: GDB-9 minus the 3,054 "uncharacterized"
ones) as CSV files.  EDM (via Cormorant's ``gen_splits_gdb9``) takes those
molecules in ascending GDB index order, draws ``np.random.seed(0);
np.random.permutation(130831)`` and uses the first 100,000 positions as train,
the next 17,748 as valid and the last 13,083 as test; rows of each split are
stored in ascending GDB order.  We rebuild that split here without any
download (see ``tests/test_data_qm9.py`` for the proof that it is EDM's).

Parsed arrays are cached under ``$STOMAX_CACHE`` (default ``~/.cache/stomax``).
"""
from __future__ import annotations

import csv
import hashlib
import importlib.util
import json
import os
import pathlib
import tempfile
import time

import numpy as np

from ..evaluate.tables import QM9_DECODER
from ..errors import InputFileError, InputValueError, MissingInputError
from .._io import atomic_path, clean_temporaries, sha256_file, write_bytes_atomic, write_text_atomic

__all__ = [
    "SPLITS", "SPLIT_SIZES", "ATOM_DECODER", "CHARGE_TO_TYPE", "MAX_ATOMS",
    "data_folder", "cache_dir", "load_all", "split_indices", "load_split",
    "train_smiles", "EDM_PROPERTY_KEYS",
]

SPLITS = ("train", "valid", "test")
SPLIT_SIZES = {"train": 100_000, "valid": 17_748, "test": 13_083}
N_MOLECULES = 130_831
ATOM_DECODER = QM9_DECODER  # the evaluator's table is the one definition
ATOMIC_NUMBERS = {"H": 1, "C": 6, "N": 7, "O": 8, "F": 9}
CHARGE_TO_TYPE = {1: 0, 6: 1, 7: 2, 8: 3, 9: 4}
MAX_ATOMS = 29
_CACHE_VERSION = "1"

# qm9pack column -> key used in the EDM / Cormorant npz files (same units as
# the raw QM9 xyz files, which is what EDM stores).
_PROPERTY_COLUMNS = {
    "A": "RotA_GHz", "B": "RotB_GHz", "C": "RotC_GHz", "mu": "Dipole_debye",
    "alpha": "Polarizability_bohr3", "homo": "HOMO_au", "lumo": "LUMO_au",
    "gap": "HOMO_LUMO_gap_au", "r2": "R2_bohr2", "zpve": "ZPVE_au",
    "U0": "InternalEnergy_0K_au", "U": "InternalEnergy_298K_au",
    "H": "Enthalphy_298K_au", "G": "GibbsFreeEnergy_298K_au",
    "Cv": "Heatcapacity_Cv_cal_mol_K",
}
EDM_PROPERTY_KEYS = tuple(_PROPERTY_COLUMNS) + ("omega1",)


def data_folder() -> pathlib.Path:
    """Folder holding qm9pack's CSV files (found without importing qm9pack,
    whose ``__init__`` needs ``pkg_resources``)."""
    env = os.environ.get("STOMAX_QM9PACK_DATA")
    if env:
        return pathlib.Path(env)
    spec = importlib.util.find_spec("qm9pack")
    if spec is None or not spec.submodule_search_locations:
        raise MissingInputError(
            "qm9pack is not installed (pip install qm9pack); it provides the QM9 CSV files")
    for loc in spec.submodule_search_locations:
        p = pathlib.Path(loc) / "data"
        if (p / "qm9_part1.csv").exists():
            return p
    raise MissingInputError("qm9pack is installed but its data/qm9_part*.csv files are missing")


def _csv_files() -> list[pathlib.Path]:
    folder = data_folder()
    files = sorted(folder.glob("qm9_part*.csv"))
    if not files:
        raise MissingInputError(f"no qm9_part*.csv in {folder}")
    return files


def cache_dir() -> pathlib.Path:
    """``$STOMAX_CACHE``, else ``~/.cache/stomax`` (a temp folder if that is not writable)."""
    d = pathlib.Path(os.environ.get("STOMAX_CACHE") or pathlib.Path.home() / ".cache" / "stomax")
    try:
        d.mkdir(parents=True, exist_ok=True)
        if not os.access(d, os.W_OK):
            raise PermissionError(d)
    except OSError:
        d = pathlib.Path(tempfile.gettempdir()) / "stomax-cache"
        d.mkdir(parents=True, exist_ok=True)
    _clean_cache(d)
    return d


_CLEANED: set = set()


def _clean_cache(d: pathlib.Path) -> None:
    """Once per process: remove temporary files killed writers left in the cache (ours, of dead
    processes; and the ``tmp*.tmp[.npz]`` names of older stomax versions, after an hour)."""
    if d in _CLEANED:
        return
    _CLEANED.add(d)
    clean_temporaries(d)
    for p in list(d.glob("tmp*.tmp.npz")) + list(d.glob("tmp*.tmp")):
        try:
            if time.time() - p.stat().st_mtime > 3600:
                p.unlink()
        except OSError:
            pass


def _source_key() -> str:
    h = hashlib.sha1(_CACHE_VERSION.encode())
    for f in _csv_files():
        st = f.stat()
        h.update(f"{f.name}:{st.st_size}".encode())
    return h.hexdigest()[:12]


def _atomic_save(path: pathlib.Path, **arrays) -> str:
    """Write an .npz atomically; returns its sha256 (recorded so that a rerun checks content)."""
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)
    return sha256_file(path)


def _read_stamp(path: pathlib.Path) -> dict:
    try:
        d = json.loads(path.read_text())
        return d if isinstance(d, dict) else {}
    except (OSError, ValueError):
        return {}


def _check_kept(path: pathlib.Path, recorded: str | None) -> str | None:
    """None when ``path`` holds exactly what was written (its sha256 is the recorded one), else
    why it must be written again."""
    if not path.exists():
        return "missing"
    if not recorded:
        return "no content record"
    try:
        return None if sha256_file(path) == recorded else "damaged"
    except OSError:
        return "damaged"


def _parse_float(s: str) -> float:
    return float(s.replace("*^", "e"))


def _parse_float_list(s: str) -> np.ndarray:
    """'[[1.,0.5],[2E-6,3]]' -> flat float64 array (qm9pack writes Python-style
    floats such as '0.' that JSON rejects)."""
    body = s.replace("[", " ").replace("]", " ").replace("*^", "e").replace(",", " ").split()
    return np.array(body, dtype=np.float64)


def _parse_csvs() -> dict[str, np.ndarray]:
    csv.field_size_limit(1 << 30)
    index, nat, charges, pos, omega1 = [], [], [], [], []
    props = {k: [] for k in _PROPERTY_COLUMNS}
    from tqdm.auto import tqdm

    # first call only (then cached): ~15 s, so show progress where a terminal is attached
    bar = tqdm(total=N_MOLECULES, desc="parsing QM9 from qm9pack (first use only; cached after)",
               unit="mol", unit_scale=True, disable=None, dynamic_ncols=True, leave=False)
    for path in _csv_files():
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = next(reader)
            col = {name: i for i, name in enumerate(header)}
            ie, ix, ii, ifr = col["Elements"], col["XYZ_Ang"], col["Index"], col["Harmonic_Freq_cmi"]
            pcols = {k: col[v] for k, v in _PROPERTY_COLUMNS.items()}
            for row in reader:
                if not row:
                    continue
                elements = [e.strip().strip("'\"") for e in row[ie].strip()[1:-1].split(",")]
                xyz = _parse_float_list(row[ix]).reshape(-1, 3)
                if len(elements) != len(xyz):
                    raise InputFileError(f"qm9pack row {row[ii]}: {len(elements)} elements vs {len(xyz)} positions")
                index.append(int(row[ii]))
                nat.append(len(elements))
                charges.append([ATOMIC_NUMBERS[e] for e in elements])
                pos.append(xyz)
                freqs = _parse_float_list(row[ifr])
                omega1.append(float(freqs.max()) if freqs.size else 0.0)
                for k, c in pcols.items():
                    props[k].append(_parse_float(row[c]))
                bar.update(1)
    bar.close()
    order = np.argsort(np.asarray(index), kind="stable")
    M = len(index)
    P = np.zeros((M, MAX_ATOMS, 3), dtype=np.float64)
    Z = np.zeros((M, MAX_ATOMS), dtype=np.int64)
    for row_out, i in enumerate(order):
        n = nat[i]
        P[row_out, :n] = pos[i]
        Z[row_out, :n] = charges[i]
    out = {
        "index": np.asarray(index, dtype=np.int64)[order],
        "num_atoms": np.asarray(nat, dtype=np.int64)[order],
        "charges": Z,
        # EDM parses text -> Python float -> float32 tensor; do the same.
        "positions": P.astype(np.float32),
        "omega1": np.asarray(omega1, dtype=np.float64)[order],
    }
    for k, v in props.items():
        out[k] = np.asarray(v, dtype=np.float64)[order]
    return out


def load_all(refresh: bool = False) -> dict[str, np.ndarray]:
    """All 130,831 molecules in ascending GDB index order (cached)."""
    path = cache_dir() / f"qm9_all_{_source_key()}.npz"
    if path.exists() and not refresh:
        try:
            with np.load(path) as f:
                return {k: f[k] for k in f.files}
        except Exception:  # corrupt cache: rebuild
            pass
    data = _parse_csvs()
    if len(data["index"]) != N_MOLECULES:
        raise InputFileError(f"expected {N_MOLECULES} QM9 molecules in qm9pack, found {len(data['index'])}")
    if len(np.unique(data["index"])) != N_MOLECULES:
        raise InputFileError("duplicate GDB indices in qm9pack CSVs")
    _atomic_save(path, **data)
    return data


def split_indices() -> dict[str, np.ndarray]:
    """Row positions (into :func:`load_all`'s GDB-sorted order) of each split,
    sorted ascending -- EDM's ``gen_splits_gdb9`` recipe."""
    rng = np.random.RandomState(0)  # identical stream to np.random.seed(0)
    perm = rng.permutation(N_MOLECULES)
    a, b = SPLIT_SIZES["train"], SPLIT_SIZES["train"] + SPLIT_SIZES["valid"]
    parts = {"train": perm[:a], "valid": perm[a:b], "test": perm[b:]}
    return {k: np.sort(v) for k, v in parts.items()}


def _check_split(split: str) -> str:
    s = {"val": "valid", "validation": "valid"}.get(split, split)
    if s not in SPLITS:
        raise InputValueError(f"unknown QM9 split {split!r}; choose one of {SPLITS}")
    return s


def load_split(split: str, *, properties: bool = False) -> dict[str, np.ndarray]:
    """One split of QM9 with EDM's split, in ascending GDB order.

    Returns numpy arrays: ``positions`` (M,29,3) float32 Angstrom,
    ``atom_types`` (M,29) int64 (H,C,N,O,F = 0..4; padding = 0, use the mask),
    ``charges`` (M,29) int64 atomic numbers (0 = padding), ``node_mask``
    (M,29) bool, ``num_atoms`` (M,) int64 and ``index`` (M,) GDB index.
    With ``properties=True`` also the QM9 properties EDM stores (raw units).
    """
    split = _check_split(split)
    data = load_all()
    rows = split_indices()[split]
    charges = data["charges"][rows]
    lut = np.zeros(10, dtype=np.int64)
    for z, t in CHARGE_TO_TYPE.items():
        lut[z] = t
    out = {
        "positions": data["positions"][rows],
        "atom_types": lut[charges],
        "charges": charges,
        "node_mask": charges > 0,
        "num_atoms": data["num_atoms"][rows],
        "index": data["index"][rows],
    }
    if properties:
        for k in EDM_PROPERTY_KEYS:
            out[k] = data[k][rows]
    return out


def _train_smiles_path() -> pathlib.Path:
    return cache_dir() / f"qm9_train_smiles_{_source_key()}_{_smiles_pipeline_key()}.json"


def _save_train_smiles(report) -> list[str]:
    smiles = [m.full_smiles for m in report.molecules if m.full_smiles is not None]
    write_text_atomic(_train_smiles_path(), json.dumps(smiles))
    return smiles


def evaluate_split(split: str, *, protocol: str = "edm", n_jobs: int | None = None, reference_smiles=None):
    """Score one QM9 split with the shared evaluator (the paper's Data row).
    Evaluating ``train`` also refreshes the :func:`train_smiles` cache."""
    from stomax.evaluate import evaluate

    split = _check_split(split)
    d = load_split(split)
    rep = evaluate(d["positions"], d["atom_types"], d["node_mask"], dataset="qm9", protocol=protocol,
                   n_jobs=n_jobs, reference_smiles=reference_smiles)
    if split == "train" and protocol == "edm":
        _save_train_smiles(rep)
    return rep


def train_smiles(refresh: bool = False, n_jobs: int | None = None) -> list[str]:
    """Canonical SMILES of every training molecule that RDKit sanitises, in
    split order, computed by our evaluator's pipeline (EDM's bonds -> RDKit).

    As in EDM's ``qm9_smiles.pickle`` (the novelty reference of EDM's
    ``BasicMolecularMetrics``), these are SMILES of the whole molecule, not of
    its largest fragment, so novelty computed against this list equals EDM's.
    Cached under :func:`cache_dir` (first call ~20 s)."""
    path = _train_smiles_path()
    if path.exists() and not refresh:
        try:
            return json.loads(path.read_text())
        except Exception:
            pass
    rep = evaluate_split("train", n_jobs=n_jobs)
    return _save_train_smiles(rep)


def _smiles_pipeline_key() -> str:
    try:
        from rdkit import rdBase
        return "rdkit" + rdBase.rdkitVersion.replace(".", "")
    except Exception:  # pragma: no cover
        return "nordkit"


# --------------------------------------------------------------------------
# Files in the layout EDM / UniGEM / GeoBFN load

# Per-element reference energies (Hartree; Cv in cal/mol/K) of QM9's
# ``atomref.txt`` (Ramakrishnan et al. 2014), used by EDM/Cormorant to build
# the ``*_thermo`` keys.  Order: ZPVE, U0, U, H, G, Cv.
_ATOMREF = {
    1: (0.0, -0.500273, -0.498857, -0.497912, -0.510927, 2.981),
    6: (0.0, -37.846772, -37.845355, -37.844411, -37.861317, 2.981),
    7: (0.0, -54.583861, -54.582445, -54.581501, -54.598897, 2.981),
    8: (0.0, -75.064579, -75.063162, -75.062219, -75.079532, 2.981),
    9: (0.0, -99.718730, -99.717314, -99.716370, -99.733544, 2.981),
}
_THERMO_KEYS = ("zpve", "U0", "U", "H", "G", "Cv")
EDM_SPLIT_FILES = {"train": "train.npz", "valid": "valid.npz", "test": "test.npz"}


def edm_arrays(split: str) -> dict[str, np.ndarray]:
    """One split as EDM's ``qm9/temp/qm9/<split>.npz`` holds it: keys
    ``num_atoms, charges, positions, index`` + the QM9 properties + ``*_thermo``,
    dtypes as EDM writes them (int64 / float32 / float64 thermo), padded to the
    split's largest molecule, rows in ascending GDB order."""
    d = load_split(split, properties=True)
    nmax = int(d["num_atoms"].max())
    out = {
        "num_atoms": d["num_atoms"].astype(np.int64),
        "charges": d["charges"][:, :nmax].astype(np.int64),
        "positions": d["positions"][:, :nmax].astype(np.float32),
        "index": d["index"].astype(np.int64),
    }
    for k in EDM_PROPERTY_KEYS:
        out[k] = d[k].astype(np.float32)
    counts = {z: (d["charges"] == z).sum(axis=1) for z in _ATOMREF}
    for t, key in enumerate(_THERMO_KEYS):
        out[key + "_thermo"] = sum(_ATOMREF[z][t] * counts[z] for z in _ATOMREF).astype(np.float64)
    return out


def write_edm_layout(out_dir, splits=SPLITS, smiles: bool = True, force: bool = False) -> dict:
    """Write ``OUT/qm9/{train,valid,test}.npz``, ``OUT/qm9_smiles.pickle`` and (GeoBFN's)
    ``OUT/qm9/processed/all_smiles.pkl``.

    EDM and UniGEM read ``qm9/temp/qm9/<split>.npz`` and
    ``qm9/temp/qm9_smiles.pickle`` relative to the checkout, so use
    ``out_dir = CHECKOUT/qm9/temp``.  GeoBFN reads ``<datadir>/<split>.npz``:
    point its ``dataset.datadir`` at ``OUT/qm9``.  Files already written from
    the same source are kept unless ``force``.
    """
    import pickle

    out = pathlib.Path(out_dir)
    (out / "qm9").mkdir(parents=True, exist_ok=True)
    clean_temporaries(out / "qm9")
    clean_temporaries(out)
    stamp_path = out / "qm9" / ".stomax-source.json"
    stamp = {"source": _source_key(), "smiles": _smiles_pipeline_key()}
    old = _read_stamp(stamp_path)
    same_source = old.get("source") == stamp["source"]
    files = dict(old.get("files") or {}) if same_source else {}
    written = {}

    def record():  # after every file: a kill keeps what was finished
        write_text_atomic(stamp_path, json.dumps({**stamp, "files": files}, sort_keys=True))

    for split in splits:
        split = _check_split(split)
        path = out / "qm9" / EDM_SPLIT_FILES[split]
        why = _check_kept(path, files.get(path.name))
        if why is None and not force:
            written[split] = (path, "kept")
            continue
        files[path.name] = _atomic_save(path, **edm_arrays(split))
        record()
        written[split] = (path, "repaired" if why == "damaged" and same_source else "written")
    # the train split's SMILES where EDM's eval_analyze.py (qm9_smiles.pickle, else 38 minutes to
    # build) and GeoBFN's validation callback (processed/all_smiles.pkl under its datadir, whose
    # first build leaks two file descriptors per molecule and dies at the usual 20,000) look
    for key, path in (("smiles", out / "qm9_smiles.pickle"),
                      ("geobfn_smiles", out / "qm9" / "processed" / "all_smiles.pkl")) if smiles else ():
        why = _check_kept(path, files.get(path.name))
        if why is None and not force and old.get("smiles") == stamp["smiles"]:
            written[key] = (path, "kept")
        else:
            write_bytes_atomic(path, pickle.dumps(list(train_smiles())))
            files[path.name] = sha256_file(path)
            record()
            written[key] = (path, "repaired" if why == "damaged" and same_source else "written")
    record()
    return written


def write_arrays(out_dir, splits=SPLITS, force: bool = False) -> dict:
    """Write ``OUT/qm9_<split>.npz`` molecule arrays files (molecule arrays files,
    readable by ``stomax eval``) with ``positions, atom_types, node_mask,
    charges, num_atoms, index``."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clean_temporaries(out)
    written = {}
    for split in splits:
        split = _check_split(split)
        path = out / f"qm9_{split}.npz"
        stamp_path = out / f".qm9_{split}.source"
        stamp = _read_stamp(stamp_path)
        same_source = stamp.get("source") == _source_key()
        why = _check_kept(path, stamp.get("sha256") if same_source else None)
        if why is None and not force:
            written[split] = (path, "kept")
            continue
        sha = _atomic_save(path, **load_split(split))
        write_text_atomic(stamp_path, json.dumps({"source": _source_key(), "sha256": sha}))
        written[split] = (path, "repaired" if why == "damaged" and same_source else "written")
    return written
