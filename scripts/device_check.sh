#!/usr/bin/env bash
# GPU checks in one go: the CUDA tests, the speed table (paper, Table I) and the cost of one BPTT
# iteration per gradient mode, all written under $OUT (default results/device_check).
#   bash scripts/device_check.sh            # about 6-8 minutes on one H100 (compiles included)
#   QUICK=1 bash scripts/device_check.sh    # the tests and a 100/1,000-env speed table only
set -euo pipefail
OUT="${OUT:-results/device_check}"
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.csv" 2>&1 || true
python -c "import torch; print(torch.__version__, torch.cuda.get_device_name(0))" | tee "$OUT/torch.txt"

python -m pytest -q tests/test_cuda.py 2>&1 | tee "$OUT/test_cuda.txt"

if [ "${QUICK:-0}" = "1" ]; then ENVS="100,1000"; else ENVS="1,10,100,1000,10000"; fi
# one compiled kernel for every batch size (--dynamic): one compilation per mode, not per cell
python -m quadtorch.bench.sim_speed --device cuda --dynamic --envs "$ENVS" --modes sim,rollout,simple,lagged,full \
    --repeats 3 --json "$OUT/sim_speed_cuda.json" 2> "$OUT/sim_speed_cuda.log" | tee "$OUT/sim_speed_cuda.md"

if [ "${QUICK:-0}" != "1" ]; then
  python -m quadtorch.bench.iteration_cost --iterations 12 --json "$OUT/iteration_cost_cuda.json" -- device=cuda \
      2> "$OUT/iteration_cost_cuda.log" | tee "$OUT/iteration_cost_cuda.md"
fi
