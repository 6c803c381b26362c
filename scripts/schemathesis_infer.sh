#!/usr/bin/env bash
# Property-based API test of the inference service (run by `make test` after pytest).
#
# Builds the fixture model (scripts/fixture_model.py) in a temporary
# folder, starts `uvicorn services.infer.app:app` over it on a free loopback
# port, and runs schemathesis from the committed openapi/infer.json with the
# checks not_a_server_error, response_schema_conformance and
# status_code_conformance, positive and negative data, a bounded number of
# examples per operation (about 10 s). scripts/schemathesis_infer_hooks.py
# mixes real images into the uploads so that 200 answers are checked too.
# Extra arguments go to `schemathesis run`.
#
#   scripts/schemathesis_infer.sh [--hypothesis-max-examples 20]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[[ -x $PY ]] || PY=python3
SCHEMATHESIS=${SCHEMATHESIS:-$(dirname "$PY")/schemathesis}
[[ -x $SCHEMATHESIS ]] || SCHEMATHESIS=schemathesis

# schemathesis 3.x generates objects through hypothesis-jsonschema, which needs the
# old many(...).more() API that hypothesis removed in 6.170.10.
if ! "$PY" -c 'import sys; from hypothesis.internal.conjecture import utils; sys.exit(not hasattr(getattr(utils, "many", None), "more"))'; then
  echo "hypothesis $("$PY" -c 'import hypothesis; print(hypothesis.__version__)') is too new for schemathesis 3.x" \
       "(hypothesis-jsonschema needs hypothesis<6.170.10): pin it in requirements/dev.txt" >&2
  exit 2
fi

workdir=$(mktemp -d)
server_pid=""
cleanup() {
  if [[ -n $server_pid ]]; then kill "$server_pid" 2>/dev/null || true; wait "$server_pid" 2>/dev/null || true; fi
  rm -rf "$workdir"
}
trap cleanup EXIT

"$PY" -m scripts.fixture_model "$workdir/model" >/dev/null
port=$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
INFER_MODEL_DIR="$workdir/model" "$PY" -m uvicorn services.infer.app:app --host 127.0.0.1 --port "$port" \
  --log-level warning >"$workdir/server.log" 2>&1 &
server_pid=$!

base="http://127.0.0.1:$port"
for _ in $(seq 1 300); do
  if "$PY" -c "import sys, httpx; sys.exit(httpx.get('$base/readyz', timeout=1).status_code != 200)" 2>/dev/null; then
    break
  fi
  if ! kill -0 "$server_pid" 2>/dev/null; then
    echo "infer server exited:" >&2; cat "$workdir/server.log" >&2; exit 1
  fi
  sleep 0.2
done

status=0
PYTHONPATH=".${PYTHONPATH:+:$PYTHONPATH}" SCHEMATHESIS_HOOKS=scripts.schemathesis_infer_hooks "$SCHEMATHESIS" run openapi/infer.json --base-url "$base" \
  --checks not_a_server_error,response_schema_conformance,status_code_conformance \
  --data-generation-method all --hypothesis-max-examples 50 --hypothesis-seed 1 \
  --experimental=openapi-3.1 --request-timeout 10000 --show-trace "$@" || status=$?
if (( status != 0 )); then
  echo "--- server log ---" >&2; tail -n 50 "$workdir/server.log" >&2
fi
exit "$status"
