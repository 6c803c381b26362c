#!/usr/bin/env bash
# The MediaPipe BlazePose baseline on the held-out real LSPET photos, in its own venv
# (.venv-mediapipe: mediapipe's pins must not reach the main one).
#   scripts/mediapipe_baseline.sh [OUT.json]      (default var/eval_mediapipe.json; needs ../shared/data)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=.venv-mediapipe
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q -r requirements/mediapipe.txt
"$venv/bin/python" -m services.train eval --mediapipe --lsp ../shared/data/lspet \
    --include-ids recipes/default/val_ids.json --out "${1:-var/eval_mediapipe.json}"
