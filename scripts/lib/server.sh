# Shared by the scripts that run a load tool against a fresh `handmodel serve` (soak.sh,
# sessionload.sh, fkratio.sh, fkcost.sh): logging, building the binaries, waiting for the server
# to come up, stopping it, the exit trap. Sourced, not run;
# the sourcing script sets SCRIPT_NAME (the prefix of its log lines) first.

log() { printf '%s: %s\n' "${SCRIPT_NAME:-script}" "$*" >&2; }
die() {
    log "FAIL: $*"
    exit 1
}

# wait_for_server HANDMODEL PID LOG_FILE: waits until the server (started with --listen
# 127.0.0.1:0 --log-format json, stderr to LOG_FILE) has logged its address and answers
# SERVING; sets `addr`. Dies if the server exits first or takes over 30 s for either step.
wait_for_server() {
    local handmodel=$1 pid=$2 log_file=$3 i healthy=0
    addr=""
    for ((i = 0; i < 300; i++)); do
        addr=$(grep -o '"addr":"127\.0\.0\.1:[0-9]*"' "$log_file" 2>/dev/null | head -n 1 | cut -d'"' -f4 || true)
        [ -n "$addr" ] && break
        kill -0 "$pid" 2>/dev/null || die "the server exited during startup"
        sleep 0.1
    done
    [ -n "$addr" ] || die "the server did not report its address within 30 s"
    for ((i = 0; i < 60; i++)); do
        if "$handmodel" health --addr "$addr" --timeout-s 1 >/dev/null 2>&1; then
            healthy=1
            break
        fi
        kill -0 "$pid" 2>/dev/null || die "the server exited before it was healthy"
        sleep 0.5
    done
    [ "$healthy" = 1 ] || die "the server at $addr did not answer SERVING within 30 s"
}

# stop_server PID: SIGTERM, then up to 20 s for the graceful shutdown; SIGKILL after that.
stop_server() {
    local pid=$1 i
    kill -TERM "$pid" 2>/dev/null || return 0
    for ((i = 0; i < 200; i++)); do
        kill -0 "$pid" 2>/dev/null || return 0
        sleep 0.1
    done
    log "server $pid did not stop within 20 s of SIGTERM: SIGKILL"
    kill -KILL "$pid" 2>/dev/null || true
}

# stop_run LOAD_PID SERVER_PID: what a script's exit trap stops, either pid possibly empty: the
# load tool with SIGTERM, then the server as stop_server does; waits for both.
stop_run() {
    local load=$1 server=$2
    if [ -n "$load" ]; then
        kill -TERM "$load" 2>/dev/null || true
        wait "$load" 2>/dev/null || true
    fi
    if [ -n "$server" ]; then
        stop_server "$server"
        wait "$server" 2>/dev/null || true
    fi
}

# fail_on_logged_errors LOG_FILE: dies when the server's JSON log holds an ERROR line.
fail_on_logged_errors() {
    if grep -q '"level":"ERROR"' "$1"; then
        grep '"level":"ERROR"' "$1" | head -n 5 >&2
        die "the server logged errors"
    fi
}

# show_server_log_on_failure RC DIR: for an exit trap; after a failure (RC not 0), the last
# lines of DIR/server.log, if there is one.
show_server_log_on_failure() {
    if [ "$1" -ne 0 ] && [ -f "$2/server.log" ]; then
        log "last lines of the server log:"
        tail -n 20 "$2/server.log" >&2 || true
    fi
}

# release_binaries DIR: sets `bin_dir` to DIR when it is not empty (prebuilt binaries, no build),
# else builds `handmodel` and `loadgen` in release and uses target/release. Run from the
# repository root.
release_binaries() {
    if [ -n "$1" ]; then
        bin_dir=$1
        log "using the binaries in $bin_dir (no build)"
    else
        log "building: cargo build --release --workspace --bin handmodel --bin loadgen"
        cargo build --release --workspace --bin handmodel --bin loadgen
        bin_dir="${CARGO_TARGET_DIR:-target}/release"
    fi
}

# require_binaries DIR: dies unless DIR holds `handmodel` and `loadgen`.
require_binaries() {
    [ -x "$1/handmodel" ] && [ -x "$1/loadgen" ] || die "handmodel and loadgen not found in $1"
}

# trap_run_cleanup: the exit trap of a script whose run lives in `$tmp` with the pids in
# `load_pid` and `server_pid`: stops both, shows the server log after a failure, removes `$tmp`.
trap_run_cleanup() {
    server_pid=""
    load_pid=""
    trap run_cleanup EXIT
    trap 'exit 130' INT
    trap 'exit 143' TERM
}

run_cleanup() {
    local rc=$?
    stop_run "$load_pid" "$server_pid"
    show_server_log_on_failure "$rc" "$tmp"
    rm -rf "$tmp"
    exit "$rc"
}
