#!/usr/bin/env bash
# The GPU numbers of docs/benchmarks.md in one batched run (about 3 min on one H100/H200).
#   OUT=results_dir bash benchmarks/gpu_numbers.sh
# Each step has its own time limit so one that stalls does not take the others with it; the
# results are JSON files in $OUT and a log of everything printed.
set -u
OUT=${OUT:-gpu_numbers}
mkdir -p "$OUT"
cd "$(dirname "$0")/.."
{
  date -u
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python3 -c "import jax, scipy, h5py; print('jax', jax.__version__, jax.devices())"
  python3 -c "import torch; print('torch', torch.__version__, torch.cuda.is_available())" \
    || echo "torch: not importable here (no PyTorch peer on this machine)"
  timeout 90 python3 benchmarks/bc_train.py --seeds 1 1000 4000 --grid-seeds 50 --no-torch \
    --steps 500 --repeats 2 --out "$OUT/bc_xla.json" || echo "bc_train xla: rc=$?"
  timeout 90 python3 benchmarks/env_step.py --task all --batch 1024,8192 --steps 50 --no-c \
    --timeout 40 --json "$OUT/env_step.json" || echo "env_step: rc=$?"
  date -u
} 2>&1 | tee "$OUT/log.txt"
