"""``run_bench`` and ``render_report``: the bench end to end (plan -> shards -> merge -> score ->
tables and figure), used by the command line and callable from Python."""
from __future__ import annotations

import contextlib
import io
import os
import shlex
import tempfile
from pathlib import Path
from typing import Callable, Sequence

from .._log import upstream_output
from ..errors import StomaxError
from .evaluation import classifier_lower_bound, training_sample_row
from .evaluation import evaluate_cell
from .executors import (EXECUTORS, RAY_TIMEOUT, BenchRayError, RayFailure, default_workers, import_ray,
                        ray_session, run_local, run_ray)
from .grid import (AUTO_SPACING, BenchConfigError, cells_for_nfe, expand, parse_nfe, parse_param,
                   parse_samplers, parse_seeds, parse_spacings, parse_steps)
from .plan import DEFAULT_SHARD_SIZE, BenchPlan, parse_model, plan_from_record, unique_labels
from .plots import draw_interpolation, draw_nfe
from .report import build_rows, write_reports
from .store import BenchStoreError, Store
from .worker import load_plugins, set_threads, spacing_kwargs

#: the out-of-the-box run is the paper's comparison: the embedded model on its native 1000-step
#: grid, default vs StoMax vs DDIM, sized to finish in under 5 minutes on 2 CPU cores
DEFAULT_SAMPLERS = "default,stomax,ddim"
DEFAULT_N_SAMPLES = 40
DEFAULT_STEPS = "native"
DEFAULT_BATCH_SIZE = 100
#: the Data row scores at least this many training molecules (about a second): its sampling
#: noise stays well below the rows' (the paper's Data row is the whole set)
DATA_ROW_MOLECULES = 5000
#: each row's molecules go to OUT/molecules/<row name>.sdf, the first MOLECULES_DRAWN to a PNG
MOLECULES_DIR = "molecules"
#: what upstream code printed while the models were loaded
UPSTREAM_LOG = "bench.log"
MOLECULES_DRAWN = 24


def _reference(novelty: bool, dataset: str):
    if not novelty:
        return None, None
    if dataset != "qm9":
        raise BenchConfigError("--novelty needs the training SMILES; they are built in for qm9 only")
    from ..data.qm9 import train_smiles

    return train_smiles(), "qm9-train"


def checkout_for(model: str, checkout) -> str | None:
    """``--checkout DIR`` (every upstream model) or ``--checkout NAME=DIR`` (repeatable)."""
    if not checkout:
        return None
    items = [checkout] if isinstance(checkout, str) else list(checkout)
    name = model.partition(":")[0].strip().lower()
    plain = [c for c in items if "=" not in c]
    named = dict(c.split("=", 1) for c in items if "=" in c)
    if name in named:
        return named[name]
    if name == "embedded":
        return None
    return plain[-1] if plain else None


def run_bench(*, model: str | Sequence[str] = "embedded", checkout: str | Sequence[str] | None = None,
              samplers: str | Sequence[str] = DEFAULT_SAMPLERS, params: Sequence[str] = (),
              steps: str | Sequence | None = None, nfe: str | Sequence[int] | None = None,
              spacing: str | Sequence[str] = AUTO_SPACING, n_samples: int = DEFAULT_N_SAMPLES,
              seeds: str | Sequence[int] = "0", batch_size: int = DEFAULT_BATCH_SIZE,
              shard_size: int | None = None, out: str | Path | None = None,
              dataset: str | None = None, protocol: str = "edm", executor: str = "local",
              device: str = "cpu", plugins: Sequence[str] = (), ray_address: str | None = None,
              ray_num_cpus: int | None = None, ray_timeout: float = RAY_TIMEOUT, threads: int | None = 1,
              workers: int | None = 1,
              novelty: bool = False, data_row: bool = True, molecules: int = MOLECULES_DRAWN,
              classifier: str | Path | None = None,
              progress: bool = True, echo: Callable[[str], None] = print,
              command: Sequence[str] | None = None) -> dict:
    """Run (or resume) a bench and write its reports.  Returns ``{"out", "rows", "markdown",
    "figures", "sampled", "reused"}``.  ``molecules``: write ``OUT/molecules/<row>.sdf`` and a
    PNG of the first ``molecules`` molecules per row (0: the SDF only, None: neither).
    ``classifier``: a property classifier directory (EDM's ``qm9/property_prediction``): the
    table gets ``MAE(<property>)`` for a conditional model's rows.  ``command``: the command
    line that started the run (without ``--out``), quoted back as the command that resumes
    when Ray fails under it.  ``workers``: worker processes of the local executor (0 or None:
    one per core available, one on a GPU); the samples do not depend on it.
    ``steps`` (default: the model's native grid) and ``nfe`` (network calls per chain, each
    sampler at the step count that spends them) are exclusive; ``spacing``: uniform, logsnr,
    karras or auto (each sampler's own: uniform for the family, logsnr for the solvers), or a
    comma list of them."""
    if executor not in EXECUTORS:
        raise BenchConfigError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if batch_size < 1:
        raise BenchConfigError(f"--batch-size must be >= 1, got {batch_size}")
    if executor == "ray":
        import_ray()  # fail early, with the install hint
    load_plugins(plugins)
    nfe_list = parse_nfe(nfe)
    if nfe_list is not None and steps is not None:
        raise BenchConfigError("--nfe and --steps are exclusive: --nfe N gives each sampler the steps "
                               "that spend N network calls; give one of them")
    cells = expand(parse_samplers(samplers), [parse_param(p) for p in params], parse_steps(steps),
                   parse_spacings(spacing))
    seed_list = parse_seeds(seeds)
    with contextlib.ExitStack() as session:
        if executor == "ray":  # joined (or refused) before any model loads or --out is written
            session.enter_context(ray_session(ray_address, ray_num_cpus, echo=echo))
        n_todo, reused, root = _plan_and_sample(
            model=model, checkout=checkout, cells=cells, nfe_list=nfe_list, seed_list=seed_list,
            n_samples=n_samples, batch_size=batch_size, shard_size=shard_size, out=out, dataset=dataset,
            executor=executor, device=device, plugins=plugins, ray_timeout=ray_timeout, threads=threads,
            workers=workers, progress=progress, echo=echo, command=command)
    result = render_report(root, protocol=protocol, novelty=novelty, data_row=data_row,
                           molecules=molecules, classifier=classifier, progress=progress, echo=echo)
    result.update(sampled=n_todo, reused=reused)
    return result


def _plan_and_sample(*, model, checkout, cells, nfe_list, seed_list, n_samples, batch_size, shard_size, out,
                     dataset, executor, device, plugins, ray_timeout, threads, workers, progress, echo,
                     command) -> tuple[int, int, Path]:
    """Load the models, plan the shards, claim ``out`` and sample what is not done yet;
    returns (shards sampled, shards reused, the output directory)."""
    set_threads(threads, device)
    specs = [parse_model(m, checkout_for(m, checkout)) for m in ([model] if isinstance(model, str) else model)]
    if not specs:
        raise BenchConfigError("no --model")

    from ..plugins import get_adapter
    from .grid import canonical

    # the driver loads every model once: to describe it (checkpoint hash, upstream commit) and,
    # with the local executor, to sample
    adapters, loaded, infos = [], [], {}
    labels = unique_labels(specs)
    # what upstream code prints while it is imported and built (EDM: its noise schedule, old
    # SyntaxWarnings) goes to a log, moved to OUT/bench.log once OUT is known
    upstream_log = io.StringIO()
    for spec, lab in zip(specs, labels):
        try:
            adapter = get_adapter(spec.adapter)
            with upstream_output(upstream_log, f"loading --model {lab}"):
                obj = adapter.load_model(spec.path, spec.checkout, "cpu" if executor == "ray" else device)
        except StomaxError as exc:
            hint = _log_hint(upstream_log)
            if hint:
                exc.args = (f"{exc.args[0] if exc.args else exc}{hint}", *exc.args[1:])
            raise
        except Exception as exc:  # noqa: BLE001 - a missing file, a bad checkout: say which model
            raise BenchConfigError(f"--model {lab}: adapter {spec.adapter!r} could not load the model "
                                   f"({spec.path or 'packaged weights'}): {type(exc).__name__}: {exc}"
                                   f"{_log_hint(upstream_log)}") from exc
        adapters.append(adapter)
        loaded.append(obj)
        infos[lab] = canonical(adapter.describe_model(obj) or {})
    upstream_text = upstream_log.getvalue()  # kept in memory until OUT is known
    for adapter in adapters:  # an adapter without spacing= is refused here, before any sampling
        for sp in dict.fromkeys(c.spacing for c in cells):
            spacing_kwargs(adapter, sp)
    if nfe_list is not None:
        finals = {lab: int(getattr(a, "final_calls", 1)) for a, lab in zip(adapters, labels)}
        if len(set(finals.values())) > 1:
            raise BenchConfigError("--nfe: the models make different numbers of network calls outside "
                                   f"their steps ({', '.join(f'{k}: {v}' for k, v in finals.items())}), so "
                                   "one budget means different step counts; bench them in separate runs")
        cells = cells_for_nfe(cells, nfe_list, next(iter(finals.values())))
    datasets = {infos[lab].get("dataset") or "qm9" for lab in labels}
    if dataset is None:
        if len(datasets) > 1:
            raise BenchConfigError(f"the models are trained on different datasets ({', '.join(sorted(datasets))}); "
                                   "bench them in separate runs")
        dataset = datasets.pop()
    else:
        for lab in labels:
            trained = infos[lab].get("dataset")
            if trained and _dataset_family(trained) != _dataset_family(dataset):
                raise BenchConfigError(
                    f"--dataset {dataset}: --model {lab} is trained on {trained}, so its molecules would be "
                    f"scored against the wrong dataset; leave out --dataset (the model's own is used) or "
                    f"bench a model trained on {dataset}")

    out_dir = Path(out) if out is not None else None
    existing = Store(out_dir).read_run() if out_dir is not None else None
    if shard_size is None:
        shard_size = int(existing["config"]["shard_size"]) if existing else DEFAULT_SHARD_SIZE
    plan = BenchPlan(models=specs, cells=cells, seeds=seed_list, n_samples=int(n_samples),
                     dataset=dataset, shard_size=int(shard_size), batch_size=int(batch_size), model_infos=infos)
    run_hash = plan.run_hash()
    if out_dir is None:
        out_dir = Path("stomax-bench") / f"{'+'.join(dict.fromkeys(m.adapter for m in specs))}-{run_hash[:10]}"
    store = Store(out_dir)
    with store.lock():
        store.claim(plan.record(), run_hash)
        n_tmp = store.clean_temporaries()
        if n_tmp:
            echo(f"removed {n_tmp} temporary file(s) an interrupted run left in {store.root}")
        _keep_upstream_log(upstream_text, store.root / UPSTREAM_LOG, echo)

        row_labels, todo, reused = {}, [[] for _ in specs], 0
        for i, c, key in plan.rows():
            row_labels[key] = (f"{plan.labels[i]} " if len(specs) > 1 else "") + c.label()
            for ref in plan.shards_of_key(key):
                why = store.damage(ref, run_hash)
                if why is not None:
                    moved = store.set_aside(ref)
                    echo(f"damaged shard {store.paths(ref)[0]}: {why}; set aside as "
                         f"{', '.join(p.name for p in moved)} and sampled again")
                if store.is_done(ref, run_hash):
                    reused += 1
                    continue
                todo[i].append({"ref": ref.as_dict(),
                                "cell": {"sampler": c.sampler, "params": c.params, "steps": c.steps,
                                         "spacing": c.spacing},
                                "run_hash": run_hash, "model": specs[i].as_dict(), "model_info": infos[plan.labels[i]],
                                "out": str(store.root.resolve()), "batch_size": int(batch_size),
                                "device": device, "threads": threads})
        n_todo = sum(map(len, todo))
        echo(f"stomax bench: {len(specs)} model(s) x {len(cells)} cell(s) x {len(seed_list)} seed(s) x "
             f"{n_samples} molecules -> {n_todo + reused} shard(s) in {store.root} ({reused} already done, "
             f"{n_todo} to sample; executor {executor})")
        if n_todo:
            if executor == "local":
                for adapter, obj, tasks in zip(adapters, loaded, todo):
                    if tasks:
                        run_local(tasks, adapter, obj, progress=progress, labels=row_labels,
                                  workers=workers or default_workers(device), plugins=list(plugins))
            else:
                del loaded
                try:
                    run_ray([t for tasks in todo for t in tasks], plugins=list(plugins), progress=progress,
                            timeout=ray_timeout)
                except RayFailure as exc:
                    refs = [ref for _, _, key in plan.rows() for ref in plan.shards_of_key(key)]
                    safe = sum(store.is_done(ref, run_hash) for ref in refs)
                    raise BenchRayError(f"{exc.what}; {safe} of {len(refs)} shard(s) are safe on disk in "
                                        f"{store.root}; resume with: {resume_command(command, store.root)}"
                                        ) from exc
    return n_todo, reused, store.root


def _dataset_family(name: str) -> str:
    """The evaluator a dataset name means: ``geom`` for GEOM-Drugs, ``qm9`` for QM9 and its
    halves (EDM's ``qm9_second_half``)."""
    return "geom" if "geom" in str(name).lower() else "qm9"


def resume_command(command: Sequence[str] | None, out: Path) -> str:
    """The command line that resumes a run in ``out``."""
    if not command:
        return f"the same stomax bench command with --out {shlex.quote(str(out))}"
    words = list(command)
    if "--out" not in words and not any(w.startswith("--out=") for w in words):
        words += ["--out", str(out)]
    return shlex.join(words)


def _property_mae(classifier, plan, store):
    """The ``--classifier DIR`` scorer, built with the code of the run's EDM-family checkout
    (else ``$STOMAX_EDM_REPO``); what its code prints goes to ``OUT/bench.log``."""
    from ..conditional import PropertyMAE

    checkout = next((m.checkout for m in plan.models if m.adapter in ("edm", "unigem") and m.checkout),
                    None) or os.environ.get("STOMAX_EDM_REPO") or None
    with upstream_output(store.root / UPSTREAM_LOG, f"loading --classifier {classifier}"):
        return PropertyMAE(checkout, classifier)


def _printed(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("--- ")]


def _log_hint(buffer: io.StringIO) -> str:
    """`` (what the upstream code printed: LOG)`` when upstream printed something before a failed
    load (written to a temporary file for the user), else ""."""
    text = buffer.getvalue()
    if not _printed(text):
        return ""
    fd, path = tempfile.mkstemp(prefix="stomax-bench-", suffix=".log")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    return f" (what the upstream code printed: {path})"


def _keep_upstream_log(text: str, dest: Path, echo) -> None:
    """Append what upstream printed while loading to ``OUT/bench.log``, and say so."""
    lines = _printed(text)
    if not lines:
        return
    with open(dest, "a", encoding="utf-8") as fh:
        fh.write(text)
    echo(f"upstream output while loading the model ({len(lines)} lines): {dest}")


def render_report(out: str | Path, *, protocol: str = "edm", novelty: bool = False,
                  data_row: bool = True, plugins: Sequence[str] = (), molecules: int | None = MOLECULES_DRAWN,
                  classifier: str | Path | None = None,
                  progress: bool = True, echo: Callable[[str], None] = print) -> dict:
    """Score the shards in ``out`` (merged per cell) and (re)write results.{json,md,csv} and the
    interpolation figure.  Needs no model: only ``bench.json`` and the shards (and, with
    ``classifier``, the EDM checkout its code comes from)."""
    load_plugins(plugins)
    store = Store(out)
    record = store.read_run()
    if record is None:
        raise BenchStoreError(f"{store.root} holds no bench run (no {store.run_file.name}); "
                              "run `stomax bench --out DIR ...` first")
    plan = plan_from_record(record)
    run_hash = record["run_hash"]
    labels = {r["key"]: r["label"] for r in record["rows"]}
    reference, ref_id = _reference(novelty, plan.dataset)
    scorer = _property_mae(classifier, plan, store) if classifier is not None else None
    from tqdm.auto import tqdm

    evaluated = {}
    for _, _, key in tqdm(plan.rows(), desc="scoring", unit="row", disable=not progress, dynamic_ncols=True):
        mols = None
        if molecules is not None:
            folder, name = store.root / MOLECULES_DIR, store.row_name(key) or key
            mols = (folder / f"{name}.sdf", folder / f"{name}.png", int(molecules))
        evaluated[key] = evaluate_cell(store, plan.shards_of_key(key), dataset=plan.dataset,
                                       protocol=protocol, reference_smiles=reference, reference_id=ref_id,
                                       run_hash=run_hash, molecules=mols, property_mae=scorer)
    rows = build_rows(plan, evaluated, labels, run_hash)
    figures = draw_interpolation(rows, store.root, title=plan.dataset.upper()) \
        + draw_nfe(rows, store.root, title=plan.dataset.upper())
    n_data = max(plan.n_samples * len(plan.seeds), DATA_ROW_MOLECULES)
    data = training_sample_row(store, plan.dataset, n_data, protocol=protocol) if data_row else None
    conditioned = any(scorer is not None and scorer.property in (info or {}).get("conditioning", ())
                      for info in plan.model_infos.values())
    if data is not None and conditioned:  # the classifier's MAE on real molecules: EDM's L-bound
        data = {**data, "property_mae": classifier_lower_bound(store, scorer, n_data)}
    rep = write_reports(store, plan, rows, run_hash=run_hash, protocol=protocol, figures=figures,
                        data=data)
    echo(rep["markdown"])
    for f in figures:
        echo(f"figure: {store.root / f}")
    if molecules is not None:
        echo(f"molecules: {store.root / MOLECULES_DIR}/<row>.sdf" + (" and .png" if molecules else ""))
    echo(f"results: {store.root / 'results.md'}, results.csv, results.json")
    return {"out": store.root, "rows": rows, "markdown": rep["markdown"], "figures": figures,
            "json": rep["json"]}
