#!/usr/bin/env bash
# Run the benchmarks that the README quotes and keep their outputs under docs/benchmarks/, each file
# headed by its command, the commit, the date and the CPU that produced it.
#   scripts/run_benchmarks.sh            (needs ../shared/data for the real-data figures)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
out=docs/benchmarks
mkdir -p "$out"
cpu=$( (lscpu 2>/dev/null | sed -n 's/^Model name: *//p' | head -1) || true)
stamp() {  # stamp FILE COMMAND...: run COMMAND, its output in FILE under a header line
    local file=$1; shift
    { echo "# $*"
      echo "# commit $(git rev-parse --short=12 HEAD), $(date -u +%FT%TZ); CPU: ${cpu:-$(uname -m)}, $(nproc) cores"
      "$@"; } | tee "$out/$file"
}
OPENBLAS_NUM_THREADS=1 stamp synth_bench.txt "$PY" -m benchmarks.synth_bench --pools 18000 80000 --images 300
OPENBLAS_NUM_THREADS=1 stamp synth_workers.txt "$PY" -m benchmarks.synth_workers_bench
stamp train_speed.txt "$PY" -m benchmarks.train_bench --archs compact --steps 10 --batch-size 64 --num-classes 1000 \
    --precision fp32 bf16 --context-blocks 3 --backbone-blocks 2 --global-context 1 --refine-blocks 0 3
[ -x .venv-mediapipe/bin/python ] || scripts/mediapipe_baseline.sh  # BlazePose: the yardstick of the speed table
"$PY" -m benchmarks.infer_load --lsp ../shared/data/lspet --include-ids recipes/default/val_ids.json \
    --model-dir models/default --duration 10 --out "$out/infer_load.txt"
stamp pose_coverage.txt "$PY" -m benchmarks.pose_coverage --k 500 1000 2000
stamp crop_variants.txt "$PY" -m benchmarks.crop_variants --model-dir models/default
stamp flip_decodes.txt "$PY" -m benchmarks.flip_decodes --weights models/default/weights.pt
