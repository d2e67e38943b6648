#!/usr/bin/env bash
# Soak test on loopback: builds handmodel and soak, starts `handmodel serve` on a fresh database
# in a temporary directory with 4 clinics (one read-write key each, made with the admin CLI) and
# a per-key rate limit low enough to be hit, runs `soak` (64 clients mixing writes and reads,
# leak probes across clinics, a final check of every acknowledged write), then stops the server
# with SIGTERM and requires exit code 0. Exits non-zero when anything failed.
#
#   bash scripts/soak.sh                         # release build, 60 s
#   SOAK_PROFILE=debug SOAK_SECONDS=20 bash scripts/soak.sh
#
# Environment (defaults): SOAK_SECONDS (60), SOAK_PROFILE (release | debug), SOAK_CLIENTS (64),
# SOAK_CLINICS (4), SOAK_RATE_LIMIT (500 requests/s per key), SOAK_RATE_BURST (50),
# SOAK_FANOUT (3 x the burst: calls one task per clinic sends at once every 10 s),
# SOAK_SEED (from the clock), SOAK_SERVER_LOG (tracing filter of the server),
# SOAK_KEEP=1 keeps the temporary directory (database, keys, server log).
set -euo pipefail

SCRIPT_NAME=soak.sh
# shellcheck source=lib/server.sh
source "$(dirname "$0")/lib/server.sh"

SECONDS_LOAD=${SOAK_SECONDS:-60}
PROFILE=${SOAK_PROFILE:-release}
CLIENTS=${SOAK_CLIENTS:-64}
CLINICS=${SOAK_CLINICS:-4}
RATE_LIMIT=${SOAK_RATE_LIMIT:-500}
RATE_BURST=${SOAK_RATE_BURST:-50}
# Calls of the periodic fan-outs (several times the burst: the rate limit is surely hit).
FANOUT=${SOAK_FANOUT:-$((3 * RATE_BURST))}
# Startup and warnings; not one line per refused or failed call.
SERVER_LOG=${SOAK_SERVER_LOG:-warn,handmodel=info,handmodel::api=warn}

case "$SECONDS_LOAD" in
'' | *[!0-9]*) die "SOAK_SECONDS must be a whole number of seconds (got '$SECONDS_LOAD')" ;;
esac
case "$PROFILE" in
release) build_flags=(--release) ;;
debug) build_flags=() ;;
*) die "SOAK_PROFILE must be release or debug (got '$PROFILE')" ;;
esac

cd "$(dirname "$0")/.."
t_start=$(date +%s)

log "building ($PROFILE): cargo build ${build_flags[*]} --workspace --bin handmodel --bin soak"
cargo build "${build_flags[@]}" --workspace --bin handmodel --bin soak
bin_dir="${CARGO_TARGET_DIR:-target}/$PROFILE"
handmodel="$bin_dir/handmodel"
soak="$bin_dir/soak"
[ -x "$handmodel" ] && [ -x "$soak" ] || die "binaries not found in $bin_dir"
t_built=$(date +%s)

tmp=$(mktemp -d "${TMPDIR:-/tmp}/handmodel-soak.XXXXXX")
server_pid=""
soak_pid=""

cleanup() {
    local rc=$?
    stop_run "$soak_pid" "$server_pid"
    if [ "${SOAK_KEEP:-0}" = 1 ] || [ "$rc" -ne 0 ]; then
        log "kept $tmp (database, keys, server log)"
        show_server_log_on_failure "$rc" "$tmp"
    else
        rm -rf "$tmp"
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

db="$tmp/handmodel.db"
mkdir -m 700 "$tmp/keys"
for ((i = 1; i <= CLINICS; i++)); do
    clinic=$("$handmodel" admin --database "$db" create-clinic "soak clinic $i")
    "$handmodel" admin --database "$db" create-key --clinic "$clinic" --role read-write \
        --label "soak" --out "$tmp/keys/clinic-$i.key" >/dev/null
    log "clinic $i: $clinic"
done

# Port 0: the server picks a free loopback port and logs it.
"$handmodel" serve --listen 127.0.0.1:0 --database "$db" --key-file "$tmp/first.key" \
    --log-format json --log-level "$SERVER_LOG" \
    --rate-limit-per-key "$RATE_LIMIT" --rate-limit-burst "$RATE_BURST" \
    >"$tmp/server.out" 2>"$tmp/server.log" &
server_pid=$!

wait_for_server "$handmodel" "$server_pid" "$tmp/server.log"
log "server $server_pid SERVING on $addr (rate limit $RATE_LIMIT/s per key, burst $RATE_BURST)"

soak_args=(--addr "$addr" --keys-dir "$tmp/keys" --clients "$CLIENTS" --seconds "$SECONDS_LOAD"
    --fanout "$FANOUT" --require-rate-limited)
[ -n "${SOAK_SEED:-}" ] && soak_args+=(--seed "$SOAK_SEED")
# The soak bounds its own calls (deadlines, retry windows); this bounds it as a whole.
limit=$((SECONDS_LOAD + 300))
t_soak=$(date +%s)
soak_rc=0
# In the background so that a signal to this script is handled at once (the trap stops both).
timeout --signal=TERM --kill-after=10 "$limit" "$soak" "${soak_args[@]}" &
soak_pid=$!
wait "$soak_pid" || soak_rc=$?
soak_pid=""
t_soaked=$(date +%s)

# The server must still be up, and stop cleanly on SIGTERM.
kill -0 "$server_pid" 2>/dev/null || die "the server died during the soak"
pid=$server_pid
stop_server "$pid"
server_rc=0
wait "$pid" || server_rc=$?
server_pid=""
t_end=$(date +%s)

log "timings: build $((t_built - t_start)) s, soak $((t_soaked - t_soak)) s, total $((t_end - t_start)) s"
[ "$soak_rc" -eq 124 ] && die "soak did not finish within $limit s"
[ "$soak_rc" -eq 0 ] || die "soak failed (exit code $soak_rc)"
[ "$server_rc" -eq 0 ] || die "the server exited with $server_rc after SIGTERM (expected 0)"
fail_on_logged_errors "$tmp/server.log"
log "PASS"
