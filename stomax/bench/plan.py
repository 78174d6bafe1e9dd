"""What a bench run is: the model, the cells, seeds and sizes (:class:`BenchPlan`), its hash,
and the list of shards (tasks) it needs.

Shard boundaries are global molecule indices: shard ``k`` of a (cell, seed) holds molecules
``[k * shard_size, min((k + 1) * shard_size, n_samples))``.  Adapters draw every molecule's
noise from ``(seed, global index)``, so neither the shard size, the batch size, nor the number
of workers changes a molecule.  The configuration hash covers exactly what changes samples or
their layout on disk (model + checkpoint, cells, seeds, n_samples, shard size, dataset), not how
they are computed (batch size, executor, device).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from .grid import BenchConfigError, Cell, canonical, config_hash
from .store import ShardRef

#: adapters whose models come from an upstream checkout (``--model NAME:PATH``)
UPSTREAM_ADAPTERS = ("edm", "unigem", "geobfn")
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
    """Parse ``--model``; the checkout defaults to ``STOMAX_<NAME>_REPO``."""
    text = (text or "embedded").strip()
    name, sep, path = text.partition(":")
    name = name.strip().lower()
    if not name:
        raise BenchConfigError(f"--model {text!r}: expected embedded or NAME:PATH")
    if name in UPSTREAM_ADAPTERS and not path:
        raise BenchConfigError(
            f"--model {name} needs the model directory: --model {name}:PATH, PATH being the "
            f"upstream output directory with the trained weights (and --checkout DIR or "
            f"STOMAX_{name.upper()}_REPO for the repository root)")
    resolved = str(Path(path).expanduser().resolve()) if path else None
    if resolved is not None and not Path(resolved).exists():
        raise BenchConfigError(f"--model {text!r}: {resolved} does not exist")
    if checkout is None and name != "embedded":
        checkout = os.environ.get(f"STOMAX_{name.upper()}_REPO") or None
    if checkout is not None:
        checkout = str(Path(checkout).expanduser().resolve())
        if not Path(checkout).is_dir():
            raise BenchConfigError(f"--checkout {checkout} is not a directory")
    return ModelSpec(name, resolved, checkout)


@dataclass
class BenchPlan:
    model: ModelSpec
    cells: list[Cell]
    seeds: list[int]
    n_samples: int
    dataset: str = "qm9"
    shard_size: int = DEFAULT_SHARD_SIZE
    model_info: dict = field(default_factory=dict)  # adapter.describe_model(model)
    #: the configuration as recorded in an existing bench.json (reports use it verbatim)
    recorded_config: dict | None = None

    def __post_init__(self):
        if self.n_samples < 1:
            raise BenchConfigError(f"--n-samples must be >= 1, got {self.n_samples}")
        if self.shard_size < 1:
            raise BenchConfigError(f"--shard-size must be >= 1, got {self.shard_size}")
        if not self.cells:
            raise BenchConfigError("the grid has no cells")
        if not self.seeds:
            raise BenchConfigError("no seeds")

    def config(self) -> dict:
        """The hashed configuration (JSON)."""
        if self.recorded_config is not None:
            return self.recorded_config
        return canonical({
            "model": {**self.model.as_dict(), "info": self.model_info},
            "cells": [c.spec() for c in self.cells],
            "seeds": list(self.seeds),
            "n_samples": int(self.n_samples),
            "shard_size": int(self.shard_size),
            "dataset": self.dataset,
        })

    def run_hash(self) -> str:
        return config_hash(self.config())

    def cell_by_key(self) -> dict[str, Cell]:
        return {c.key(): c for c in self.cells}

    def chunks(self) -> list[tuple[int, int]]:
        return [(a, min(self.shard_size, self.n_samples - a))
                for a in range(0, self.n_samples, self.shard_size)]

    def shards(self, cell: Cell | None = None) -> list[ShardRef]:
        cells = self.cells if cell is None else [cell]
        return [r for c in cells for r in self.shards_of_key(c.key())]

    def shards_of_key(self, key: str) -> list[ShardRef]:
        return [ShardRef(key, s, a, n) for s in self.seeds for a, n in self.chunks()]

    def record(self) -> dict:
        """What ``bench.json`` stores: the configuration plus what the report needs to rebuild
        the cells without the model."""
        return {"config": self.config(),
                "cells": [{"key": c.key(), "sampler": c.sampler, "params": canonical(c.params),
                           "steps": c.steps, "label": c.label()} for c in self.cells]}


def cells_from_record(record: dict) -> list[Cell]:
    return [Cell(c["sampler"], c.get("params") or {}, c.get("steps"), stored_key=c["key"])
            for c in record["cells"]]


def plan_from_record(record: dict) -> BenchPlan:
    """Rebuild the plan of an existing run from its ``bench.json`` (for ``stomax bench report``)."""
    conf = record["config"]
    m = conf["model"]
    return BenchPlan(model=ModelSpec(m["adapter"], m.get("path"), m.get("checkout")),
                     cells=cells_from_record(record), seeds=[int(s) for s in conf["seeds"]],
                     n_samples=int(conf["n_samples"]), dataset=conf.get("dataset", "qm9"),
                     shard_size=int(conf["shard_size"]), model_info=m.get("info") or {},
                     recorded_config=conf)


def steps_label(steps: int | None) -> str:
    return "native" if steps is None else str(steps)
