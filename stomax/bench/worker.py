"""Sample one shard and write it: the unit of work every executor runs.

A task is a plain JSON-able dict (it crosses process and machine boundaries for Ray)::

    {"ref": {row_key, seed, first_index, count}, "cell": {sampler, params, steps, spacing},
     "run_hash": ..., "model": {adapter, path, checkout}, "model_info": {...},
     "out": "/abs/out/dir", "batch_size": 100, "device": "cpu"}
"""
from __future__ import annotations

import os
import platform
import time
from typing import Any, Callable

import numpy as np

from .grid import DEFAULT_SPACING, BenchConfigError, Cell, canonical
from .store import ARRAY_KEYS, BenchStoreError, ShardRef, Store, target_keys, utcnow

#: describe_model() keys that must agree between the driver and every worker
IDENTITY_KEYS = ("checkpoint_sha256", "upstream_commit", "dataset")


def environment(device: str = "cpu") -> dict:
    """Versions and hardware, for the manifest and the table header."""
    import torch

    import stomax

    env = {"stomax": stomax.__version__, "python": platform.python_version(),
           "torch": torch.__version__, "numpy": np.__version__, "platform": platform.platform(),
           "machine": platform.machine(), "cpu": _cpu_name(), "cpu_count": os.cpu_count(),
           "torch_threads": torch.get_num_threads(), "device": device, "host": platform.node(), "pid": os.getpid()}
    if str(device).startswith("cuda") and torch.cuda.is_available():
        idx = torch.device(device).index or 0
        env["gpu"] = torch.cuda.get_device_name(idx)
    return env


def _stomax_version() -> str:
    import stomax

    return stomax.__version__


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def set_threads(threads: int | None, device: str = "cpu") -> None:
    """CPU threads per sampling process.  1 by default: an oversubscribed machine (other jobs,
    several workers) runs multi-threaded small-batch torch many times slower, and the same
    thread count everywhere keeps local and Ray samples bit-identical.  0 / None: torch's own."""
    if threads and str(device).startswith("cpu"):
        import torch

        if torch.get_num_threads() != int(threads):
            torch.set_num_threads(int(threads))


def load_plugins(plugins) -> None:
    """Import extra plugin modules / files given with ``--plugin`` (in every worker too)."""
    from .plugins import import_plugin

    for p in plugins or ():
        import_plugin(p)


def check_arrays(out: Any, count: int, adapter_name: str) -> dict:
    """The adapter's output, checked against the bench contract (molecule arrays)."""
    if not isinstance(out, dict):
        raise BenchStoreError(f"adapter {adapter_name!r}: sample_molecules returned "
                              f"{type(out).__name__}, expected a dict of arrays")
    missing = [k for k in ARRAY_KEYS[:3] if k not in out]
    if missing:
        raise BenchStoreError(f"adapter {adapter_name!r}: sample_molecules returned no "
                              f"{', '.join(missing)}")
    arrays = {k: np.asarray(out[k]) for k in ARRAY_KEYS if out.get(k) is not None}
    pos, types, mask = arrays["positions"], arrays["atom_types"], arrays["node_mask"]
    if pos.ndim != 3 or pos.shape[-1] != 3 or types.shape != pos.shape[:2] or mask.shape != pos.shape[:2]:
        raise BenchStoreError(f"adapter {adapter_name!r}: expected positions (M, N, 3), atom_types "
                              f"and node_mask (M, N); got {pos.shape}, {types.shape}, {mask.shape}")
    if pos.shape[0] != count:
        raise BenchStoreError(f"adapter {adapter_name!r}: asked for {count} molecules, got {pos.shape[0]}")
    for k in target_keys(out):  # a conditional model's targets, one value per molecule
        arrays[k] = np.asarray(out[k], dtype=np.float64)
        if arrays[k].shape != (count,):
            raise BenchStoreError(f"adapter {adapter_name!r}: {k} must hold one value per molecule "
                                  f"({count},), got {arrays[k].shape}")
    return arrays


def takes_spacing(adapter) -> bool:
    """Whether ``adapter.sample_molecules`` takes ``spacing=`` (a named parameter or ``**kwargs``)."""
    import inspect

    try:
        params = inspect.signature(adapter.sample_molecules).parameters.values()
    except (TypeError, ValueError):  # pragma: no cover - a C callable: assume the contract
        return True
    return any(p.name == "spacing" or p.kind is p.VAR_KEYWORD for p in params)


def spacing_kwargs(adapter, spacing: str) -> dict:
    """``{"spacing": spacing}`` for an adapter that takes it, ``{}`` for one that samples on its
    uniform grid only (and one clear error when such an adapter is asked for another spacing)."""
    if takes_spacing(adapter):
        return {"spacing": spacing}
    if spacing != DEFAULT_SPACING:
        raise BenchConfigError(f"adapter {adapter.name!r} samples on its uniform grid only (its "
                               f"sample_molecules takes no spacing=); bench it with --spacing uniform")
    return {}


def chain_nfe(out: Any, adapter_name: str) -> int | None:
    """The network calls per chain the adapter reports (``out["nfe"]``), or None if it does not."""
    nfe = out.get("nfe") if isinstance(out, dict) else None
    if nfe is None:
        return None
    if isinstance(nfe, bool) or not isinstance(nfe, (int, np.integer)) or int(nfe) < 1:
        raise BenchStoreError(f"adapter {adapter_name!r}: sample_molecules returned nfe={nfe!r}, "
                              "expected the network calls per chain as an int >= 1")
    return int(nfe)


def sample_shard(adapter, model, task: dict, *, progress: Callable[[int], None] | None = None
                 ) -> tuple[dict, dict]:
    """Sample the shard ``task`` describes with ``adapter`` / ``model``; returns ``(arrays,
    manifest)`` without writing anything (a Ray worker needs no access to the output
    directory: the driver stores what it returns)."""
    from ..noise import molecule_seed

    ref = ShardRef(**task["ref"])
    info = canonical(adapter.describe_model(model) or {})
    expected = task.get("model_info") or {}
    for k in IDENTITY_KEYS:
        if expected.get(k) != info.get(k):
            raise BenchStoreError(
                f"this worker's model has {k}={info.get(k)!r} but the run was planned with "
                f"{expected.get(k)!r}: every worker must load the same checkpoint")
    c = task["cell"]
    cell = Cell(c["sampler"], c.get("params") or {}, c.get("steps"), spacing=c.get("spacing") or DEFAULT_SPACING)
    sampler = cell.build_sampler()
    started, t0 = utcnow(), time.perf_counter()
    out = adapter.sample_molecules(model, ref.count, sampler, n_steps=cell.steps, seed=ref.seed,
                                   first_index=ref.first_index, batch_size=int(task["batch_size"]),
                                   progress=progress, **spacing_kwargs(adapter, cell.spacing))
    seconds = time.perf_counter() - t0
    arrays = check_arrays(out, ref.count, adapter.name)  # the molecule arrays only: never "nfe"
    nfe = chain_nfe(out, adapter.name)
    idx = range(ref.first_index, ref.first_index + ref.count)
    manifest = {
        "format": 1,
        "stomax_version": _stomax_version(),
        "run_hash": task["run_hash"],
        "row_key": ref.row_key,
        "cell": {"key": cell.key(), "sampler": cell.sampler, "params": canonical(cell.params),
                 "steps": cell.steps, "spacing": cell.spacing, "label": cell.label(),
                 "sampler_config": sampler.config() if hasattr(sampler, "config") else None},
        "model": task["model"],
        "model_info": info,
        "seed": ref.seed,
        "first_index": ref.first_index,
        "count": ref.count,
        "noise": "per_molecule",
        "seed_rule": "per-molecule generator seeded with stomax.noise.molecule_seed(seed, index)",
        "molecule_seeds": [molecule_seed(ref.seed, i) for i in idx],
        "batch_size": int(task["batch_size"]),
        **({} if nfe is None else {"nfe": nfe}),
        "executor": task.get("executor", "local"),
        "env": environment(task.get("device", "cpu")),
        "timing": {"started": started, "finished": utcnow(), "seconds": round(seconds, 4),
                   "molecules_per_second": round(ref.count / seconds, 4) if seconds > 0 else None},
    }
    return arrays, manifest


def store_shard(task: dict, arrays: dict, manifest: dict) -> dict:
    """Write a sampled shard into the task's output directory (samples first, manifest last)."""
    return Store(task["out"]).write_shard(ShardRef(**task["ref"]), arrays, manifest)


def run_shard(adapter, model, task: dict, *, progress: Callable[[int], None] | None = None) -> dict:
    """Sample and store one shard; a shard already on disk (same run hash) is not redone.
    Returns its manifest."""
    store = Store(task["out"])
    ref = ShardRef(**task["ref"])
    done = store.manifest(ref)
    if done is not None and done.get("run_hash") == task["run_hash"]:
        if progress is not None:
            progress(ref.count)
        return done
    arrays, manifest = sample_shard(adapter, model, task, progress=progress)
    return store.write_shard(ref, arrays, manifest)
