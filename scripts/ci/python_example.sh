#!/usr/bin/env bash
# Runs examples/clinic_client.py against fresh servers, so that the example cannot rot:
#
#   bash scripts/ci/python_example.sh [path/to/handmodel]     (default target/debug/handmodel)
#
# It builds nothing: give it a built server binary. The virtualenv is $HANDMODEL_CI_VENV
# (default target/ci-venv, the one .ci/run uses; created when missing), filled from
# examples/requirements.txt (whose pins must equal those of tests/python/requirements.txt, which
# shares the virtualenv in CI). Two runs, each against a server started on a free loopback port,
# both on one fresh temporary database (the second server finds the key the first one wrote):
#   1. plaintext; the example finds the server and the key as a user's shell gives them
#      (HANDMODEL_ADDR, HANDMODEL_KEY_FILE = the key file the server's first start wrote);
#   2. mutual TLS with a throwaway CA made by openssl; the address from --addr, the key from
#      HANDMODEL_KEY, the server name from --tls-domain.
# Each run must exit 0, print every step's line with the expected content, and write an SVG
# chart; each server must exit 0 on SIGTERM. Any failure ends the script with a message and a
# non-zero status; the temporary directory is removed either way.
set -euo pipefail
cd "$(dirname "$0")/../.."
repo=$(pwd)

binary=${1:-target/debug/handmodel}
venv=${HANDMODEL_CI_VENV:-target/ci-venv}

fail() {
  echo "python example: FAIL: $*" >&2
  exit 1
}

[[ -x "$binary" && -f "$binary" ]] || fail "$binary is not an executable file (cargo build --bin handmodel first)"
binary=$(cd "$(dirname "$binary")" && pwd)/$(basename "$binary")
command -v openssl >/dev/null || fail "openssl is needed for the TLS run's certificates"

# The example pins what the client tests pin (they share CI's virtualenv): a bump of one file
# without the other fails here rather than installing two versions in turn.
while IFS='=' read -r pkg _ version; do
  theirs=$(grep -E "^${pkg}==" tests/python/requirements.txt | cut -d= -f3 || true)
  [[ -z "$theirs" || "$theirs" == "$version" ]] \
    || fail "examples/requirements.txt pins $pkg==$version, tests/python/requirements.txt $pkg==$theirs"
done < <(grep -E '^[A-Za-z0-9_.-]+==' examples/requirements.txt)

echo "== python example: virtualenv $venv from examples/requirements.txt"
if ! "$venv/bin/python" -c 'import sys' 2>/dev/null; then
  rm -rf "$venv"
  python3 -m venv "$venv" || fail "cannot create a virtualenv with python3 -m venv"
fi
"$venv/bin/python" -m pip install --disable-pip-version-check --no-input -q -r examples/requirements.txt \
  || fail "pip install -r examples/requirements.txt failed"
python=$(cd "$venv/bin" && pwd)/python

tmp=$(mktemp -d "${TMPDIR:-/tmp}/handmodel-pyexample.XXXXXX")
server_pid=
cleanup() {
  local rc=$?
  if [[ -n "$server_pid" ]] && kill -0 "$server_pid" 2>/dev/null; then
    kill -KILL "$server_pid" 2>/dev/null || true
    wait "$server_pid" 2>/dev/null || true
  fi
  if [[ $rc -ne 0 ]]; then
    for f in "$tmp"/server-*.log "$tmp"/example-*.out "$tmp"/example-*.err; do
      [[ -s "$f" ]] && { echo "---- $(basename "$f") (last 40 lines)" >&2; tail -n 40 "$f" >&2; }
    done
  fi
  rm -rf "$tmp"
  exit $rc
}
trap cleanup EXIT

free_port() {
  "$python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

# start_server NAME [serve flags...]: starts `handmodel serve` on a free port with the database
# $tmp/db/handmodel.db, waits for health SERVING (asked with the same TLS flags as HEALTH_FLAGS),
# and sets server_pid and addr. The server's configuration comes from its flags only: no
# HANDMODEL_* of the caller's environment reaches it.
start_server() {
  local name=$1
  shift
  local log="$tmp/server-$name.log"
  local scrub=()
  local v
  for v in $(compgen -e); do [[ $v == HANDMODEL_* ]] && scrub+=(-u "$v"); done
  local attempt
  for attempt in 1 2 3; do
    addr="127.0.0.1:$(free_port)"
    env "${scrub[@]}" NO_COLOR=1 HANDMODEL_LOG=info \
      "$binary" serve --listen "$addr" --database "$tmp/db/handmodel.db" "$@" >>"$log" 2>&1 &
    server_pid=$!
    local deadline=$((SECONDS + 60))
    while ((SECONDS < deadline)); do
      if ! kill -0 "$server_pid" 2>/dev/null; then
        break
      fi
      if env "${scrub[@]}" "$binary" health --addr "$addr" --timeout-s 1 "${HEALTH_FLAGS[@]}" >/dev/null 2>&1; then
        echo "== python example: server ($name) SERVING on $addr (pid $server_pid)"
        return 0
      fi
      sleep 0.2
    done
    if kill -0 "$server_pid" 2>/dev/null; then
      fail "server ($name) not SERVING on $addr within 60 s (see server-$name.log below)"
    fi
    wait "$server_pid" && rc=0 || rc=$?
    server_pid=
    # A port taken between free_port and the bind is worth another try.
    if grep -q "cannot listen" "$log" && [[ $attempt -lt 3 ]]; then
      echo "port of $addr was taken; retrying"
      continue
    fi
    fail "server ($name) exited with $rc before it was ready (see server-$name.log below)"
  done
}

stop_server() {
  local name=$1
  kill -TERM "$server_pid"
  local rc=0
  wait "$server_pid" || rc=$?
  server_pid=
  [[ $rc -eq 0 ]] || fail "server ($name) exited with $rc after SIGTERM (expected 0)"
  echo "== python example: server ($name) exited 0 after SIGTERM"
}

# expect FILE REGEX COUNT WHAT: FILE has exactly COUNT lines matching the extended REGEX.
expect() {
  local n
  n=$(grep -cE -- "$2" "$1" || true)
  [[ "$n" -eq "$3" ]] || fail "$(basename "$1"): expected $3 line(s) with $4 (/$2/), found $n"
}

# check_run NAME: the example's output and chart of one run.
check_run() {
  local out="$tmp/example-$1.out" chart="$tmp/progress-$1.svg"
  local name='patients/[0-9a-f-]{36}'
  expect "$out" "^caller +clinic [0-9a-f-]{36}, role KEY_ROLE_READ_WRITE," 1 "the caller's clinic and role"
  expect "$out" "^patient +$name \(clinic reference EXAMPLE-000[12]\)$" 1 "the new patient"
  expect "$out" "^model +$name/models/1: hand length 0.185 m, index metacarpal 0.06919 m \(buchholz_1992: 0.374 x hand length\)$" \
    1 "model version 1 and its provenance"
  expect "$out" "^fk +index MCP at 45.0 deg: index tip at \(0.06[0-9]+, -0.12[0-9]+, 0.03[0-9]+\) m" 1 "the index fingertip"
  expect "$out" "^ik +IK_STATUS_CONVERGED, residual [0-9.]+e-(0[7-9]|1[0-9]) m after [0-9]+ iterations: index MCP 45.000 deg$" \
    1 "IK back to 45 deg within 1e-7 m"
  expect "$out" "^refused +OUT_OF_RANGE: input.q.values: IndexMCP_FE .*\(reason JOINT_OUT_OF_ROM," 1 "the out-of-range refusal"
  expect "$out" "^recording +$name/recordings/[0-9a-f-]{36}: RECORDING_KIND_ORIENTATION, 800 samples over 7.99 s$" \
    1 "the uploaded recording"
  expect "$out" "^identify +axis \(0.99[0-9]+, 0.0[0-9]+, 0.0[0-9]+\) .*CALIBRATION_QUALITY_GOOD$" 1 "a good PIP axis"
  expect "$out" "^calibrated +$name/models/2 \(calibration of IndexPIP" 1 "calibrated version 2"
  expect "$out" "^recorded +$name/sessions/[0-9a-f-]{36}: 5 chunks acknowledged, 900 samples stored$" 3 "three recorded sessions"
  expect "$out" "^closed +900 samples: index TAM [0-9.]+ deg = [0-9.]+ % of 260 deg \(TAM_GRADE_[A-Z]+\), 3 repetitions$" \
    3 "three closed sessions of 3 repetitions"
  expect "$out" "^progress +index TAM: 3 sessions, baseline [0-9.]+ %, change \+[0-9.]+ %, trend \+[0-9.]+ %/week$" \
    1 "the progress, rising"
  expect "$out" "^chart +.*progress-$1.svg \([0-9]+ bytes, 1 series\)$" 1 "the saved chart"
  expect "$out" "^live +180 frames answered, 0 dropped, " 1 "every glove frame answered over StreamKinematics"
  [[ "$(tail -n 1 "$out")" == "done" ]] || fail "example-$1.out: the last line is not 'done'"
  [[ -s "$chart" ]] || fail "no chart file $chart"
  "$python" - "$chart" <<'EOF' || fail "$chart is not an SVG document"
import sys
import xml.etree.ElementTree as ET

root = ET.parse(sys.argv[1]).getroot()
assert root.tag == "{http://www.w3.org/2000/svg}svg", f"root element {root.tag}"
assert len(list(root.iter())) > 10, "an SVG with almost nothing in it"
EOF
  echo "== python example ($1): every step answered as expected; chart $(wc -c <"$chart") bytes of SVG"
}

mkdir -p "$tmp/db" "$tmp/client"

# ---- 1. plaintext, address and key file from the environment
HEALTH_FLAGS=()
start_server plain
key_file="$tmp/db/handmodel.db.key"
[[ -s "$key_file" ]] || fail "the server's first start wrote no key file $key_file"
echo "== python example: examples/clinic_client.py against $addr (plaintext)"
(cd "$tmp/client" && env -u HANDMODEL_KEY HANDMODEL_ADDR="$addr" HANDMODEL_KEY_FILE="$key_file" \
  "$python" "$repo/examples/clinic_client.py" --chart "$tmp/progress-plain.svg" \
  >"$tmp/example-plain.out" 2>"$tmp/example-plain.err") \
  || fail "examples/clinic_client.py (plaintext) exited with $? (its output below)"
cat "$tmp/example-plain.out"
check_run plain
stop_server plain

# ---- 2. mutual TLS: a throwaway CA, a server certificate for "localhost" and a client certificate
pki="$tmp/pki"
mkdir -p "$pki"
ec=(-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes)
openssl req -x509 "${ec[@]}" -keyout "$pki/ca.key" -out "$pki/ca.pem" -days 2 -subj "/CN=handmodel example CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign" 2>"$pki/openssl.log" \
  || fail "openssl could not make the CA: $(cat "$pki/openssl.log")"
leaf() { # leaf NAME SUBJECT EXTENSIONS: a key and a certificate signed by the CA
  printf '%b' "$3" >"$pki/$1.ext"
  if ! openssl req "${ec[@]}" -keyout "$pki/$1.key" -out "$pki/$1.csr" -subj "$2" 2>>"$pki/openssl.log" \
    || ! openssl x509 -req -in "$pki/$1.csr" -CA "$pki/ca.pem" -CAkey "$pki/ca.key" -CAcreateserial \
      -out "$pki/$1.pem" -days 2 -extfile "$pki/$1.ext" 2>>"$pki/openssl.log"; then
    fail "openssl could not make the $1 certificate: $(cat "$pki/openssl.log")"
  fi
}
# Only the DNS name, not 127.0.0.1: the client must check the name given with --tls-domain.
leaf server "/CN=localhost" "basicConstraints=CA:FALSE\nsubjectAltName=DNS:localhost\nextendedKeyUsage=serverAuth\n"
leaf client "/CN=clinic client" "basicConstraints=CA:FALSE\nextendedKeyUsage=clientAuth\n"

HEALTH_FLAGS=(--tls-ca "$pki/ca.pem" --tls-domain localhost
  --tls-client-cert "$pki/client.pem" --tls-client-key "$pki/client.key")
start_server tls --tls-cert "$pki/server.pem" --tls-key "$pki/server.key" --tls-client-ca "$pki/ca.pem"
echo "== python example: examples/clinic_client.py against $addr (mutual TLS)"
(cd "$tmp/client" && env -u HANDMODEL_ADDR -u HANDMODEL_KEY_FILE HANDMODEL_KEY="$(cat "$key_file")" \
  "$python" "$repo/examples/clinic_client.py" --addr "$addr" --tls-ca "$pki/ca.pem" --tls-domain localhost \
  --tls-client-cert "$pki/client.pem" --tls-client-key "$pki/client.key" \
  --reference EXAMPLE-0002 --chart "$tmp/progress-tls.svg" \
  >"$tmp/example-tls.out" 2>"$tmp/example-tls.err") \
  || fail "examples/clinic_client.py (mutual TLS) exited with $? (its output below)"
cat "$tmp/example-tls.out"
check_run tls
stop_server tls

echo "== python example: passed (plaintext and mutual TLS)"
