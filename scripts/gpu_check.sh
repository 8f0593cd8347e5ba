#!/usr/bin/env bash
# GPU check for CCNeXt (issue 10, item 5): on a machine with an NVIDIA GPU, compares every GPU runtime
# (torch fp32 / fp16 / bf16 autocast, ONNX Runtime CUDA/TensorRT EPs when installed) with the CPU fp32
# network (max |sigma difference| <= 1e-2) and prints latency at 640x192 and 1280x384.
#
#   bash scripts/gpu_check.sh [--sizes 640x192,1280x384] [--runs 10] [--no-onnx] [--allow-cpu]
#
# Python: $PYTHON if set; else a python3 whose torch sees CUDA; else this repo's .venv (made by
# scripts/setup.sh if absent; that venv has the CPU torch, so it can only report "no CUDA device").
# The repo is used from its source tree (PYTHONPATH), nothing is installed into an existing Python.
# Exit: 0 all pass, 1 a check failed, 2 bad arguments, 3 no CUDA device, 124 over the 5-minute limit.
set -uo pipefail
cd "$(dirname "$0")/.."

has_cuda() { "$1" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; }

python="${PYTHON:-}"
if [ -z "$python" ]; then
    for candidate in python3 python; do
        if command -v "$candidate" >/dev/null && has_cuda "$candidate"; then python="$candidate"; break; fi
    done
fi
if [ -z "$python" ]; then
    [ -x .venv/bin/python ] || bash scripts/setup.sh || { echo "error: scripts/setup.sh failed" >&2; exit 2; }
    python=.venv/bin/python
fi
echo "gpu_check: $("$python" -c 'import sys, torch; print(sys.executable, "torch", torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available())' 2>&1)"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
export CCNEXT_CACHE_DIR="${CCNEXT_CACHE_DIR:-$(mktemp -d)}"
PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" timeout 300 "$python" -m ccnext_core.evaluation.gpucheck "$@"
