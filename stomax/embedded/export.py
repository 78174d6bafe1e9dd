"""Copy the current EMA weights of a training run into the package.

    python -m stomax.embedded.export --run /work/runs/embedded

writes ``stomax/embedded/weights/qm9_small.pt`` (weights-only EMA state dict, loadable with
``torch.load(..., weights_only=True)``) and ``qm9_small.json`` (architecture, parameter count,
training steps and wall time, data split, hardware, resume command).
"""
from __future__ import annotations

import argparse
import json
import pathlib

import torch

from .._io import atomic_path, sha256_file
from .model import EGNNDynamics, count_parameters

WEIGHTS_DIR = pathlib.Path(__file__).resolve().parent / "weights"


def export(run_dir: str, out_dir: pathlib.Path = WEIGHTS_DIR, name: str = "qm9_small",
           snapshot: str | None = None) -> dict:
    run = pathlib.Path(run_dir)
    cfg = json.loads((run / "config.json").read_text())
    src = pathlib.Path(snapshot) if snapshot else run / "ema_latest.pt"
    sd = torch.load(src, map_location="cpu", weights_only=True)
    if snapshot:
        step = int(src.stem.split("step")[-1])
        wall = None
    else:
        meta = json.loads((run / "ema_latest.json").read_text())
        step, wall = meta["step"], meta["wall_s"]
    arch = cfg["model"]
    net = EGNNDynamics(**arch)
    net.load_state_dict(sd)
    sd = {k: v.detach().clone().contiguous() for k, v in net.state_dict().items()}
    out_dir.mkdir(parents=True, exist_ok=True)
    pt = out_dir / f"{name}.pt"
    with atomic_path(pt) as tmp:
        torch.save(sd, tmp)
    a = cfg["args"]
    info = {
        "name": name,
        "description": "stomax embedded default: dense EGNN eps-prediction diffusion model on QM9 "
                       "(with H), EDM parameterisation (zero-CoM positions, one-hot/4, charge/10, "
                       "polynomial_2 schedule, T=1000), EMA weights",
        "architecture": arch,
        "model_class": "stomax.embedded.model.EGNNDynamics",
        "n_params": count_parameters(net),
        "T": a["T"], "schedule": "polynomial_2 (s=1e-5, per-step alpha^2 ratio clipped at 1e-3)",
        "features": ["x,y,z (Angstrom, /1)", "one-hot H,C,N,O,F (/4)", "atomic number (/10)"],
        "atom_decoder": ["H", "C", "N", "O", "F"],
        "steps": int(step), "epochs_approx": round(step * a["batch_size"] / 100_000, 2),
        "wall_s": wall,
        "batch_size": a["batch_size"], "ema": a["ema"],
        "optimizer": f"Adam(amsgrad) lr {a['lr']} warmup {a['warmup']} cosine to {a['min_lr']} "
                     f"at step {a['decay_steps']}, adaptive grad clipping",
        "data": "QM9 via qm9pack, EDM's train split (100,000 molecules; np.random.seed(0) "
                "permutation of 130,831 in ascending GDB order, first 100,000), size-bucketed batches",
        "hardware": cfg.get("hardware"),
        "sha256": sha256_file(pt),
        "resume": f"python -m stomax.embedded.train --out RUN_DIR --init stomax/embedded/weights/{name}.pt "
                  f"(warm start from these EMA weights; optimiser state is not shipped) or, with the "
                  f"run directory, python -m stomax.embedded.train --out RUN_DIR (exact resume)",
        "train_args": a,
    }
    phases = run / "phases.jsonl"
    if phases.exists():
        rows = [json.loads(l) for l in phases.read_text().splitlines() if l.strip()]
        info["phases"] = [r for r in rows if r["start_step"] < int(step)]
    (out_dir / f"{name}.json").write_text(json.dumps(info, indent=1) + "\n")
    return info


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True)
    p.add_argument("--snapshot", default=None, help="an ema_step{N}.pt file instead of ema_latest.pt")
    p.add_argument("--name", default="qm9_small")
    a = p.parse_args(argv)
    info = export(a.run, name=a.name, snapshot=a.snapshot)
    print(json.dumps({k: info[k] for k in ("n_params", "steps", "wall_s", "sha256")}))


if __name__ == "__main__":
    main()
