"""The shard store: one directory per bench run (``--out``), written so that a crash at any
moment leaves only complete shards behind.

Layout::

    OUT/bench.json                          run configuration and its hash (refuses a changed one)
    OUT/shards/<row name>-<row key>/s<seed>_<first>_<count>.npz   samples (molecule arrays)
    OUT/shards/<row name>-<row key>/s<seed>_<first>_<count>.json  manifest, written last
    OUT/results.{json,md,csv}, OUT/*.png     reports (re-rendered by ``stomax bench report``)
    OUT/molecules/<row name>.{sdf,png}       the molecules of each row (``--molecules``)
    OUT/bench.log                            what the upstream code printed while loading

``<row name>`` is the row's label made file-safe (``stomax_var=unigem``), with the model and the
step count in front when the run has several; ``<row key>`` is the hash that identifies the row.
Runs written before row names existed (``shards/<row key>/``) resume in their old folders.

Every file is written to a temporary name in the same directory (``.<name>.stomax-tmp-<pid>-*``,
removed by the next run), flushed, fsynced and moved into place with :func:`os.replace`
(:mod:`stomax._io`); the manifest is written after its samples and records their sha256, so a
shard counts as done exactly when its manifest exists and its samples match it.  A rerun sets a
damaged shard aside (``<name>.damaged-<UTC time>``) and samples it again.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .._io import (NPZ_READ_ERRORS, atomic_path, clean_temporaries, os_error_message,  # noqa: F401
                   set_aside, sha256_file, utc_stamp, write_json_atomic, write_text_atomic)
from ..errors import OutputError, StomaxError
from .grid import canonical, canonical_json

RUN_FILE = "bench.json"
SHARD_DIR = "shards"
FORMAT = 1
ARRAY_KEYS = ("positions", "atom_types", "node_mask", "charges")
#: per-molecule arrays a shard may hold besides: a conditional model's targets (``target_alpha``)
TARGET_PREFIX = "target_"


def target_keys(arrays) -> list[str]:
    return [k for k in arrays if str(k).startswith(TARGET_PREFIX)]


class BenchStoreError(StomaxError, RuntimeError):
    """The output directory holds another configuration, or a shard on disk is corrupt."""


def safe_name(text: str, limit: int = 80) -> str:
    """A file-name-safe form of a row label: ``stomax(var=unigem)`` -> ``stomax_var=unigem``."""
    out = re.sub(r"[^A-Za-z0-9.=+-]+", "_", str(text)).strip("_.")
    return (out or "row")[:limit]


def row_names(rows: list[dict]) -> dict[str, str]:
    """{row key: file-safe row name} for the rows of a ``bench.json`` record: the label, with the
    model label / step count in front when the run has several models / step counts."""
    many_models = len({r.get("model") for r in rows}) > 1
    many_steps = len({r.get("steps") for r in rows}) > 1
    out = {}
    for r in rows:
        parts = ([str(r.get("model"))] if many_models else []) \
            + ([("native" if r.get("steps") is None else str(r.get("steps"))) + "steps"] if many_steps else []) \
            + [str(r.get("label") or r.get("sampler") or "row")]
        out[r["key"]] = safe_name("_".join(parts))
    return out


RESAMPLE_HINT = ("rerun the same `stomax bench` command: it sets a damaged shard aside and samples "
                 "it again")


def utcnow() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def write_molecules_npz(path: Path, arrays: dict) -> None:
    """Molecule arrays file written atomically: through the evaluator's
    ``stomax.evaluate.io.write_npz`` when it is installed, else numpy directly (same keys)."""
    pos = np.asarray(arrays["positions"], dtype=np.float32)
    types = np.asarray(arrays["atom_types"], dtype=np.int64)
    mask = np.asarray(arrays["node_mask"], dtype=bool)
    charges = arrays.get("charges")
    charges = None if charges is None else np.asarray(charges)
    extra = {k: np.asarray(arrays[k], dtype=np.float64) for k in target_keys(arrays)}
    with atomic_path(path, suffix=".npz") as tmp:
        writer = None
        try:
            from stomax.evaluate.io import write_npz as writer  # type: ignore[no-redef]
        except Exception:  # noqa: BLE001 - the evaluator is optional here
            writer = None
        if writer is not None:
            writer(tmp, pos, types, mask, charges=charges, per_molecule=extra)
        else:
            extra.update({} if charges is None else {"charges": charges})
            np.savez(tmp, positions=pos, atom_types=types, node_mask=mask, **extra)


def read_molecules_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in (*ARRAY_KEYS, *target_keys(z.files)) if k in z.files}
    except NPZ_READ_ERRORS as exc:
        raise BenchStoreError(f"{path}: unreadable ({type(exc).__name__}: {exc}); {RESAMPLE_HINT}") from exc
    missing = [k for k in ARRAY_KEYS[:3] if k not in out]
    if missing:
        raise BenchStoreError(f"{path}: no {', '.join(missing)} array")
    return out


# --------------------------------------------------------------------------- shards

@dataclass(frozen=True)
class ShardRef:
    """Where one (cell, seed, chunk) shard lives."""

    row_key: str
    seed: int
    first_index: int
    count: int

    @property
    def stem(self) -> str:
        return f"s{self.seed}_{self.first_index:08d}_{self.count}"

    def as_dict(self) -> dict:
        return {"row_key": self.row_key, "seed": self.seed, "first_index": self.first_index,
                "count": self.count}


class Store:
    """One bench output directory."""

    def __init__(self, root: Path | str):
        self.root = Path(root).expanduser()
        self._names: dict[str, str] | None = None

    # ------------------------------------------------------------ run config
    @property
    def run_file(self) -> Path:
        return self.root / RUN_FILE

    def read_run(self) -> dict | None:
        if not self.run_file.exists():
            return None
        try:
            return json.loads(self.run_file.read_text())
        except ValueError as exc:
            raise BenchStoreError(f"{self.run_file} is not valid JSON ({exc}); "
                                  "remove it or choose another --out") from exc

    def claim(self, run: dict, run_hash: str) -> dict:
        """Record ``run`` in ``bench.json``, or check an existing record is the same run.

        Raises :class:`BenchStoreError` naming the differences when ``--out`` already holds a
        run with another configuration: results of two configurations are never mixed.
        """
        old = self.read_run()
        if old is not None:
            if old.get("run_hash") != run_hash:
                diffs = describe_differences(old.get("config", {}), run.get("config", {}))
                raise BenchStoreError(
                    f"{self.root} already holds a bench run with another configuration "
                    f"(config hash {old.get('run_hash')} there, {run_hash} now):\n  "
                    + "\n  ".join(diffs or ["(the recorded configuration differs)"])
                    + "\nUse a new --out directory, or rerun with the original arguments to "
                      "resume; results of two configurations are never mixed.")
            return old
        record = {"format": FORMAT, "run_hash": run_hash, "created": utcnow(), **run}
        write_json_atomic(self.run_file, record)
        self._names = None
        return record

    def row_name(self, row_key: str) -> str | None:
        """The file-safe name of a row of the recorded run (None when it has no record)."""
        if self._names is None:
            record = self.read_run()
            if record is None:
                return None
            self._names = row_names(record.get("rows") or [])
        return self._names.get(row_key)

    # ------------------------------------------------------------ exclusive use
    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold ``OUT/.lock`` (an advisory ``flock``) while sampling: a second ``stomax bench``
        on the same ``--out`` is refused instead of sampling the same shards twice.  The kernel
        drops the lock when the process dies, even by SIGKILL, so resuming always works."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock
            yield
            return
        path = self.root / ".lock"
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            f = open(path, "a+")
        except OSError as exc:
            raise OutputError(f"--out {self.root}: " + os_error_message(exc, "write", exc.filename or path)
                              + " (or choose another --out)") from exc
        with f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                f.seek(0)
                holder = f.read().strip() or "unknown"
                raise BenchStoreError(f"another stomax bench (pid {holder}) is running in {self.root}; "
                                      "wait for it or use another --out") from None
            f.seek(0)
            f.truncate()
            f.write(str(os.getpid()))
            f.flush()
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    # ------------------------------------------------------------ shards
    def shard_dir(self, row_key: str) -> Path:
        """``shards/<row name>-<row key>``; a folder of an older run named by the key alone is
        used as it is, so that run resumes."""
        legacy = self.root / SHARD_DIR / row_key
        name = self.row_name(row_key)
        if name is None or legacy.is_dir():
            return legacy
        return self.root / SHARD_DIR / f"{name}-{row_key}"

    def paths(self, ref: ShardRef) -> tuple[Path, Path]:
        d = self.shard_dir(ref.row_key)
        return d / (ref.stem + ".npz"), d / (ref.stem + ".json")

    def clean_temporaries(self) -> int:
        """Remove temporary files a killed run left behind (this process holds the lock, so
        every one is stale); returns how many."""
        removed = clean_temporaries(self.root, recursive=True, all_pids=True)
        base = self.root / SHARD_DIR
        if base.exists():  # names of stomax <= 0.x: .<name>.<random>.tmp[.npz]
            for p in base.rglob(".*.tmp*"):
                with contextlib.suppress(OSError):
                    p.unlink()
                    removed.append(p)
        return len(removed)

    def damage(self, ref: ShardRef, run_hash: str | None = None) -> str | None:
        """Why the shard on disk for ``ref`` of this run is damaged, or None (done, or simply not
        there: a killed run leaves no manifest).  Damaged: an unreadable manifest, a manifest
        without its samples, or samples whose sha256 is not the one the manifest records."""
        npz, man = self.paths(ref)
        if not man.exists():
            return None
        try:
            m = json.loads(man.read_text())
        except (OSError, ValueError) as exc:
            return f"its manifest {man.name} is unreadable ({type(exc).__name__})"
        if not isinstance(m, dict) or m.get("shard") != ref.as_dict() or \
                (run_hash is not None and m.get("run_hash") != run_hash):
            return None  # another run's / layout's file: resampled over, never counted
        if not npz.exists():
            return f"its samples {npz.name} are missing"
        try:
            if sha256_file(npz) != m.get("samples_sha256"):
                return f"{npz.name} does not match the sha256 its manifest records"
        except OSError as exc:
            return f"{npz.name} is unreadable ({exc.strerror or exc})"
        try:  # damaged before its manifest recorded it: a sound checksum of unreadable samples
            arrays = read_molecules_npz(npz)
        except BenchStoreError as exc:
            return f"{npz.name} is unreadable ({exc.__cause__.__class__.__name__ if exc.__cause__ else exc})"
        if len(arrays["positions"]) != ref.count:
            return f"{npz.name} holds {len(arrays['positions'])} molecules, its name says {ref.count}"
        return None

    def set_aside(self, ref: ShardRef) -> list[Path]:
        """Rename a damaged shard's files to ``<name>.damaged-<UTC time>``; returns the new paths."""
        stamp = utc_stamp()
        return [p for p in (set_aside(x, stamp) for x in self.paths(ref)) if p is not None]

    def manifest(self, ref: ShardRef) -> dict | None:
        """The manifest of a finished shard, or None if the shard is not (completely) there."""
        npz, man = self.paths(ref)
        if not man.exists() or not npz.exists():
            return None
        try:
            m = json.loads(man.read_text())
        except ValueError:
            return None
        if m.get("shard") != ref.as_dict():
            return None
        return m

    def is_done(self, ref: ShardRef, run_hash: str | None = None) -> bool:
        m = self.manifest(ref)
        return m is not None and (run_hash is None or m.get("run_hash") == run_hash)

    def write_shard(self, ref: ShardRef, arrays: dict, manifest: dict) -> dict:
        """Samples first, manifest (with the samples' sha256) last, both atomic."""
        npz, man = self.paths(ref)
        write_molecules_npz(npz, arrays)
        manifest = dict(manifest)
        manifest["shard"] = ref.as_dict()
        manifest["samples_file"] = npz.name
        manifest["samples_sha256"] = sha256_file(npz)
        write_json_atomic(man, canonical(manifest))
        return manifest

    def load_shard(self, ref: ShardRef, verify: bool = True) -> tuple[dict, dict]:
        m = self.manifest(ref)
        npz, _ = self.paths(ref)
        if m is None:
            raise BenchStoreError(f"shard {npz} is missing or incomplete")
        if verify and sha256_file(npz) != m.get("samples_sha256"):
            raise BenchStoreError(damaged_message(npz))
        arrays = read_molecules_npz(npz)
        if len(arrays["positions"]) != ref.count:
            raise BenchStoreError(f"{npz} holds {len(arrays['positions'])} molecules, "
                                  f"its name says {ref.count}")
        return arrays, m


def damaged_message(npz: Path) -> str:
    return (f"{npz} does not match the sha256 its manifest records: the file was changed or "
            f"damaged after it was written; {RESAMPLE_HINT}")


def describe_differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Human-readable list of the keys where two configuration dicts differ."""
    out: list[str] = []
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(set(old) | set(new)):
            p = f"{prefix}.{k}" if prefix else str(k)
            if k not in old:
                out.append(f"{p}: not set before, now {canonical_json(new[k])}")
            elif k not in new:
                out.append(f"{p}: was {canonical_json(old[k])}, now not set")
            else:
                out.extend(describe_differences(old[k], new[k], p))
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for i, (a, b) in enumerate(zip(old, new)):
            out.extend(describe_differences(a, b, f"{prefix or 'config'}[{i}]"))
        return out
    if canonical_json(old) != canonical_json(new):
        out.append(f"{prefix or 'config'}: was {canonical_json(old)}, now {canonical_json(new)}")
    return out
