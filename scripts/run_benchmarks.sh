#!/usr/bin/env bash
# Run every benchmark that the README quotes and keep their outputs under docs/benchmarks/.
#   scripts/run_benchmarks.sh            (needs ../shared/data for the real-data figures)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
out=docs/benchmarks
mkdir -p "$out"
{ echo "# $(date -u +%FT%TZ) $(uname -m), $(nproc) cores, $(free -g | awk '/Mem:/{print $2}') GB"; } > "$out/machine.txt"
OPENBLAS_NUM_THREADS=1 "$PY" -m benchmarks.synth_bench --pool 18000 --images 300 | tee "$out/synth_18000.txt"
OPENBLAS_NUM_THREADS=1 "$PY" -m benchmarks.synth_bench --pool 80000 --images 300 | tee "$out/synth_80000.txt"
OPENBLAS_NUM_THREADS=1 "$PY" -m benchmarks.synth_workers_bench | tee "$out/synth_workers.txt"
"$PY" -m benchmarks.train_bench | tee "$out/train.txt"
"$PY" -m benchmarks.train_bench --archs compact --steps 10 --batch-size 64 --num-classes 1000 --precision fp32 bf16 \
    | tee "$out/train_precision.txt"
"$PY" -m benchmarks.train_bench --archs compact --steps 10 --batch-size 64 --num-classes 1000 --precision bf16 \
    --context-blocks 0 3 --backbone-blocks 0 1 2 | tee "$out/train_grown.txt"
[ -x .venv-mediapipe/bin/python ] || scripts/mediapipe_baseline.sh  # BlazePose: the yardstick of the speed table
"$PY" -m benchmarks.infer_load --lsp ../shared/data/lspet --include-ids recipes/default/val_ids.json \
    --model-dir models/default --duration 10 --out "$out/infer_load.txt"
"$PY" -m benchmarks.pose_coverage --k 500 1000 2000 | tee "$out/pose_coverage.txt"
"$PY" -m benchmarks.crop_variants --model-dir models/default | tee "$out/crop_variants.txt"
"$PY" -m benchmarks.flip_decodes --weights models/default/weights.pt | tee "$out/flip_decodes.txt"
