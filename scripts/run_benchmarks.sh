#!/usr/bin/env bash
# Run every benchmark that the README quotes and keep their outputs under docs/benchmarks/.
#   scripts/run_benchmarks.sh            (needs ../shared/data for the real-data figures)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
out=docs/benchmarks
mkdir -p "$out"
{ echo "# $(date -u +%FT%TZ) $(uname -m), $(nproc) cores, $(free -g | awk '/Mem:/{print $2}') GB"; } > "$out/machine.txt"
OPENBLAS_NUM_THREADS=1 "$PY" benchmarks/synth_bench.py --pool 18000 --images 300 | tee "$out/synth_18000.txt"
OPENBLAS_NUM_THREADS=1 "$PY" benchmarks/synth_bench.py --pool 80000 --images 300 | tee "$out/synth_80000.txt"
OPENBLAS_NUM_THREADS=1 "$PY" benchmarks/synth_workers_bench.py | tee "$out/synth_workers.txt"
"$PY" benchmarks/train_bench.py | tee "$out/train.txt"
"$PY" benchmarks/train_bench.py --archs compact --steps 10 --batch-size 64 --num-classes 1000 --precision fp32 bf16 \
    | tee "$out/train_precision.txt"
"$PY" benchmarks/train_bench.py --archs compact --steps 10 --batch-size 64 --num-classes 1000 --precision bf16 \
    --context-blocks 0 3 --backbone-blocks 0 1 2 | tee "$out/train_grown.txt"
"$PY" benchmarks/infer_load.py --model-dir models/default --duration 10 | tee "$out/infer_load.txt"
"$PY" benchmarks/pose_coverage.py --k 500 1000 2000 | tee "$out/pose_coverage.txt"
"$PY" benchmarks/crop_variants.py --model-dir models/default | tee "$out/crop_variants.txt"
"$PY" benchmarks/flip_decodes.py --weights models/default/weights.pt | tee "$out/flip_decodes.txt"
