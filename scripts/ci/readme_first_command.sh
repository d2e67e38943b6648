#!/usr/bin/env bash
# Runs the README's first command exactly as written, from the root of a fresh clone of this
# repository, as a new user would: waits until `handmodel health` answers SERVING, sends SIGTERM
# and expects exit status 0. The clone shares CARGO_TARGET_DIR with the checkout, so the release
# build is paid once. A README whose first command no longer works fails CI.
set -euo pipefail
cd "$(dirname "$0")/../.."
repo=$PWD
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$repo/target}
wait_s=${README_SERVE_WAIT_S:-2400}

# The first two commands of the README are its first two indented code lines.
mapfile -t commands < <(grep -E '^    [^ ]' README.md | sed 's/^    //' | head -n 2)
serve_cmd=${commands[0]:-}
test_cmd=${commands[1]:-}
echo "README first command:  $serve_cmd"
echo "README second command: $test_cmd"
[[ "$test_cmd" == "bash .ci/run" ]] || { echo "the README's second command must be 'bash .ci/run'" >&2; exit 1; }
[[ "$serve_cmd" == *serve* ]] || { echo "the README's first command does not run the service" >&2; exit 1; }

tmp=$(mktemp -d)
server_pid=
cleanup() {
  if [[ -n "$server_pid" ]] && kill -0 "$server_pid" 2>/dev/null; then kill -KILL "$server_pid" 2>/dev/null || true; fi
  rm -rf "$tmp"
}
trap cleanup EXIT
git clone -q . "$tmp/clone"
log=$tmp/serve.log

# `bash -c` of one simple command execs it, and `cargo run` execs the binary on Unix, so
# $server_pid ends up being the server itself.
(cd "$tmp/clone" && exec bash -c "$serve_cmd") >"$log" 2>&1 &
server_pid=$!

health=$CARGO_TARGET_DIR/release/handmodel
start=$SECONDS
until [[ -x "$health" ]] && "$health" health --timeout-s 2 >/dev/null 2>&1; do
  if ! kill -0 "$server_pid" 2>/dev/null; then
    echo "the README's first command exited before serving; its output:" >&2
    tail -n 40 "$log" >&2
    exit 1
  fi
  if (( SECONDS - start > wait_s )); then
    echo "no SERVING answer within $wait_s s; output:" >&2
    tail -n 40 "$log" >&2
    exit 1
  fi
  sleep 2
done
"$health" health
echo "serving after $((SECONDS - start)) s (including the release build)"
exe=$(readlink "/proc/$server_pid/exe" || true)
[[ "$(basename "$exe")" == handmodel ]] || { echo "pid $server_pid is $exe, not the server" >&2; exit 1; }
[[ -f "$tmp/clone/handmodel.db" && -f "$tmp/clone/handmodel.db.key" ]] \
  || { echo "the first start did not create ./handmodel.db and its key file in the clone" >&2; exit 1; }

kill -TERM "$server_pid"
rc=0
wait "$server_pid" || rc=$?
server_pid=
if (( rc != 0 )); then
  echo "the server exited with status $rc after SIGTERM (expected 0); output:" >&2
  tail -n 40 "$log" >&2
  exit 1
fi
echo "SIGTERM: clean exit 0"
