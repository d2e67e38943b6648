#!/usr/bin/env bash
# Python client tests of the gRPC service, for a developer's machine.
#
#   bash tests/python/run.sh [path/to/handmodel]
#
# Without an argument it builds and uses target/debug/handmodel. The virtualenv is
# $HANDMODEL_PY_VENV (default target/py-venv, never committed); it is created, and refilled from
# tests/python/requirements.txt whenever that file changes. CI (.ci/run) does the same steps
# with target/ci-venv.
set -euo pipefail
cd "$(dirname "$0")/../.."

venv=${HANDMODEL_PY_VENV:-target/py-venv}
python=${PYTHON:-python3}
req=tests/python/requirements.txt

if [[ $# -ge 1 ]]; then
  binary=$1
else
  echo "== cargo build --bin handmodel"
  cargo build --bin handmodel
  binary=target/debug/handmodel
fi

stamp="$venv/.requirements.sha256"
want=$(sha256sum "$req" | cut -d' ' -f1)
if [[ ! -x "$venv/bin/python" ]] || [[ "$(cat "$stamp" 2>/dev/null)" != "$want" ]]; then
  echo "== virtualenv $venv from $req"
  "$python" -m venv "$venv"
  "$venv/bin/python" -m pip install --disable-pip-version-check --no-input -q -r "$req"
  echo "$want" > "$stamp"
fi

exec "$venv/bin/python" tests/python/run_client_tests.py "$binary"
