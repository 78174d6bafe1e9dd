"""Merging a cell's shards and scoring them with the shared evaluator.

Metrics are computed on the *merged* molecules of a cell (all seeds, all shards): uniqueness is
over the whole set, never averaged per shard.  With several seeds, each seed's metrics are
computed too (their spread goes into the table as +- std).  Scores are cached next to the
shards, keyed by the shards' sha256 and the evaluation settings.
"""
from __future__ import annotations

import json
from typing import Sequence

import numpy as np

from .grid import config_hash
from ..evaluate.io import concat_arrays as merge_arrays  # noqa: F401 - the bench's name for it
from .store import BenchStoreError, ShardRef, Store, damaged_message, sha256_file, target_keys, write_json_atomic

METRIC_KEYS = ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique",
               "novelty", "n_molecules", "n_atoms", "dataset", "protocol", "stomax_version")
RATE_KEYS = ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique", "novelty")


def score(arrays: dict, *, dataset: str, protocol: str, reference_smiles=None, molecules=None) -> dict:
    """Metrics of the merged ``arrays``; ``molecules=(sdf, png, n)`` also writes them out."""
    try:
        from ..evaluate import evaluate
    except ImportError as exc:  # pragma: no cover - the evaluator ships with stomax
        raise BenchStoreError(f"the shared evaluator stomax.evaluate cannot be imported: {exc}") from exc
    rep = evaluate(arrays["positions"], arrays["atom_types"], arrays["node_mask"], dataset=dataset,
                   protocol=protocol, reference_smiles=reference_smiles)
    if molecules is not None:
        write_molecules(rep, arrays, *molecules)
    m = dict(rep.metrics)
    return {k: m.get(k) for k in METRIC_KEYS}


def write_molecules(rep, arrays: dict, sdf, png, n_png: int) -> None:
    """The row's molecules as an SDF (evaluator's bonds and verdicts) and a PNG grid."""
    from ..evaluate.export import write_png, write_sdf

    args = (rep, arrays["positions"], arrays["atom_types"], arrays["node_mask"])
    targets = {f"stomax_{k}": arrays[k] for k in target_keys(arrays)}  # a conditional model's
    try:
        write_sdf(sdf, *args, properties=targets)
        if n_png:
            write_png(png, *args, n=n_png)
    except OSError as exc:
        raise BenchStoreError(f"cannot write the molecules of a row to {sdf.parent}: {exc}") from exc


def _std(values) -> float | None:
    vals = [v for v in values if v is not None]
    if len(vals) < 2:
        return None
    return float(np.std(vals, ddof=1))


def evaluate_cell(store: Store, refs: Sequence[ShardRef], *, dataset: str, protocol: str,
                  reference_smiles=None, reference_id: str | None = None,
                  allow_partial: bool = True, run_hash: str | None = None,
                  molecules: tuple | None = None, property_mae=None) -> dict:
    """Score the finished shards among ``refs`` (one cell).  Returns ``{"metrics", "per_seed",
    "std", "n", "n_expected", "complete", "sampling_seconds", "env", "model_info", "nfe",
    "nfe_values"}`` (``nfe``: the network calls per chain the shards' manifests record, None when
    none does; ``nfe_values``: every value recorded, when they differ).
    ``molecules=(sdf path, png path, n drawn)`` also writes the cell's molecules (rewritten
    whenever the scores are, and when a file is missing).  ``property_mae``: a
    :class:`stomax.conditional.PropertyMAE` (the result's ``property_mae``)."""
    done = [r for r in refs if store.is_done(r, run_hash)]  # shards of another run never count
    complete = len(done) == len(refs)
    n_expected = sum(r.count for r in refs)
    if not done or (not complete and not allow_partial):
        return {"metrics": None, "per_seed": {}, "std": {}, "n": 0, "n_expected": n_expected,
                "complete": False, "sampling_seconds": 0.0, "env": None, "model_info": None,
                "nfe": None, "nfe_values": None}
    manifests = [store.manifest(r) for r in done]
    nfe = recorded_nfe(manifests)
    for r, m in zip(done, manifests):  # also guards the cached scores below
        npz, _ = store.paths(r)
        if sha256_file(npz) != m.get("samples_sha256"):
            raise BenchStoreError(damaged_message(npz))
    cache_key = config_hash({"shas": [m["samples_sha256"] for m in manifests], "dataset": dataset,
                             "protocol": protocol, "reference": reference_id,
                             "version": _version(), **({"classifier": property_mae.id} if property_mae else {})})
    cache = store.shard_dir(refs[0].row_key) / "metrics.json"
    cached = _cached(cache, cache_key, "result")
    if cached is not None and (molecules is None or (molecules[0].exists()
                                                     and (not molecules[2] or molecules[1].exists()))):
        return {**cached, **nfe}
    by_seed: dict[int, list[dict]] = {}
    for r in done:
        arrays, _ = store.load_shard(r, verify=False)
        by_seed.setdefault(r.seed, []).append((r.first_index, arrays))
    seeds = sorted(by_seed)
    merged_parts = []
    per_seed = {}
    for s in seeds:
        parts = [a for _, a in sorted(by_seed[s], key=lambda x: x[0])]
        merged_parts.extend(parts)
        if len(seeds) > 1:
            per_seed[str(s)] = score(merge_arrays(parts), dataset=dataset, protocol=protocol,
                                     reference_smiles=reference_smiles)
    merged = merge_arrays(merged_parts)
    metrics = score(merged, dataset=dataset, protocol=protocol,
                    reference_smiles=reference_smiles, molecules=molecules)
    std = {k: _std([per_seed[s].get(k) for s in per_seed]) for k in RATE_KEYS} if per_seed else {}
    result = {"metrics": metrics, "per_seed": per_seed, "std": std,
              "n": sum(r.count for r in done), "n_expected": n_expected, "complete": complete,
              "sampling_seconds": round(sum(m["timing"]["seconds"] for m in manifests), 3),
              "env": manifests[0].get("env"), "model_info": manifests[0].get("model_info")}
    if property_mae is not None:
        result["property_mae"] = property_mae(merged)
    write_json_atomic(cache, {"cache_key": cache_key, "result": result})
    return {**result, **nfe}


def recorded_nfe(manifests: Sequence[dict]) -> dict:
    """``{"nfe", "nfe_values"}`` of a cell's shard manifests: the network calls per chain they
    record (the largest, with every distinct value in ``nfe_values`` when they differ)."""
    values = sorted({int(m["nfe"]) for m in manifests if m.get("nfe") is not None})
    return {"nfe": values[-1] if values else None, "nfe_values": values if len(values) > 1 else None}


def _cached(path, key: str, field: str):
    """``path``'s ``field`` if it was written for ``key`` (a cache file), else None."""
    try:
        cached = json.loads(path.read_text())
        return cached[field] if cached.get("cache_key") == key else None
    except (OSError, ValueError, KeyError, AttributeError):
        return None


def _version() -> str:
    import stomax

    return stomax.__version__


def training_sample_row(store: Store, dataset: str, n: int, *, protocol: str, seed: int = 0) -> dict | None:
    """The paper's "Data" row: the same metrics on ``n`` random training molecules (QM9 only;
    None when the dataset is not available here).  Cached in ``OUT/data_row.json``."""
    if dataset != "qm9":
        return None
    cache = store.root / "data_row.json"
    key = config_hash({"dataset": dataset, "n": n, "protocol": protocol, "seed": seed, "version": _version()})
    cached = _cached(cache, key, "row")
    if cached is not None:
        return cached
    try:
        from ..data.qm9 import load_split

        d = load_split("train")
    except Exception:  # noqa: BLE001 - the data row is optional
        return None
    total = len(d["positions"])
    idx = np.sort(np.random.default_rng(seed).choice(total, size=min(n, total), replace=False))
    arrays = {k: d[k][idx] for k in ("positions", "atom_types", "node_mask")}
    metrics = score(arrays, dataset=dataset, protocol=protocol)
    row = {"label": "Data", "source": f"{dataset} train split, {len(idx)} random molecules (seed {seed})",
           **metrics}
    write_json_atomic(cache, {"cache_key": key, "row": row})
    return row


def classifier_lower_bound(store: Store, scorer, n: int, seed: int = 0) -> dict:
    """The Data row's property MAE: ``scorer``'s classifier on ``n`` real molecules (EDM's
    "L-bound"; :meth:`stomax.conditional.PropertyMAE.lower_bound`).  Cached in
    ``OUT/classifier_bound.json``."""
    cache = store.root / "classifier_bound.json"
    key = config_hash({"classifier": scorer.id, "n": n, "seed": seed, "version": _version()})
    cached = _cached(cache, key, "bound")
    if cached is not None:
        return cached
    bound = scorer.lower_bound(n, seed)
    write_json_atomic(cache, {"cache_key": key, "bound": bound})
    return bound
