#!/usr/bin/env bash
# SessionService benchmarks on loopback: builds the release
# binaries, starts `handmodel serve` on a fresh database in a temporary directory with
# `--synchronous-full` (every acknowledged chunk fsynced), no effective rate limit and 32 streams
# per clinic, waits until it answers SERVING, runs `sessionload` (ingest on one stream and on 16,
# CloseSession of 30-minute sessions, GetProgress over 100 sessions; it prints a table of the
# figures against the targets), then stops the server with SIGTERM and deletes the directory.
# Exits non-zero when a correctness check of sessionload failed or the server misbehaved (a
# missed target is reported in the table, not an error).
#
#   bash scripts/sessionload.sh
#   SESSIONLOAD_ARGS="--phases ingest --samples 200000" bash scripts/sessionload.sh
#
# Environment (defaults): SESSIONLOAD_ARGS (extra sessionload arguments, e.g. --phases, --samples,
# --window, --channels), SESSIONLOAD_BIN_DIR (a directory holding `handmodel` and `sessionload`
# to run instead of building this tree's: how a baseline is measured in the same sitting),
# SESSIONLOAD_SERVER_LOG (tracing filter of the server),
# SESSIONLOAD_KEEP=1 keeps the temporary directory (database, key, server log),
# TMPDIR (where the temporary directory goes: the database's disk is the one measured; the
# default run writes about 1 GB).
set -euo pipefail

SCRIPT_NAME=sessionload.sh
# shellcheck source=lib/server.sh
source "$(dirname "$0")/lib/server.sh"

SERVER_LOG=${SESSIONLOAD_SERVER_LOG:-warn,handmodel=info,handmodel::api=warn}
# Word-split on purpose: a list of arguments.
read -r -a extra_args <<<"${SESSIONLOAD_ARGS:-}"

cd "$(dirname "$0")/.."
t_start=$(date +%s)

if [ -n "${SESSIONLOAD_BIN_DIR:-}" ]; then
    # Binaries built elsewhere (e.g. a baseline commit's), used as they are.
    bin_dir=$SESSIONLOAD_BIN_DIR
    log "using the binaries in $bin_dir (no build)"
else
    log "building: cargo build --release --workspace --bins"
    cargo build --release --workspace --bins
    bin_dir="${CARGO_TARGET_DIR:-target}/release"
fi
handmodel="$bin_dir/handmodel"
sessionload="$bin_dir/sessionload"
[ -x "$handmodel" ] && [ -x "$sessionload" ] || die "binaries not found in $bin_dir"
t_built=$(date +%s)

tmp=$(mktemp -d "${TMPDIR:-/tmp}/handmodel-sessionload.XXXXXX")
server_pid=""
load_pid=""

cleanup() {
    local rc=$?
    stop_run "$load_pid" "$server_pid"
    if [ "${SESSIONLOAD_KEEP:-0}" = 1 ]; then
        log "kept $tmp (database, key, server log)"
    else
        show_server_log_on_failure "$rc" "$tmp"
        rm -rf "$tmp"
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

db="$tmp/handmodel.db"
# Port 0: the server picks a free loopback port and logs it. Its first start writes the first
# clinic's key to "$db.key".
"$handmodel" serve --listen 127.0.0.1:0 --database "$db" --synchronous-full \
    --rate-limit-per-key 1000000 --rate-limit-burst 1000000 --max-streams-per-clinic 32 \
    --log-format json --log-level "$SERVER_LOG" \
    >"$tmp/server.out" 2>"$tmp/server.log" &
server_pid=$!

wait_for_server "$handmodel" "$server_pid" "$tmp/server.log"
[ -s "$db.key" ] || die "the server's first start wrote no key file $db.key"
log "server $server_pid SERVING on $addr (synchronous=FULL, database in $tmp); load average $(cut -d' ' -f1-3 /proc/loadavg)"

t_load=$(date +%s)
load_rc=0
# In the background so that a signal to this script is handled at once (the trap stops both).
"$sessionload" --addr "$addr" --key-file "$db.key" "${extra_args[@]}" &
load_pid=$!
wait "$load_pid" || load_rc=$?
load_pid=""
t_loaded=$(date +%s)
log "database after the run: $(du -sh "$tmp" | cut -f1)"

kill -0 "$server_pid" 2>/dev/null || die "the server died during the run"
pid=$server_pid
stop_server "$pid"
server_rc=0
wait "$pid" || server_rc=$?
server_pid=""
t_end=$(date +%s)

log "timings: build $((t_built - t_start)) s, sessionload $((t_loaded - t_load)) s, total $((t_end - t_start)) s"
[ "$load_rc" -eq 0 ] || die "sessionload failed (exit code $load_rc)"
[ "$server_rc" -eq 0 ] || die "the server exited with $server_rc after SIGTERM (expected 0)"
fail_on_logged_errors "$tmp/server.log"
log "PASS (correctness checks; see the table for the targets)"
