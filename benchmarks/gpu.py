"""The GPU benchmark: one run, one JSON, under 8 minutes on one GPU.

    python benchmarks/gpu.py --out gpu.json [--edm CHECKOUT] [--geobfn CHECKOUT] [--budget-s 450]
    python benchmarks/gpu.py --out smoke.json --device cpu --smoke     # the script itself, on a CPU

Parts (each records its figures, or why it was skipped; the JSON is rewritten after each part,
so a run cut short keeps what it measured):

1. ``sync``: host syncs of the reverse chain counted by CUDA itself
   (``torch.cuda.set_sync_debug_mode("warn")``, one warning per synchronizing call) on the
   embedded model at two chain lengths, per sampler -> syncs per step (the target is 0) and
   per chain; on EDM (with ``--edm``), upstream's own sampler vs the patched one, so what stomax
   adds is the difference (EDM's own network synchronises in every call: its NaN check).
2. ``edm``: EDM's QM9 network (nf 256 x 9 layers, random weights, T = 1000), 100 molecules of
   QM9 sizes, the full 1000-step chain: molecules/s of upstream's own ``sample`` vs patched
   ``default`` and ``stomax`` (global RNG: the same work as upstream), and per-molecule noise
   padded vs size-bucketed; ratio patched/native (goal <= 1.05); peak GPU memory of each.
3. ``embedded``: ``stomax bench --device cuda`` on the embedded model (default vs StoMax, native
   1000 steps, 100 molecules): wall time and the table's rows.
4. ``geobfn`` (with ``--geobfn``): a GeoBFN demo-size model on the GPU, 100 molecules x 1000
   steps, ``default`` vs ``stomax``: molecules/s and finiteness.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _sync(device):
    import torch
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class SyncCounter:
    """Counts CUDA's "called a synchronizing CUDA operation" warnings while active (CUDA only)."""

    def __init__(self, device):
        self.device, self.count = device, 0

    def __enter__(self):
        import torch
        self._w = warnings.catch_warnings(record=True)
        self.log = self._w.__enter__()
        warnings.simplefilter("always")
        if self.device.type == "cuda":
            torch.cuda.set_sync_debug_mode("warn")
        return self

    def __exit__(self, *exc):
        import torch
        if self.device.type == "cuda":
            torch.cuda.set_sync_debug_mode(0)
        self.count = sum("synchroniz" in str(w.message) for w in self.log)
        self._w.__exit__(*exc)
        return False


def _peak_reset(device):
    import torch
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def _peak_mb(device):
    import torch
    return round(torch.cuda.max_memory_allocated(device) / 2**20, 1) if device.type == "cuda" else None


def part_sync(a, device) -> dict:
    import torch

    import stomax
    from stomax.embedded.loader import load_embedded
    from stomax.embedded.sample import sample

    if device.type != "cuda":
        return {"skipped": "needs CUDA (torch.cuda.set_sync_debug_mode)"}
    model = load_embedded(device=str(device))
    steps = (20, 40) if not a.smoke else (2, 4)
    out = {"embedded": {}}
    for name in ("default", "stomax", "ddim"):
        counts = {}
        for n in steps:
            sample(model, 8, name, n_steps=n, seed=0, batch_size=8, num_atoms=[12] * 8)  # warm up
            with SyncCounter(device) as c:
                sample(model, 8, name, n_steps=n, seed=0, batch_size=8, num_atoms=[12] * 8)
            counts[n] = c.count
        out["embedded"][name] = {"syncs": counts, "per_step": (counts[steps[1]] - counts[steps[0]]) / (steps[1] - steps[0])}
    if a.edm:
        from stomax import demo
        args = demo.tiny_args("edm", nf=32, n_layers=2, timesteps=100)
        m = demo.build_model(a.edm, args)[0].to(device)
        B, N = 8, 12
        node_mask = torch.ones(B, N, 1, device=device)
        edge_mask = (torch.ones(B, N, N, device=device) - torch.eye(N, device=device)).reshape(-1, 1)
        res = {}
        with torch.no_grad():
            for label in ("native", "default", "stomax"):
                def run():
                    if label == "native":
                        return m.sample(B, N, node_mask, edge_mask, None)
                    with stomax.use(m, label, rng="global"):
                        return m.sample(B, N, node_mask, edge_mask, None)
                run()
                with SyncCounter(device) as c:
                    run()
                res[label] = c.count
        res["stomax_adds_per_chain"] = {k: res[k] - res["native"] for k in ("default", "stomax")}
        res["steps"] = 100
        out["edm_tiny_T100"] = res
    return out


def part_edm(a, device) -> dict:
    import torch

    import stomax
    from stomax import demo
    from stomax.plugins import get_adapter

    if not a.edm:
        return {"skipped": "pass --edm CHECKOUT (or set STOMAX_EDM_REPO)"}
    nf, layers, T, n = (256, 9, 1000, 100) if not a.smoke else (16, 2, 20, 6)
    args = demo.tiny_args("edm", nf=nf, n_layers=layers, timesteps=T)
    adapter = get_adapter("edm")
    with tempfile.TemporaryDirectory() as tmp:
        demo.save_model_dir(demo.build_model(a.edm, args)[0], args, Path(tmp) / "m")
        loaded = adapter.load_model(Path(tmp) / "m", checkout=a.edm, device=str(device))
    nodes = adapter.node_counts(loaded, n, "per_molecule", 0, 0)
    rows = {}

    def timed(label, fn):
        _peak_reset(device)
        _sync(device)
        t0 = time.perf_counter()
        with torch.no_grad():
            out = fn()
        _sync(device)
        dt = time.perf_counter() - t0
        x = out[2] if isinstance(out, tuple) else out["positions"]
        finite = bool(torch.isfinite(torch.as_tensor(x)).all())
        rows[label] = {"s": round(dt, 3), "molecules_per_s": round(n / dt, 3), "peak_mb": _peak_mb(device),
                       "finite": finite}
        print(f"  edm {label:28s} {dt:8.2f} s  {n / dt:8.2f} mol/s", flush=True)

    def upstream(sampler=None, rng="global", bucket=False):
        def fn():
            torch.manual_seed(0)
            call = lambda: loaded.sample_fn(loaded.args, loaded.args.device, loaded.module, loaded.dataset_info,  # noqa: E731
                                            prop_dist=loaded.prop_dist, nodesxsample=nodes)
            if sampler is None:
                return call()
            with stomax.use(loaded.module, sampler, rng=rng, seed=0, options={"bucket": bucket}) as ap:
                ap.molecules_seen = 0
                return call()
        return fn

    upstream()()  # warm-up (kernels, allocator)
    timed("native (upstream sample)", upstream())
    timed("patched default (global)", upstream("default"))
    timed("patched stomax (global)", upstream("stomax"))
    timed("patched default per-molecule padded", upstream("default", "per_molecule", False))
    timed("patched default per-molecule bucketed", upstream("default", "per_molecule", True))
    timed("patched stomax per-molecule bucketed", upstream("stomax", "per_molecule", True))
    native = rows["native (upstream sample)"]["s"]
    return {"network": f"EDM EGNN nf {nf} x {layers} layers (random weights)", "T": T, "molecules": n,
            "mean_atoms": float(nodes.float().mean()), "rows": rows,
            "patched_over_native": {k: round(v["s"] / native, 4) for k, v in rows.items()},
            "goal": "patched/native <= 1.05"}


def part_embedded(a, device) -> dict:
    out_dir = Path(tempfile.mkdtemp(prefix="stomax-gpu-bench-"))
    n = "100" if not a.smoke else "4"
    steps = "native" if not a.smoke else "10"
    cmd = [sys.executable, "-m", "stomax.cli", "bench", "--device", str(device), "--samplers", "default,stomax",
           "--steps", steps, "--n-samples", n, "--no-progress", "--out", str(out_dir)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=a.budget_s)
    dt = time.perf_counter() - t0
    res = {"command": " ".join(["stomax"] + cmd[3:]), "wall_s": round(dt, 1), "rc": proc.returncode}
    if proc.returncode != 0:
        res["error"] = (proc.stderr or proc.stdout)[-2000:]
        return res
    rows = json.loads((out_dir / "results.json").read_text())
    rows = rows["rows"] if isinstance(rows, dict) and "rows" in rows else rows
    res["rows"] = [{k: r.get(k) for k in ("label", "atom_stability", "mol_stability", "validity", "n", "sampling_seconds", "nfe")} for r in rows]
    return res


def part_geobfn(a, device) -> dict:
    import numpy as np

    from stomax import demo
    from stomax.plugins import get_adapter

    if not a.geobfn:
        return {"skipped": "pass --geobfn CHECKOUT (or set STOMAX_GEOBFN_REPO)"}
    n, steps = (100, 1000) if not a.smoke else (4, 10)
    adapter = get_adapter("geobfn")
    res = {"molecules": n, "steps": steps}
    with tempfile.TemporaryDirectory() as tmp:
        exp = demo.write_geobfn_demo(a.geobfn, Path(tmp))["out"]
        loaded = adapter.load_model(exp, checkout=a.geobfn, device=str(device))
        for name in ("default", "stomax"):
            _peak_reset(device)
            _sync(device)
            t0 = time.perf_counter()
            out = adapter.sample_molecules(loaded, n, name, n_steps=steps, seed=0, batch_size=n)
            _sync(device)
            dt = time.perf_counter() - t0
            res[name] = {"s": round(dt, 2), "molecules_per_s": round(n / dt, 2), "peak_mb": _peak_mb(device),
                         "finite": bool(np.isfinite(out["positions"]).all())}
            print(f"  geobfn {name:8s} {dt:8.2f} s", flush=True)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="gpu.json")
    p.add_argument("--device", default="cuda")
    p.add_argument("--edm", default=os.environ.get("STOMAX_EDM_REPO"))
    p.add_argument("--geobfn", default=os.environ.get("STOMAX_GEOBFN_REPO"))
    p.add_argument("--budget-s", type=float, default=450.0, help="stop starting parts after this (s)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes: check the script itself (any device)")
    p.add_argument("--parts", default="sync,edm,embedded,geobfn")
    a = p.parse_args(argv)
    import torch

    from stomax.device import DeviceError, resolve_device
    try:
        device = resolve_device(a.device)
    except DeviceError as exc:
        print(exc, file=sys.stderr)
        return 2
    started = time.perf_counter()
    result = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
              "torch": torch.__version__, "cuda": torch.version.cuda, "smoke": a.smoke,
              "stomax_commit": subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                                              capture_output=True, text=True).stdout.strip() or None,
              "parts": {}}
    out = Path(a.out)
    for name in a.parts.split(","):
        if time.perf_counter() - started > a.budget_s:
            result["parts"][name] = {"skipped": f"time budget of {a.budget_s:.0f} s spent"}
            continue
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        try:
            result["parts"][name] = globals()[f"part_{name}"](a, device)
        except Exception as exc:  # noqa: BLE001 - a failed part is recorded, the others still run
            result["parts"][name] = {"error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc()[-3000:]}
            print(f"  {name} failed: {type(exc).__name__}: {exc}", flush=True)
        result["parts"][name]["part_s"] = round(time.perf_counter() - t0, 1)
        result["total_s"] = round(time.perf_counter() - started, 1)
        tmp = out.with_name(f".{out.name}.tmp")
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(out)
    print(json.dumps({k: v for k, v in result.items() if k != "parts"}), flush=True)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
