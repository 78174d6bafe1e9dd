"""Evaluate one EMA snapshot of a training run and append a row to the learning curve.

    nice -n 10 python -m stomax.embedded.curve --weights /work/runs/embedded/ema_step3000.pt \
        --n 100 --steps 100 --sampler default --seed 0

    python -m stomax.embedded.curve --plot docs/embedded_learning_curve.png

Row: step, train wall seconds, sampler, n molecules, sampling steps, seed, atom / molecule
stability, validity, uniqueness, V*U, sampling wall seconds.  Written to
``stomax/embedded/weights/learning_curve.csv`` by default.  With ``--save-npz`` the samples are
kept (the molecule arrays format of ``stomax eval``).
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import time

import numpy as np
import torch

CURVE = pathlib.Path(__file__).resolve().parent / "weights" / "learning_curve.csv"
FIELDS = ["step", "train_wall_s", "sampler", "n_molecules", "n_steps", "seed", "atom_stability",
          "mol_stability", "validity", "uniqueness", "valid_and_unique", "sample_wall_s", "threads"]


def run(weights, n, steps, sampler="default", seed=0, batch_size=100, threads=1, save_npz=None,
        curve=CURVE, step=None, train_wall=None, autocast=None):
    torch.set_num_threads(threads)
    from stomax.embedded.loader import load_embedded
    from stomax.embedded.sample import sample
    from stomax.evaluate import evaluate
    model = load_embedded(path=weights, autocast=autocast)
    if weights is None:
        from stomax.embedded.loader import weights_path
        weights = str(weights_path())
    wp = pathlib.Path(weights)
    if step is None:
        step = model.info.get("steps")
        if "step" in wp.stem and wp.stem.split("step")[-1].isdigit():
            step = int(wp.stem.split("step")[-1])
    if train_wall is None:
        train_wall = model.info.get("wall_s")
        loss_csv = wp.parent / "loss.csv"
        if loss_csv.exists() and step is not None:
            for row in csv.DictReader(open(loss_csv)):
                if int(row["step"]) <= int(step):
                    train_wall = float(row["wall_s"])
    t0 = time.time()
    out = sample(model, n, sampler, n_steps=steps, seed=seed, batch_size=batch_size)
    dt = time.time() - t0
    if save_npz:
        np.savez_compressed(save_npz, positions=out["positions"], atom_types=out["atom_types"],
                            node_mask=out["node_mask"], charges=out["charges"])
    rep = evaluate(out["positions"], out["atom_types"], out["node_mask"], dataset="qm9")
    m = rep.metrics
    row = dict(step=step, train_wall_s=train_wall, sampler=sampler, n_molecules=n, n_steps=steps,
               seed=seed, sample_wall_s=round(dt, 1), threads=threads,
               **{k: round(float(m[k]), 4) for k in ("atom_stability", "mol_stability", "validity",
                                                     "uniqueness", "valid_and_unique")})
    if curve:
        _append([row], curve)
    return row


def _append(rows, curve=CURVE):
    curve = pathlib.Path(curve)
    new = not curve.exists()
    with open(curve, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        if new:
            w.writeheader()
        for row in rows:
            w.writerow(row)


def rows_from_bench(out_dir, threads=None) -> list[dict]:
    """Learning-curve rows from a finished ``stomax bench --model embedded`` directory (its
    ``results.json``): one per sampler row, the step and train wall time from the packaged
    weights' JSON, which must be the checkpoint the bench ran (checked by sha256)."""
    from stomax.embedded.loader import load_embedded
    doc = json.loads((pathlib.Path(out_dir) / "results.json").read_text())
    info = load_embedded().info
    rows = []
    for r in doc["rows"]:
        sha = (r.get("model_info") or {}).get("checkpoint_sha256")
        if sha and sha != info["checkpoint_sha256"]:
            raise SystemExit(f"{out_dir} was run on checkpoint {sha[:12]}, the packaged weights are "
                             f"{info['checkpoint_sha256'][:12]}: export those weights again or pick that run")
        if not r.get("complete"):
            raise SystemExit(f"{out_dir}: row {r['label']} is not complete ({r['n']}/{r['n_expected']})")
        seeds = r["seeds"]
        rows.append(dict(step=info["steps"], train_wall_s=info["wall_s"], sampler=r["label"],
                         n_molecules=r["n"], n_steps=r["steps"],
                         seed=seeds[0] if len(seeds) == 1 else "-".join(map(str, seeds)),
                         sample_wall_s=round(float(r["sampling_seconds"] or 0), 1),
                         threads=threads or (r.get("env") or {}).get("torch_threads", ""),
                         **{k: round(float(r[k]), 4) for k in ("atom_stability", "mol_stability",
                                                              "validity", "uniqueness",
                                                              "valid_and_unique")}))
    return rows


def read_curve(curve=CURVE) -> list[dict]:
    """The learning-curve rows, numbers parsed."""
    rows = []
    for r in csv.DictReader(open(curve)):
        for k in r:
            if k != "sampler":
                r[k] = float(r[k]) if r[k] not in ("", None) else float("nan")
        rows.append(r)
    return rows


def projection(rows, target=0.95, min_step=5000, setting=(100, 500)):
    """Rough plan for the next round: fit ``1 - atom_stability ~ a * step^-b`` to the default-
    sampler rows of one setting (molecules, steps) from ``min_step`` on, and return the fit and
    the step where atom stability would reach ``target`` (None where the fit does not fall)."""
    pts = [(r["step"], 1 - r["atom_stability"]) for r in rows
           if r["sampler"] == "default" and (r["n_molecules"], r["n_steps"]) == setting
           and r["step"] >= min_step]
    pts = sorted(dict(pts).items())
    if len(pts) < 2:
        return None
    x = np.log([p[0] for p in pts])
    y = np.log([max(p[1], 1e-6) for p in pts])
    slope, icpt = np.polyfit(x, y, 1)
    b = -slope
    need = float(np.exp((np.log(1 - target) - icpt) / slope)) if b > 0 else None
    return dict(points=len(pts), exponent=float(b), steps_for_target=need, target=target)


def plot_curve(png, curve=CURVE):
    """Atom / molecule stability and validity of the default sampler against training wall
    time, the points labelled with their training step."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = [r for r in read_curve(curve) if r["sampler"] == "default"]
    fig, ax = plt.subplots(figsize=(8.6, 3.8))
    styles = {"atom_stability": ("atom stability", "C0"), "mol_stability": ("molecule stability", "C1"),
              "validity": ("validity", "C2")}
    settings = sorted({(int(r["n_molecules"]), int(r["n_steps"])) for r in rows})
    markers = dict(zip(settings, "os^Dv"))
    for key, (label, colour) in styles.items():
        for st in settings:
            pts = sorted((r["train_wall_s"] / 3600, 100 * r[key], int(r["step"])) for r in rows
                         if (int(r["n_molecules"]), int(r["n_steps"])) == st)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=markers[st], color=colour,
                    ls="-" if st == (100, 500) else "none",
                    label=f"{label} ({st[0]} mol, {st[1]} steps)")
            if key == "atom_stability" and st == (100, 500):
                for h, y, step in pts:
                    ax.annotate(f"{step // 1000}k", (h, y), textcoords="offset points",
                                xytext=(0, 5), ha="center", fontsize=6, color="0.3")
    ax.set_xlabel("training wall time (h, CPU; labels: steps of batch 64)")
    ax.set_ylabel("% (default sampler)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.set_title("embedded model: learning curve", fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", default=None, help="weights-only state dict (default: packaged)")
    p.add_argument("--n", type=int, default=100)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--sampler", default="default")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--save-npz", default=None)
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast network calls")
    p.add_argument("--curve", default=str(CURVE), help="CSV to append to ('' = none)")
    p.add_argument("--plot", default=None, metavar="PNG",
                   help="draw the curve from --curve into PNG (and print the projection); no sampling")
    p.add_argument("--from-bench", default=None, metavar="DIR",
                   help="append the rows of a finished `stomax bench --model embedded` run; no sampling")
    a = p.parse_args(argv)
    if a.from_bench:
        rows = rows_from_bench(a.from_bench)
        _append(rows, a.curve)
        for r in rows:
            print(json.dumps(r))
        return
    if a.plot:
        plot_curve(a.plot, a.curve)
        print(json.dumps(projection(read_curve(a.curve))))
        return
    row = run(a.weights, a.n, a.steps, a.sampler, a.seed, a.batch_size, a.threads, a.save_npz,
              a.curve or None, autocast="bf16" if a.bf16 else None)
    print(json.dumps(row))


if __name__ == "__main__":
    main()
