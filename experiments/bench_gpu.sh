#!/usr/bin/env bash
# The throughput benchmark on an NVIDIA GPU, unchanged from the CPU one (experiments/bench_throughput.py):
# the periodic frictional Hertz-Mindlin lattice in 2D and 3D, 10^5 to 10^7 particles, float32 and float64,
# each case in its own process, on the jax.numpy pair pass (the fused pass is CPU-only) and the neighbor
# build that `neighbors.build = "auto"` picks. Writes experiments/results/throughput_gpu.json and .png
# (rates, host and device peak memory, rebuild cost) and prints the table.
#
#   python3 -m venv .venv && .venv/bin/pip install -e ".[gpu]"     # once, with network access
#   experiments/bench_gpu.sh                                       # then, on the GPU machine
#   experiments/bench_gpu.sh --sizes 1000000 --dims 3              # any bench_throughput.py option
#
# Exits 3, running nothing, when JAX sees no GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
if ! "$PY" -c 'import jax, sys; d = jax.devices()[0]; print(f"device: {d.device_kind} ({d.platform})"); sys.exit(d.platform != "gpu")'; then
    echo "bench_gpu.sh: JAX sees no GPU (install the gpu extra: .venv/bin/pip install -e \".[gpu]\")" >&2
    exit 3
fi
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
exec "$PY" experiments/bench_throughput.py --dims 2 3 --sizes 100000 1000000 10000000 \
    --precisions float32 float64 --builds auto --out experiments/results/throughput_gpu "$@"
