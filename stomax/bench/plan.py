"""What a bench run is: the model, the cells, seeds and sizes (:class:`BenchPlan`), its hash,
and the list of shards (tasks) it needs.

Shard boundaries are global molecule indices: shard ``k`` of a (cell, seed) holds molecules
``[k * shard_size, min((k + 1) * shard_size, n_samples))``.  Adapters draw every molecule's
noise from ``(seed, global index)``, so neither the shard size, the batch size, nor the number
of workers changes which numbers a molecule draws.  Shard and batch size decide which molecules
share a network call, and a different batch changes positions by float round-off that a long
chain amplifies, so both are part of the configuration hash (with the model + checkpoint, cells,
seeds, n_samples and dataset); the executor, the number of workers and the device are not.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from .grid import DEFAULT_SPACING, BenchConfigError, Cell, canonical, config_hash
from .store import ShardRef

DEFAULT_SHARD_SIZE = 100


@dataclass(frozen=True)
class ModelSpec:
    """``--model embedded`` or ``--model edm:PATH`` (+ ``--checkout``)."""

    adapter: str
    path: str | None = None
    checkout: str | None = None

    @property
    def label(self) -> str:
        if self.path is None:
            return self.adapter
        return f"{self.adapter}:{Path(self.path).name}"

    def as_dict(self) -> dict:
        return {"adapter": self.adapter, "path": self.path, "checkout": self.checkout}


def parse_model(text: str, checkout: str | None = None) -> ModelSpec:
    """Parse ``--model NAME[:PATH]``: NAME is a registered adapter, PATH its model directory or
    checkpoint (a relative PATH is looked up in the current folder, then in the checkout); the
    checkout defaults to ``STOMAX_<NAME>_REPO``."""
    from ..plugins import adapters

    text = (text or "embedded").strip()
    name, sep, path = text.partition(":")
    name = name.strip().lower()
    if not name:
        raise BenchConfigError(f"--model {text!r}: expected embedded or NAME:PATH")
    table = adapters()
    if name not in table:
        raise BenchConfigError(f"--model {text!r}: no adapter named {name!r}; registered adapters: "
                               f"{', '.join(sorted(table))} (`stomax adapters` lists them)")
    upstream = bool(table[name].module_file)  # models that come from an upstream checkout
    if upstream and not path:
        raise BenchConfigError(
            f"--model {name} needs the model directory: --model {name}:PATH, PATH being the "
            f"upstream output directory with the trained weights (and --checkout DIR or "
            f"STOMAX_{name.upper()}_REPO for the repository root)")
    if checkout is None and upstream:
        checkout = os.environ.get(f"STOMAX_{name.upper()}_REPO") or None
    if checkout is not None:
        checkout = str(Path(checkout).expanduser().resolve())
        if not Path(checkout).is_dir():
            raise BenchConfigError(f"--checkout {checkout} is not a directory")
    resolved = None
    if path:
        p = Path(path).expanduser()
        cands = [p] if p.is_absolute() else [Path.cwd() / p] + ([Path(checkout) / p] if checkout else [])
        found = next((c for c in cands if c.exists()), None)
        if found is None:
            raise BenchConfigError(f"--model {text!r}: {path} does not exist (looked in "
                                   f"{' and '.join(str(c.parent.resolve()) for c in cands)})")
        resolved = str(found.resolve())
    return ModelSpec(name, resolved, checkout)


def unique_labels(specs: list[ModelSpec]) -> list[str]:
    """Row labels of the models: ``embedded``, ``edm:<dir name>``; repeats get ``#2``, ``#3``."""
    labels, seen = [], {}
    for m in specs:
        lab = m.label
        seen[lab] = seen.get(lab, 0) + 1
        labels.append(lab if seen[lab] == 1 else f"{lab}#{seen[lab]}")
    return labels


@dataclass
class BenchPlan:
    """Models x cells x seeds x chunks.  ``cells`` are the sampler cells of the grid; every
    model gets all of them (a row is a (model, cell) pair, keyed by :meth:`row_key`)."""

    models: list[ModelSpec]
    cells: list[Cell]
    seeds: list[int]
    n_samples: int
    dataset: str = "qm9"
    shard_size: int = DEFAULT_SHARD_SIZE
    #: molecules per network call: which molecules share a batch, so part of the configuration
    #: (a batch of another size changes positions by round-off, which a long chain amplifies)
    batch_size: int = 100
    #: adapter.describe_model(model) of each model, by model label
    model_infos: dict = field(default_factory=dict)
    #: the configuration and row keys as recorded in an existing bench.json (reports reuse them)
    recorded_config: dict | None = None
    recorded_keys: dict | None = None

    def __post_init__(self):
        if self.n_samples < 1:
            raise BenchConfigError(f"--n-samples must be >= 1, got {self.n_samples}")
        if self.shard_size < 1:
            raise BenchConfigError(f"--shard-size must be >= 1, got {self.shard_size}")
        if not self.cells:
            raise BenchConfigError("the grid has no cells")
        if not self.seeds:
            raise BenchConfigError("no seeds")
        if not self.models:
            raise BenchConfigError("no --model")
        self.labels = unique_labels(self.models)

    # ----------------------------------------------------------------- identity
    def model_entry(self, i: int) -> dict:
        return {**self.models[i].as_dict(), "label": self.labels[i],
                "info": self.model_infos.get(self.labels[i], {})}

    def config(self) -> dict:
        """The hashed configuration (JSON)."""
        if self.recorded_config is not None:
            return self.recorded_config
        return canonical({
            "models": [self.model_entry(i) for i in range(len(self.models))],
            "cells": [c.spec() for c in self.cells],
            "seeds": list(self.seeds),
            "n_samples": int(self.n_samples),
            "shard_size": int(self.shard_size),
            "batch_size": int(self.batch_size),
            "dataset": self.dataset,
        })

    def run_hash(self) -> str:
        return config_hash(self.config())

    def row_key(self, model_label: str, cell: Cell) -> str:
        """Directory name of a row's shards: a hash of the model (spec + checkpoint) and the cell."""
        if self.recorded_keys is not None:
            return self.recorded_keys[(model_label, cell.key())]
        i = self.labels.index(model_label)
        return config_hash({"model": self.model_entry(i), "cell": cell.key()}, 12)

    def rows(self) -> list[tuple[int, Cell, str]]:
        """(model index, cell, row key) of every table row, models first, then the grid order."""
        return [(i, c, self.row_key(lab, c)) for i, lab in enumerate(self.labels) for c in self.cells]

    # ----------------------------------------------------------------- shards
    def chunks(self) -> list[tuple[int, int]]:
        return [(a, min(self.shard_size, self.n_samples - a))
                for a in range(0, self.n_samples, self.shard_size)]

    def shards_of_key(self, key: str) -> list[ShardRef]:
        return [ShardRef(key, s, a, n) for s in self.seeds for a, n in self.chunks()]

    def record(self) -> dict:
        """What ``bench.json`` stores: the configuration plus what the report needs to rebuild
        the rows without loading any model."""
        return {"config": self.config(),
                "rows": [{"key": key, "model": self.labels[i], "cell_key": c.key(), "sampler": c.sampler,
                          "params": canonical(c.params), "steps": c.steps, "spacing": c.spacing,
                          "nfe_target": c.nfe_target, "label": c.label()}
                         for i, c, key in self.rows()]}


def plan_from_record(record: dict) -> BenchPlan:
    """Rebuild the plan of an existing run from its ``bench.json`` (for ``stomax bench report``)."""
    conf = record["config"]
    models = [ModelSpec(m["adapter"], m.get("path"), m.get("checkout")) for m in conf["models"]]
    cells, seen = [], set()
    for r in record["rows"]:
        if r["cell_key"] not in seen:
            seen.add(r["cell_key"])
            cells.append(Cell(r["sampler"], r.get("params") or {}, r.get("steps"), stored_key=r["cell_key"],
                              spacing=r.get("spacing") or DEFAULT_SPACING, nfe_target=r.get("nfe_target")))
    plan = BenchPlan(models=models, cells=cells, seeds=[int(s) for s in conf["seeds"]],
                     n_samples=int(conf["n_samples"]), dataset=conf.get("dataset", "qm9"),
                     shard_size=int(conf["shard_size"]), batch_size=int(conf.get("batch_size", 100)),
                     model_infos={m["label"]: m.get("info") or {} for m in conf["models"]},
                     recorded_config=conf,
                     recorded_keys={(r["model"], r["cell_key"]): r["key"] for r in record["rows"]})
    plan.labels = [m["label"] for m in conf["models"]]
    return plan


def steps_label(steps: int | None) -> str:
    return "native" if steps is None else str(steps)
