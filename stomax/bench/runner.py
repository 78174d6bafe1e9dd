"""``run_bench`` and ``render_report``: the bench end to end (plan -> shards -> merge -> score ->
tables and figure), used by the command line and callable from Python."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from .evaluation import data_row as evaluation_data_row
from .evaluation import evaluate_cell
from .executors import EXECUTORS, import_ray, run_local, run_ray
from .grid import BenchConfigError, expand, parse_param, parse_samplers, parse_seeds, parse_steps
from .plan import DEFAULT_SHARD_SIZE, BenchPlan, parse_model, plan_from_record
from .plots import draw_interpolation
from .report import build_rows, header, write_reports
from .store import BenchStoreError, Store
from .worker import load_plugins, set_threads

#: the out-of-the-box run: the embedded model, a few minutes on 2 CPU cores
DEFAULT_SAMPLERS = "default,stomax,ddim"
DEFAULT_N_SAMPLES = 100
DEFAULT_STEPS = "50"
DEFAULT_BATCH_SIZE = 100


def _reference(novelty: bool, dataset: str):
    if not novelty:
        return None, None
    if dataset != "qm9":
        raise BenchConfigError("--novelty needs the training SMILES; they are built in for qm9 only")
    from ..data.qm9 import train_smiles

    return train_smiles(), "qm9-train"


def run_bench(*, model: str = "embedded", checkout: str | None = None,
              samplers: str | Sequence[str] = DEFAULT_SAMPLERS, params: Sequence[str] = (),
              steps: str | Sequence = DEFAULT_STEPS, n_samples: int = DEFAULT_N_SAMPLES,
              seeds: str | Sequence[int] = "0", batch_size: int = DEFAULT_BATCH_SIZE,
              shard_size: int | None = None, out: str | Path | None = None,
              dataset: str | None = None, protocol: str = "edm", executor: str = "local",
              device: str = "cpu", plugins: Sequence[str] = (), ray_address: str | None = None,
              ray_num_cpus: int | None = None, threads: int | None = 1,
              novelty: bool = False, data_row: bool = True,
              progress: bool = True, echo: Callable[[str], None] = print) -> dict:
    """Run (or resume) a bench and write its reports.  Returns ``{"out", "rows", "markdown",
    "figures", "sampled", "reused"}``."""
    if executor not in EXECUTORS:
        raise BenchConfigError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "ray":
        import_ray()  # fail early, with the install hint
    if batch_size < 1:
        raise BenchConfigError(f"--batch-size must be >= 1, got {batch_size}")
    load_plugins(plugins)
    set_threads(threads, device)
    cells = expand(parse_samplers(samplers), [parse_param(p) for p in params], parse_steps(steps))
    seed_list = parse_seeds(seeds)
    mspec = parse_model(model, checkout)

    from ..plugins import get_adapter

    adapter = get_adapter(mspec.adapter)
    # the driver loads the model once: to describe it (checkpoint hash, commit) and, locally, to sample
    model_obj = adapter.load_model(mspec.path, mspec.checkout, "cpu" if executor == "ray" else device)
    from .grid import canonical

    info = canonical(adapter.describe_model(model_obj) or {})
    dataset = dataset or info.get("dataset") or "qm9"

    out_dir = Path(out) if out is not None else None
    existing = Store(out_dir).read_run() if out_dir is not None else None
    if shard_size is None:
        shard_size = int(existing["config"]["shard_size"]) if existing else DEFAULT_SHARD_SIZE
    plan = BenchPlan(model=mspec, cells=cells, seeds=seed_list, n_samples=int(n_samples),
                     dataset=dataset, shard_size=int(shard_size), model_info=info)
    run_hash = plan.run_hash()
    if out_dir is None:
        out_dir = Path("stomax-bench") / f"{mspec.adapter}-{run_hash[:10]}"
    store = Store(out_dir)
    store.claim(plan.record(), run_hash)
    store.clean_temporaries()

    labels = {c.key(): c.label() for c in cells}
    todo, reused = [], 0
    for c in cells:
        for ref in plan.shards(c):
            if store.is_done(ref, run_hash):
                reused += 1
                continue
            todo.append({"ref": ref.as_dict(), "cell": {"sampler": c.sampler, "params": c.params, "steps": c.steps},
                         "run_hash": run_hash, "model": mspec.as_dict(), "model_info": info,
                         "out": str(store.root.resolve()), "batch_size": int(batch_size), "device": device,
                         "threads": threads})
    total = len(todo) + reused
    echo(f"stomax bench: {len(cells)} cell(s) x {len(seed_list)} seed(s) x {n_samples} molecules "
         f"-> {total} shard(s) in {store.root} ({reused} already done, {len(todo)} to sample; "
         f"executor {executor})")
    if todo:
        if executor == "local":
            run_local(todo, adapter, model_obj, progress=progress, labels=labels)
        else:
            del model_obj
            run_ray(todo, plugins=list(plugins), address=ray_address, num_cpus=ray_num_cpus,
                    progress=progress)
    result = render_report(store.root, protocol=protocol, novelty=novelty, data_row=data_row,
                           progress=progress, echo=echo)
    result.update(sampled=len(todo), reused=reused)
    return result


def render_report(out: str | Path, *, protocol: str = "edm", novelty: bool = False,
                  data_row: bool = True, plugins: Sequence[str] = (), progress: bool = True,
                  echo: Callable[[str], None] = print) -> dict:
    """Score the shards in ``out`` (merged per cell) and (re)write results.{json,md,csv} and the
    interpolation figure.  Needs no model: only ``bench.json`` and the shards."""
    load_plugins(plugins)
    store = Store(out)
    record = store.read_run()
    if record is None:
        raise BenchStoreError(f"{store.root} holds no bench run (no {store.run_file.name}); "
                              "run `stomax bench --out DIR ...` first")
    plan = plan_from_record(record)
    run_hash = record["run_hash"]
    labels = {c["key"]: c["label"] for c in record["cells"]}
    reference, ref_id = _reference(novelty, plan.dataset)
    from tqdm.auto import tqdm

    evaluated = {}
    for cell in tqdm(plan.cells, desc="scoring", unit="cell", disable=not progress, dynamic_ncols=True):
        key = cell.key()
        evaluated[key] = evaluate_cell(store, plan.shards_of_key(key), dataset=plan.dataset,
                                       protocol=protocol, reference_smiles=reference, reference_id=ref_id,
                                       run_hash=run_hash)
    rows = build_rows(plan, store, evaluated, labels, run_hash)
    title = header(plan, rows, protocol)
    figures = draw_interpolation(rows, store.root, title=f"{plan.dataset.upper()}, {plan.model.label}")
    data = (evaluation_data_row(store, plan.dataset, plan.n_samples * len(plan.seeds), protocol=protocol)
            if data_row else None)
    rep = write_reports(store, plan, rows, run_hash=run_hash, protocol=protocol, figures=figures,
                        data=data)
    echo(rep["markdown"])
    for f in figures:
        echo(f"figure: {store.root / f}")
    echo(f"results: {store.root / 'results.md'}, results.csv, results.json")
    return {"out": store.root, "rows": rows, "markdown": rep["markdown"], "figures": figures,
            "json": rep["json"]}
