#!/usr/bin/env bash
# One prepared GPU check (about 10 minutes on one H100-class GPU): run it from the repository
# root on a machine with CUDA, torch with CUDA and an EDM (and optionally GeoBFN) checkout:
#
#   STOMAX_EDM_REPO=~/e3_diffusion_for_molecules STOMAX_GEOBFN_REPO=~/GeoBFN bash benchmarks/gpu_check.sh [OUT]
#
# 1. bucketed vs padded sampling at EDM's size (nf 256, 9 layers, 100 QM9 molecules; 16 GEOM ones)
#    through the code path `stomax bench` uses, on the GPU;
# 2. `stomax bench --device cuda` on the embedded model (default vs StoMax, native 1000 steps);
# 3. a tiny EDM and GeoBFN sample on cuda (the adapters' device handling), checked finite.
# Each part prints its own figures; everything also goes to OUT/gpu_check.log.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-gpu-check}
mkdir -p "$OUT"
exec > >(tee "$OUT/gpu_check.log") 2>&1
python - <<'EOF' || { echo "no CUDA device: this script is for a GPU machine"; exit 1; }
import torch, sys
assert torch.cuda.is_available()
print("device:", torch.cuda.get_device_name(0), "| torch", torch.__version__)
EOF
status=0
if [ -n "${STOMAX_EDM_REPO:-}" ]; then
  echo "== 1. bucketing at EDM's size (cuda)"
  timeout 300 python benchmarks/bucketing.py --checkout "$STOMAX_EDM_REPO" --device cuda \
      --molecules 100 --geom-molecules 16 || status=1
else
  echo "== 1. skipped: set STOMAX_EDM_REPO"
fi
echo "== 2. stomax bench --device cuda on the embedded model"
timeout 240 stomax bench --device cuda --samplers default,stomax --steps native --n-samples 100 \
    --no-molecules --out "$OUT/bench-embedded" || status=1
echo "== 3. tiny EDM / GeoBFN samples on cuda"
timeout 120 python - <<'EOF' || status=1
import os, tempfile, pathlib, numpy as np, torch
import stomax
from stomax.plugins import get_adapter
from stomax import demo
with tempfile.TemporaryDirectory() as tmp:
    if os.environ.get("STOMAX_EDM_REPO"):
        root = os.environ["STOMAX_EDM_REPO"]
        args = demo.tiny_args("edm", timesteps=50)
        m = demo.build_model(root, args)[0]
        demo.save_model_dir(m, args, pathlib.Path(tmp) / "edm")
        a = get_adapter("edm")
        model = a.load_model(pathlib.Path(tmp) / "edm", checkout=root, device="cuda")
        out = a.sample_molecules(model, 8, "stomax", n_steps=50, seed=0, batch_size=8)
        print("edm cuda sample:", out["positions"].shape, "finite", bool(np.isfinite(out["positions"]).all()))
    if os.environ.get("STOMAX_GEOBFN_REPO"):
        root = os.environ["STOMAX_GEOBFN_REPO"]
        exp = demo.write_geobfn_demo(root, pathlib.Path(tmp) / "geobfn")
        a = get_adapter("geobfn")
        model = a.load_model(exp, checkout=root, device="cuda")
        out = a.sample_molecules(model, 8, "stomax", n_steps=50, seed=0, batch_size=8)
        print("geobfn cuda sample:", out["positions"].shape, "finite", bool(np.isfinite(out["positions"]).all()))
EOF
echo "gpu_check done, status $status (log: $OUT/gpu_check.log)"
exit $status
