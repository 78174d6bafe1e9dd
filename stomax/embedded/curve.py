"""Evaluate one EMA snapshot of a training run and append a row to the learning curve.

    nice -n 10 python -m stomax.embedded.curve --weights /work/runs/embedded/ema_step3000.pt \
        --n 100 --steps 100 --sampler default --seed 0

Row: step, train wall seconds, sampler, n molecules, sampling steps, seed, atom / molecule
stability, validity, uniqueness, V*U, sampling wall seconds.  Written to
``stomax/embedded/weights/learning_curve.csv`` by default.  With ``--save-npz`` the samples are
kept (the molecule arrays format of ``stomax eval``).
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import time

import numpy as np
import torch

CURVE = pathlib.Path(__file__).resolve().parent / "weights" / "learning_curve.csv"
FIELDS = ["step", "train_wall_s", "sampler", "n_molecules", "n_steps", "seed", "atom_stability",
          "mol_stability", "validity", "uniqueness", "valid_and_unique", "sample_wall_s", "threads"]


def run(weights, n, steps, sampler="default", seed=0, batch_size=100, threads=1, save_npz=None,
        curve=CURVE, step=None, train_wall=None):
    torch.set_num_threads(threads)
    from stomax.embedded.loader import load_embedded
    from stomax.embedded.sample import sample
    from stomax.evaluate import evaluate
    model = load_embedded(path=weights)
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
        curve = pathlib.Path(curve)
        new = not curve.exists()
        with open(curve, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            if new:
                w.writeheader()
            w.writerow(row)
    return row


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
    p.add_argument("--curve", default=str(CURVE), help="CSV to append to ('' = none)")
    a = p.parse_args(argv)
    row = run(a.weights, a.n, a.steps, a.sampler, a.seed, a.batch_size, a.threads, a.save_npz,
              a.curve or None)
    print(json.dumps(row))


if __name__ == "__main__":
    main()
