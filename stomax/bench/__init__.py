"""``stomax bench``: the paper's tables and figure for any model, from resumable shards.

Modules, one job each: :mod:`~stomax.bench.grid` (sampler/parameter grid, config hashing),
:mod:`~stomax.bench.plan` (model spec, cells, shard boundaries), :mod:`~stomax.bench.store`
(atomic shard files and manifests), :mod:`~stomax.bench.worker` (sample one shard),
:mod:`~stomax.bench.executors` (local, ray), :mod:`~stomax.bench.evaluation` (merge + score),
:mod:`~stomax.bench.report` (md / csv / json), :mod:`~stomax.bench.plots` (Fig. 1),
:mod:`~stomax.bench.runner` (end to end) and :mod:`~stomax.bench.cli` (``bench_command``).

>>> from stomax.bench import run_bench
>>> run_bench(samplers="default,stomax", n_samples=100, steps="50", out="bench")  # doctest: +SKIP
"""
from __future__ import annotations


def run_bench(**kwargs):
    from .runner import run_bench as _run

    return _run(**kwargs)


def render_report(out, **kwargs):
    from .runner import render_report as _render

    return _render(out, **kwargs)


__all__ = ["run_bench", "render_report"]
