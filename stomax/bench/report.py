"""Result rows and their renderings: ``results.json``, ``results.md``, ``results.csv`` and the
table printed to the terminal (the paper's layout: atom stab., mol stab., valid, V*U in %)."""
from __future__ import annotations

import csv
import io
from typing import Sequence

from ..errors import StomaxError
from .grid import DEFAULT_SPACING, Cell, canonical_json
from .plan import BenchPlan, steps_label
from .store import Store, utcnow, write_json_atomic, write_text_atomic

#: (column title, metric key) of the paper-style table
TABLE_COLUMNS = (("Atom stab. (%)", "atom_stability"), ("Mol stab. (%)", "mol_stability"),
                 ("Valid (%)", "validity"), ("V*U (%)", "valid_and_unique"))
CSV_METRICS = ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique",
               "novelty", "n_molecules", "n_atoms")


def hardware_label(env: dict | None) -> str:
    if not env:
        return "unknown hardware"
    if env.get("gpu"):
        return f"GPU {env['gpu']}"
    cpu = env.get("cpu") or env.get("machine") or "CPU"
    th, cores = env.get("torch_threads"), env.get("cpu_count")
    return f"CPU {cpu} ({th} torch thread{'s' if th != 1 else ''}, {cores} cores)"


def computed_nfe(adapter_name: str, cell: Cell) -> int | None:
    """The network calls per chain of a cell whose shards record none (runs from before NFE
    counting): its steps' calls plus the adapter's ``final_calls``
    (:func:`stomax.solvers.nfe_of`); None on the native grid (its length is the model's) or when
    the sampler cannot be built here (a plugin that is not loaded)."""
    from ..plugins import get_adapter
    from ..solvers import nfe_of

    if cell.steps is None:
        return None
    try:
        sampler = cell.build_sampler()
    except StomaxError:
        return None
    try:
        final = int(getattr(get_adapter(adapter_name), "final_calls", 1))
    except StomaxError:
        final = 1
    return int(nfe_of(sampler, int(cell.steps), final))


def build_rows(plan: BenchPlan, evaluated: dict[str, dict], labels: dict[str, str],
               run_hash: str) -> list[dict]:
    rows = []
    for i, cell, key in plan.rows():
        ev = evaluated[key]
        m = ev["metrics"] or {}
        row = {
            "model": plan.labels[i], "model_spec": plan.models[i].as_dict(),
            "sampler": cell.sampler, "params": dict(cell.params), "label": labels[key],
            "steps": cell.steps, "spacing": cell.spacing, "nfe_target": cell.nfe_target,
            "seeds": list(plan.seeds), "n": ev["n"],
            "n_expected": ev["n_expected"], "complete": ev["complete"], "row_key": key,
            "cell_key": cell.key(), "run_hash": run_hash,
        }
        for k in ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique",
                  "novelty", "n_molecules", "n_atoms", "dataset", "protocol", "stomax_version"):
            row[k] = m.get(k)
        computed = computed_nfe(plan.models[i].adapter, cell) if ev.get("nfe") is None and ev["n"] else None
        row["nfe"] = ev.get("nfe") if computed is None else computed
        row["nfe_computed"] = computed is not None
        row["nfe_values"] = ev.get("nfe_values")
        row["std"] = ev.get("std") or {}
        row["per_seed"] = ev.get("per_seed") or {}
        row["sampling_seconds"] = ev.get("sampling_seconds")
        row["env"] = ev.get("env")
        row["model_info"] = ev.get("model_info") or plan.model_infos.get(plan.labels[i])
        row["property_mae"] = ev.get("property_mae")  # a conditional model's, with --classifier
        rows.append(row)
    return rows


def header(plan: BenchPlan, rows: Sequence[dict], protocol: str) -> str:
    env = next((r["env"] for r in rows if r.get("env")), None)
    steps = sorted({steps_label(r["steps"]) for r in rows}, key=lambda s: (s == "native", s.zfill(8)))
    budgets = sorted({r["nfe_target"] for r in rows if r.get("nfe_target") is not None})
    grid = (f"NFE {', '.join(map(str, budgets))} (network calls per chain)" if budgets
            else f"{', '.join(steps)} steps")
    models = []
    for lab in plan.labels:
        sha = (plan.model_infos.get(lab) or {}).get("checkpoint_sha256")
        models.append(lab + (f" (checkpoint {str(sha)[:12]})" if sha else ""))
    seeds = len(plan.seeds)
    return (f"{plan.dataset.upper()}, model{'s' if len(models) > 1 else ''} {', '.join(models)}: "
            f"{plan.n_samples} molecules x {seeds} seed{'s' if seeds != 1 else ''} per row, "
            f"{grid}, {protocol} protocol, {hardware_label(env)}")


def _pct(row: dict, key: str, with_std: bool) -> str:
    v = row.get(key)
    if v is None:
        return "–"
    s = f"{100 * v:.1f}"
    sd = (row.get("std") or {}).get(key)
    if with_std and sd is not None:
        s += f" ± {100 * sd:.1f}"
    return s


def _nfe(row: dict) -> str:
    if row.get("nfe") is None:
        return "–"
    vals = row.get("nfe_values")
    return (f"{vals[0]}–{vals[-1]}" if vals else str(row["nfe"])) + ("†" if row.get("nfe_computed") else "")


def _group(row: dict) -> tuple:
    """Rows of one ``--nfe`` budget (else of one step count) are printed together."""
    return ("nfe", row["nfe_target"]) if row.get("nfe_target") is not None else ("steps", row["steps"])


def markdown(rows: Sequence[dict], title: str, data: dict | None = None) -> str:
    many_models = len({r["model"] for r in rows}) > 1
    many_steps = len({steps_label(r["steps"]) for r in rows}) > 1
    with_std = any(r.get("std") for r in rows)
    metric_cols = list(TABLE_COLUMNS)
    if any(r.get("novelty") is not None for r in rows):
        metric_cols.append(("Novel (%)", "novelty"))
    maes = _mae_columns(rows, data)
    with_nfe = any(r.get("nfe") is not None for r in rows)
    cols = (["Model"] if many_models else []) + ["Sampler"] + (["Steps"] if many_steps else []) \
        + (["NFE"] if with_nfe else []) + [c for c, _ in metric_cols] + [f"MAE({p})" for p in maes] + ["n"]
    n_num = len(metric_cols) + len(maes) + 1 + with_nfe
    lines = [f"**{title}**", "", "| " + " | ".join(cols) + " |",
             "|" + "|".join(["---"] * (len(cols) - n_num) + ["---:"] * n_num) + "|"]
    models = list(dict.fromkeys(r["model"] for r in rows))
    groups = list(dict.fromkeys(_group(r) for r in rows))
    rows = sorted(rows, key=lambda r: (models.index(r["model"]), groups.index(_group(r))))  # stable
    partial = False
    if data is not None:
        lead = (["Data"] if many_models else []) + (["–"] if many_models else ["Data"]) \
            + (["–"] if many_steps else []) + (["–"] if with_nfe else [])
        lines.append("| " + " | ".join(lead + [_pct(data, k, False) for _, k in metric_cols]
                                        + [_mae(data, p) for p in maes] + [str(data.get("n_molecules"))]) + " |")
    for r in rows:
        cells = ([r["model"]] if many_models else []) + [r["label"]] \
            + ([steps_label(r["steps"])] if many_steps else []) + ([_nfe(r)] if with_nfe else [])
        cells += [_pct(r, k, with_std) for _, k in metric_cols] + [_mae(r, p) for p in maes]
        n = str(r["n"])
        if not r["complete"]:
            n += f"/{r['n_expected']}*"
            partial = True
        cells.append(n)
        lines.append("| " + " | ".join(cells) + " |")
    if partial:
        lines += ["", "\\* incomplete: only the finished shards are scored; rerun the same command to resume."]
    secs = sum(r.get("sampling_seconds") or 0.0 for r in rows)
    if secs:
        shown = f"{secs:.0f}" if secs >= 10 else f"{secs:.2f}"
        lines += ["", f"Sampling time: {shown} s in total over {sum(r['n'] for r in rows)} molecules "
                      "(sum over shards; scoring not included)."]
    if with_nfe:
        lines += ["", "NFE: network calls per chain, the calls outside its steps (final decode) included."
                  + (" † computed as steps × calls per step + final calls: the shards record no NFE."
                     if any(r.get("nfe_computed") for r in rows) else "")]
    if data is not None:
        lines += ["", f"Data: {data['source']}, scored the same way."]
    lines += _mae_notes(rows, data, maes)
    if with_std:
        lines += ["", "± : standard deviation over seeds; the value is computed on all seeds' molecules together."]
    return "\n".join(lines) + "\n"


def _mae_columns(rows: Sequence[dict], data: dict | None) -> list[str]:
    """Properties with a classifier MAE in the table (a conditional model benched with --classifier)."""
    found = [(r.get("property_mae") or {}).get("property") for r in [*rows, data or {}]]
    return list(dict.fromkeys(p for p in found if p))


def _mae(row: dict, prop: str) -> str:
    m = row.get("property_mae") or {}
    return "–" if m.get("property") != prop or m.get("mae") is None else f"{m['mae']:.3g}"


def _mae_notes(rows: Sequence[dict], data: dict | None, maes: list[str]) -> list[str]:
    """What the MAE columns are, or (a conditional model without --classifier) what they need."""
    from ..conditional import UNITS

    conditioned = list(dict.fromkeys(p for r in rows for p in ((r.get("model_info") or {}).get("conditioning") or [])))
    out = []
    for p in maes:
        unit = f" in {UNITS[p]}" if p in UNITS else ""
        excluded = sum((r.get("property_mae") or {}).get("n_excluded") or 0 for r in rows)
        out += ["", f"MAE({p}){unit}: a property classifier's prediction on each generated molecule against "
                    f"the {p} it was conditioned on (targets from the model's own property distribution, per "
                    f"molecule from (seed, index); EDM's Table 3)"
                    + (f"; {excluded} molecule(s) with non-finite coordinates left out" if excluded else "")
                    + (f"; Data: the classifier on {data['property_mae']['source']} (EDM's L-bound)"
                       if data and (data.get("property_mae") or {}).get("property") == p else "") + "."]
    missing = [p for p in conditioned if p not in maes]
    if missing:
        out += ["", f"MAE({', '.join(missing)}): the model is conditioned on {', '.join(missing)}; the MAE needs "
                    "a property classifier: --classifier DIR (trained with EDM's qm9/property_prediction; "
                    f"`stomax demo-model --classifier {missing[0]} --out DIR` writes a small one)."]
    return out


def to_csv(rows: Sequence[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    maes = _mae_columns(rows, None)  # a conditional model benched with --classifier: one column each
    w.writerow(["model", "sampler", "label", "params", "steps", "spacing", "nfe", "nfe_computed", "seeds", "n",
                "complete", *CSV_METRICS, "dataset", "protocol", "stomax_version", "row_key",
                *[f"mae_{p}" for p in maes]])
    for r in rows:
        mae = [("" if (r.get("property_mae") or {}).get("property") != p else r["property_mae"].get("mae"))
               for p in maes]
        w.writerow([r["model"], r["sampler"], r["label"], canonical_json(r["params"]), steps_label(r["steps"]),
                    r.get("spacing") or DEFAULT_SPACING, "" if r.get("nfe") is None else r["nfe"],
                    bool(r.get("nfe_computed")),
                    " ".join(map(str, r["seeds"])), r["n"], r["complete"],
                    *[("" if r.get(k) is None else r[k]) for k in CSV_METRICS],
                    r.get("dataset"), r.get("protocol"), r.get("stomax_version"), r["row_key"], *mae])
    return buf.getvalue()


def write_reports(store: Store, plan: BenchPlan, rows: list[dict], *, run_hash: str, protocol: str,
                  figures: Sequence[str] = (), data: dict | None = None) -> dict:
    title = "stomax bench — " + header(plan, rows, protocol)
    md = markdown(rows, title, data)
    doc = {"stomax_version": rows[0].get("stomax_version") if rows else None, "run_hash": run_hash,
           "generated": utcnow(), "header": title, "config": plan.config(), "protocol": protocol,
           "figures": list(figures), "data_row": data, "rows": rows}
    write_json_atomic(store.root / "results.json", doc)
    write_text_atomic(store.root / "results.md", md + "".join(f"\n![{f}]({f})\n" for f in figures))
    write_text_atomic(store.root / "results.csv", to_csv(rows))
    return {"markdown": md, "json": doc}
