"""The figures, drawn with matplotlib's Agg backend as PNG.

The interpolation figure (the paper's Fig. 1): each metric against p' (StoMax -> Markov) and
p'' (Markov -> DDIM).  Left panel: ``interp(p_prime=...)`` from StoMax (p' = 0) to Markov
(p' = 1); right panel: ``interp(p_double_prime=...)`` from Markov (p'' = 1) to DDIM (p'' = 0), so
Markov sits in the middle of the figure.  One figure per model and step count.

The quality-vs-NFE figure (``--nfe``): atom stability, molecule stability and validity against
the network calls per chain, one line per sampler.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from .plan import steps_label
from .store import atomic_path

METRICS = (("atom_stability", "atom stab.", "o", "-"), ("mol_stability", "mol stab.", "s", "-"),
           ("validity", "valid", "^", "-"), ("valid_and_unique", "V*U", "x", "--"))
AXES = (("p_prime", "p'  (0 = StoMax, 1 = Markov)"), ("p_double_prime", "p''  (1 = Markov, 0 = DDIM)"))


def _interp_points(rows: Sequence[dict], axis: str, steps, model) -> list[tuple[float, dict]]:
    pts = []
    for r in rows:
        if r["sampler"] != "interp" or r["steps"] != steps or r["model"] != model or axis not in r["params"]:
            continue
        if r.get("atom_stability") is None:
            continue
        pts.append((float(r["params"][axis]), r))
    return sorted(pts, key=lambda p: p[0])


def _with_shared_markov(panels: dict) -> dict:
    """p' = 1 and p'' = 1 are the same sampler (Markov): show it on both panels."""
    a, b = panels.get("p_prime", []), panels.get("p_double_prime", [])
    if a and b:
        if a[-1][0] == 1.0 and b[-1][0] != 1.0:
            b = b + [(1.0, a[-1][1])]
        elif b[-1][0] == 1.0 and a[-1][0] != 1.0:
            a = a + [(1.0, b[-1][1])]
    return {"p_prime": a, "p_double_prime": b}


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in text).strip("-")


def draw_interpolation(rows: Sequence[dict], out_dir: Path, title: str = "") -> list[str]:
    """Write ``interp[_<model>][_<K>steps].png`` for every model and step count with an
    interpolation sweep; returns
    the file names (relative to ``out_dir``)."""
    groups = []
    for r in rows:
        if r["sampler"] == "interp" and (r["model"], r["steps"]) not in groups:
            groups.append((r["model"], r["steps"]))
    if not groups:
        return []
    many_models = len({m for m, _ in groups}) > 1
    many_steps = len({k for _, k in groups}) > 1
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    written = []
    for model, steps in groups:
        pts_by_axis = _with_shared_markov({a: _interp_points(rows, a, steps, model) for a, _ in AXES})
        panels = [(a, lab, pts_by_axis[a]) for a, lab in AXES if pts_by_axis[a]]
        if not panels:
            continue
        fig, axs = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), sharey=True,
                                squeeze=False)
        for ax, (axis, xlabel, pts) in zip(axs[0], panels):
            xs = [x for x, _ in pts]
            for key, name, marker, style in METRICS:
                ys = [100 * r[key] if r.get(key) is not None else float("nan") for _, r in pts]
                err = [100 * ((r.get("std") or {}).get(key) or 0.0) for _, r in pts]
                ax.errorbar(xs, ys, yerr=err if any(err) else None, marker=marker, linestyle=style,
                            capsize=3, label=name)
            ax.set_xlabel(xlabel)
            ax.set_xlim(-0.05, 1.05)
            if axis == "p_double_prime":
                ax.invert_xaxis()
            ax.grid(alpha=0.3)
        axs[0][0].set_ylabel("%")
        axs[0][-1].legend(loc="best", fontsize=8)
        first = panels[0][2][0][1]
        n = first["n"]
        sha = (first.get("model_info") or {}).get("checkpoint_sha256")
        who = model + (f" (checkpoint {str(sha)[:12]})" if sha else "")
        fig.suptitle((title + ", " if title else "") + f"{who}: {steps_label(steps)} steps, "
                     f"{n} molecules per point", fontsize=10)
        fig.tight_layout()
        name = "interp" + (f"_{_slug(model)}" if many_models else "") \
            + (f"_{steps_label(steps)}steps" if many_steps else "") + ".png"
        with atomic_path(Path(out_dir) / name, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=120, format="png")
        plt.close(fig)
        written.append(name)
    return written


#: (metric key, panel title, the count its rate is over) of the quality-vs-NFE figure
NFE_PANELS = (("atom_stability", "atom stability", "n_atoms"), ("mol_stability", "molecule stability", "n"),
              ("validity", "validity", "n"))


def binomial_error(p: float, n) -> float:
    """Standard error ``sqrt(p (1 - p) / n)`` of a rate ``p`` measured on ``n`` trials."""
    return (p * (1.0 - p) / n) ** 0.5 if n else 0.0


def draw_nfe(rows: Sequence[dict], out_dir: Path, title: str = "") -> list[str]:
    """Write ``nfe[_<model>].png`` for a run with ``--nfe`` budgets: atom stability, molecule
    stability and validity against the network calls per chain (log x), one line per sampler
    label, binomial error bars.  Every scored row with an NFE is drawn; returns the file names."""
    if not any(r.get("nfe_target") is not None for r in rows):
        return []
    models = list(dict.fromkeys(r["model"] for r in rows))
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    written = []
    for model in models:
        lines: dict[str, list[dict]] = {}
        for r in rows:
            if r["model"] == model and r.get("nfe") is not None and r.get("atom_stability") is not None:
                lines.setdefault(r["label"], []).append(r)
        if not lines:
            continue
        fig, axs = plt.subplots(1, len(NFE_PANELS), figsize=(4.6 * len(NFE_PANELS), 3.8), squeeze=False)
        # ticks at the budgets (a sampler's chain may spend a call less than its budget)
        ticks = sorted({r.get("nfe_target") or r["nfe"] for pts in lines.values() for r in pts})
        for ax, (key, name, count) in zip(axs[0], NFE_PANELS):
            for label, pts in lines.items():
                pts = sorted(pts, key=lambda r: r["nfe"])
                ys = [100 * r[key] if r.get(key) is not None else float("nan") for r in pts]
                err = [100 * binomial_error(r[key], r.get(count) or r["n"]) if r.get(key) is not None else 0.0
                       for r in pts]
                ax.errorbar([r["nfe"] for r in pts], ys, yerr=err, marker="o", capsize=3, label=label)
            ax.set_xscale("log")
            ax.set_xticks(ticks)
            ax.set_xticklabels([str(t) for t in ticks])
            ax.minorticks_off()
            ax.set_xlabel("NFE (network calls per chain)")
            ax.set_title(name, fontsize=10)
            ax.grid(alpha=0.3)
        axs[0][0].set_ylabel("%")
        handles, names = axs[0][0].get_legend_handles_labels()  # one legend, right of the panels
        fig.legend(handles, names, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
        first = next(iter(lines.values()))[0]
        sha = (first.get("model_info") or {}).get("checkpoint_sha256")
        who = model + (f" (checkpoint {str(sha)[:12]})" if sha else "")
        fig.suptitle((title + ", " if title else "") + f"{who}: {first['n']} molecules per point, "
                     "error bars sqrt(p(1-p)/n)", fontsize=10)
        fig.tight_layout()
        name = "nfe" + (f"_{_slug(model)}" if len(models) > 1 else "") + ".png"
        with atomic_path(Path(out_dir) / name, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=120, format="png", bbox_inches="tight")
        plt.close(fig)
        written.append(name)
    return written
