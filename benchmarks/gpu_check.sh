#!/usr/bin/env bash
# The prepared GPU benchmark (README, "GPU"): run from the repository root on a machine with CUDA,
# a CUDA build of torch and (optionally) EDM / GeoBFN checkouts:
#
#   STOMAX_EDM_REPO=~/e3_diffusion_for_molecules STOMAX_GEOBFN_REPO=~/GeoBFN bash benchmarks/gpu_check.sh [OUT.json]
#
# Writes one JSON (benchmarks/gpu.py's docstring lists its parts) and a log beside it.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-gpu.json}
python - <<'PY' || { echo "no CUDA device: this script is for a GPU machine (python benchmarks/gpu.py --device cpu --smoke checks the script)"; exit 1; }
import torch
assert torch.cuda.is_available()
print("device:", torch.cuda.get_device_name(0), "| torch", torch.__version__)
PY
timeout 480 python benchmarks/gpu.py --out "$OUT" 2>&1 | tee "${OUT%.json}.log"
