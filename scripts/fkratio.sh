#!/usr/bin/env bash
# The unary FK throughput ratio (FK / GetCaller, FK / Health), repeated: one run is not a figure on a shared
# 2-core machine (runs differ by about +/- 0.05). Builds the release binaries, then per run starts
# `handmodel serve` on a fresh database (no effective rate limit, so the limiter is in the path
# but never refuses), runs `loadgen --phases health,fk,health,fk,health,fk,health` against it
# (64 in flight, authenticated FK, Health without a key), takes the run's `fk_ratio` and stops
# the server. Prints each run and the median, minimum and maximum.
#
#   bash scripts/fkratio.sh
#   FKRATIO_RUNS=9 FKRATIO_BASE_DIR=/tmp/base-release bash scripts/fkratio.sh
#
# Environment (defaults): FKRATIO_RUNS (5), FKRATIO_SECONDS (4, per phase), FKRATIO_PHASES
# (health,fk,health,fk,health,fk,health; with `caller` phases, e.g.
# health,caller,fk,health,caller,fk,health,caller,fk,health,caller, FK / ClinicService.GetCaller,
# an authenticated trivial call, is summarised too), FKRATIO_ARGS (extra loadgen arguments, e.g.
# "--channels 4"), FKRATIO_BIN_DIR (a directory holding `handmodel` and
# `loadgen` to run instead of building this tree's), FKRATIO_BASE_DIR (the binaries of a baseline
# build: each round then runs the baseline and this build back to back, alternating which goes
# first, and both are summarised: how two builds are compared in one sitting).
# Exits non-zero when a run fails (a call error, a server that does not start or stop cleanly);
# a ratio under the target is reported, not an error.
set -euo pipefail

SCRIPT_NAME=fkratio.sh
# shellcheck source=lib/server.sh
source "$(dirname "$0")/lib/server.sh"

runs=${FKRATIO_RUNS:-5}
seconds=${FKRATIO_SECONDS:-4}
phases=${FKRATIO_PHASES:-health,fk,health,fk,health,fk,health}
phase_count=$(($(tr -cd , <<<"$phases" | wc -c) + 1))
# Word-split on purpose: a list of arguments.
read -r -a extra_args <<<"${FKRATIO_ARGS:-}"

cd "$(dirname "$0")/.."
release_binaries "${FKRATIO_BIN_DIR:-}"
builds=("$bin_dir")
[ -n "${FKRATIO_BASE_DIR:-}" ] && builds=("$FKRATIO_BASE_DIR" "$bin_dir")
for dir in "${builds[@]}"; do
    require_binaries "$dir"
done

tmp=$(mktemp -d "${TMPDIR:-/tmp}/handmodel-fkratio.XXXXXX")
trap_run_cleanup

# one_run DIR OUT: one fresh server and one loadgen run of DIR's binaries; appends the ratio to
# OUT. Run in this shell (not in a $(...) subshell) so that the exit trap sees the pids.
one_run() {
    local dir=$1 out=$2 db="$tmp/run/handmodel.db" pid load_rc=0 server_rc=0
    # The logs of the previous run go first: wait_for_server reads the address from this log.
    rm -rf "$tmp/run" "$tmp/server.out" "$tmp/server.log" && mkdir "$tmp/run"
    "$dir/handmodel" serve --listen 127.0.0.1:0 --database "$db" \
        --rate-limit-per-key 1000000 --rate-limit-burst 1000000 \
        --log-format json --log-level warn,handmodel=info,handmodel::api=warn \
        >"$tmp/server.out" 2>"$tmp/server.log" &
    server_pid=$!
    wait_for_server "$dir/handmodel" "$server_pid" "$tmp/server.log"
    [ -s "$db.key" ] || die "the server's first start wrote no key file $db.key"
    "$dir/loadgen" --addr "$addr" --key-file "$db.key" --seconds "$seconds" --skip-batch \
        --phases "$phases" "${extra_args[@]}" >"$tmp/load.out" &
    load_pid=$!
    wait "$load_pid" || load_rc=$?
    load_pid=""
    pid=$server_pid
    stop_server "$pid"
    wait "$pid" || server_rc=$?
    server_pid=""
    [ "$load_rc" -eq 0 ] || die "loadgen failed (exit code $load_rc): $(tail -n 3 "$tmp/load.out")"
    [ "$server_rc" -eq 0 ] || die "the server exited with $server_rc after SIGTERM (expected 0)"
    fail_on_logged_errors "$tmp/server.log"
    # The last stdout line is the JSON report.
    ratio=$(tail -n 1 "$tmp/load.out" | grep -o '"fk_ratio":[0-9.]*' | cut -d: -f2 || true)
    [ -n "$ratio" ] || die "no fk_ratio in the loadgen report"
    echo "$ratio" >>"$out"
    caller_ratio=$(tail -n 1 "$tmp/load.out" | grep -o '"fk_caller_ratio":[0-9.]*' | cut -d: -f2 || true)
    [ -z "$caller_ratio" ] || echo "$caller_ratio" >>"$out.caller"
}

# summary NAME FILE: median, minimum and maximum of the ratios in FILE (one per line), and of
# the FK/GetCaller ratios in FILE.caller when the phases had them.
summary() {
    local what
    for what in "FK/Health:$2" "FK/GetCaller:$2.caller"; do
        [ -s "${what#*:}" ] || continue
        sort -g "${what#*:}" | awk -v name="$1" -v what="${what%%:*}" '{ r[NR] = $1 } END {
            m = (NR % 2) ? r[(NR + 1) / 2] : (r[NR / 2] + r[NR / 2 + 1]) / 2
            printf "%s: %s ratio median %.3f (%.3f-%.3f, %d runs; targets 0.9, 0.85 with authentication)\n",
                name, what, m, r[1], r[NR], NR }'
    done
}

log "$runs runs of $((seconds * phase_count)) s ($phases); load average $(cut -d' ' -f1-3 /proc/loadavg)"
for ((run = 1; run <= runs; run++)); do
    order=("${builds[@]}")
    # With a baseline, alternate which build goes first: the host's load drifts within a sitting.
    if [ "${#builds[@]}" = 2 ] && [ $((run % 2)) = 0 ]; then
        order=("${builds[1]}" "${builds[0]}")
    fi
    for dir in "${order[@]}"; do
        label=this
        [ "$dir" = "${FKRATIO_BASE_DIR:-}" ] && label=base
        one_run "$dir" "$tmp/$label.ratios"
        log "run $run ($label, $dir): ratio $ratio${caller_ratio:+, FK/GetCaller $caller_ratio}"
    done
done
[ -n "${FKRATIO_BASE_DIR:-}" ] && summary "baseline $FKRATIO_BASE_DIR" "$tmp/base.ratios"
summary "this build $bin_dir" "$tmp/this.ratios"
