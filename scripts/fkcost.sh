#!/usr/bin/env bash
# What one unary call costs, in instructions, on each side of the unary FK throughput measurement
# (FK against Health and GetCaller): a figure that, unlike throughput on a shared 2-core machine, is the same from
# one run to the next. Valgrind's callgrind counts the instructions of `handmodel serve` (then of
# `loadgen`) during a window of steady load of one RPC, Health/Check or ForwardKinematics (the
# loadgen's requests: 64 in flight, authenticated FK, Health without a key), and
# scripts/lib/callgrind_per_call.py divides by the RPCs answered in the window. On the server it
# also splits out handmodel's own code: the auth layer (key parse, SHA-256, rate limit, deadline
# timer; without the router it wraps) and the FK handler (model lookup, validation, kinematics,
# building the answer).
#
#   bash scripts/fkcost.sh
#
# Environment (defaults): FKCOST_WINDOW (20, seconds instrumented per run), FKCOST_RPCS ("health
# fk"; "health caller fk" adds ClinicService.GetCaller, the authenticated trivial call), FKCOST_BIN_DIR (a
# directory holding `handmodel` and `loadgen` to profile instead of building this tree's).
# Needs valgrind (callgrind_control) and python3. About 3 minutes after the build.
#
# Valgrind does not run SHA-NI instructions, so sha2 takes its portable path here: the SHA-256
# figure is an upper bound of what the key check costs on a CPU with SHA-NI.
set -euo pipefail

SCRIPT_NAME=fkcost.sh
# shellcheck source=lib/server.sh
source "$(dirname "$0")/lib/server.sh"

window=${FKCOST_WINDOW:-20}
# The loadgen phases to profile, each on its own (fk is required).
rpcs=${FKCOST_RPCS:-health fk}
command -v valgrind >/dev/null && command -v callgrind_control >/dev/null ||
    die "valgrind (with callgrind_control) is needed: apt-get install valgrind"
command -v python3 >/dev/null || die "python3 is needed"

cd "$(dirname "$0")/.."
analyse="$PWD/scripts/lib/callgrind_per_call.py"
release_binaries "${FKCOST_BIN_DIR:-}"
require_binaries "$bin_dir"

tmp=$(mktemp -d "${TMPDIR:-/tmp}/handmodel-fkcost.XXXXXX")
trap_run_cleanup

callgrind=(valgrind --tool=callgrind --instr-atstart=no)

# profile SIDE RPC: one run with SIDE (server or client) under callgrind and RPC (health or fk)
# as the load; writes $tmp/SIDE-RPC.json.
profile() {
    local side=$1 rpc=$2 db="$tmp/run/handmodel.db" out="$tmp/$1-$2.callgrind" target i
    rm -rf "$tmp/run" "$tmp/server.log" "$tmp/load.out" && mkdir "$tmp/run"
    local server_cmd=("$bin_dir/handmodel") load_cmd=("$bin_dir/loadgen")
    [ "$side" = server ] && server_cmd=("${callgrind[@]}" "--callgrind-out-file=$out" "${server_cmd[@]}")
    [ "$side" = client ] && load_cmd=("${callgrind[@]}" "--callgrind-out-file=$out" "${load_cmd[@]}")
    "${server_cmd[@]}" serve --listen 127.0.0.1:0 --database "$db" \
        --rate-limit-per-key 1000000 --rate-limit-burst 1000000 \
        --log-format json --log-level warn,handmodel=info,handmodel::api=warn \
        >/dev/null 2>"$tmp/server.log" &
    server_pid=$!
    wait_for_server "$bin_dir/handmodel" "$server_pid" "$tmp/server.log"
    [ -s "$db.key" ] || die "the server's first start wrote no key file $db.key"
    # Longer than the window: the load is stopped once the profile is written.
    "${load_cmd[@]}" --addr "$addr" --key-file "$db.key" --seconds $((window + 120)) --warmup 2 \
        --skip-batch --phases "$rpc" >"$tmp/load.out" 2>"$tmp/load.err" &
    load_pid=$!
    # The setup line comes once the patient and model exist; then the warm-up.
    for ((i = 0; i < 600; i++)); do
        grep -q '^setup:' "$tmp/load.out" && break
        kill -0 "$load_pid" 2>/dev/null || die "loadgen exited during setup: $(tail -n 3 "$tmp/load.err")"
        sleep 0.1
    done
    grep -q '^setup:' "$tmp/load.out" || die "loadgen did not finish its setup within 60 s"
    sleep 3
    target=$server_pid
    [ "$side" = client ] && target=$load_pid
    callgrind_control --instr=on "$target" >/dev/null 2>&1
    sleep "$window"
    callgrind_control --instr=off "$target" >/dev/null 2>&1
    callgrind_control --dump "$target" >/dev/null 2>&1
    kill -0 "$load_pid" 2>/dev/null || die "loadgen stopped before the window ended: $(tail -n 3 "$tmp/load.err")"
    stop_run "$load_pid" "$server_pid"
    load_pid=""
    server_pid=""
    # The dump is part 1 (the profile written at exit is part 0, or unnumbered).
    [ -s "$out.1" ] || die "callgrind wrote no dump $out.1"
    local parts=()
    if [ "$side" = server ]; then
        parts=(--part 'auth_layer=^<handmodel::api::auth::Auth<S> as tower_service::Service'
            --minus 'auth_layer=^<tonic::service::router::Routes'
            --part 'sha256=^sha2::'
            --part 'fk_handler=^<handmodel::api::kinematics::Kinematics as [^>]*KinematicsService>::forward_kinematics'
            --part 'caller_handler=^<handmodel::api::clinic::Clinics as [^>]*ClinicService>::get_caller')
    fi
    python3 "$analyse" "$out.1" "${parts[@]}" >"$tmp/$side-$rpc.json"
    log "$side under callgrind, $rpc load: $(cat "$tmp/$side-$rpc.json")"
}

log "load average $(cut -d' ' -f1-3 /proc/loadavg); $window s instrumented per run; RPCs: $rpcs"
for side in server client; do
    for rpc in $rpcs; do
        profile "$side" "$rpc"
    done
done

# shellcheck disable=SC2086 # the RPC list, word-split on purpose
python3 - "$tmp" $rpcs <<'EOF'
import json, sys
tmp, rpcs = sys.argv[1], sys.argv[2:]
label = {"health": "Health", "caller": "GetCaller", "fk": "FK"}
d = {}
for side in ("server", "client"):
    for rpc in rpcs:
        d[side, rpc] = json.load(open(f"{tmp}/{side}-{rpc}.json"))
per = {k: v["ir_per_rpc"] for k, v in d.items()}
for rpc in rpcs:
    per["both", rpc] = per["server", rpc] + per["client", rpc]
bases = [r for r in rpcs if r != "fk"]
print("instructions per call (callgrind Ir; RPCs counted in the window)")
head = "".join(f"{label[r]:>11}" for r in rpcs) + "".join(f"{label[b] + '/FK':>14}" for b in bases)
print(f"{'':8}{head}")
for side in ("server", "client", "both"):
    row = "".join(f"{per[side, r]:11.0f}" for r in rpcs)
    row += "".join(f"{per[side, b] / per[side, 'fk']:14.3f}" for b in bases)
    print(f"{side:8}{row}")
parts = d["server", "fk"]["parts"]
ours = parts["auth_layer"] + parts["fk_handler"]
print(f"server FK call: auth layer {parts['auth_layer']:.0f} (of which SHA-256 {parts['sha256']:.0f}, "
      f"portable code under valgrind), FK handler {parts['fk_handler']:.0f}")
if "caller" in rpcs:
    c = d["server", "caller"]["parts"]
    print(f"server GetCaller call: auth layer {c['auth_layer']:.0f} (of which SHA-256 {c['sha256']:.0f}), "
          f"GetCaller handler {c['caller_handler']:.0f}")
if "health" in rpcs:
    h = per["both", "health"]
    print(f"with none of handmodel's own code on the server: server "
          f"{per['server', 'health'] / (per['server', 'fk'] - ours):.3f}, both {h / (per['both', 'fk'] - ours):.3f}")
EOF
