#!/usr/bin/env bash
# The API reference docs/api.md is what the proto comments say: runs the generator's own tests
# (scripts/api_reference_test.py), renders the reference of proto/ into a temporary file and fails
# if the committed docs/api.md differs, printing the diff and the command that regenerates it.
#
#   bash scripts/ci/api_reference.sh
#
# Environment: CI_VENV (virtualenv for buf and protobuf, default target/ci-venv).
set -euo pipefail
cd "$(dirname "$0")/../.."
# shellcheck source=scripts/lib/ci_venv.sh
source scripts/lib/ci_venv.sh
# shellcheck source=scripts/lib/api_reference.sh
source scripts/lib/api_reference.sh

ci_venv_install scripts/ci/requirements.txt

echo "== api reference: generator tests"
BUF="$CI_VENV_BIN/buf" "$CI_VENV_BIN/python" scripts/api_reference_test.py

echo "== api reference: $API_REFERENCE is up to date with proto/"
tmp=$(mktemp)
trap 'rm -f "$tmp"' EXIT
api_reference_render "$tmp"
if [[ ! -f "$API_REFERENCE" ]]; then
    echo "api_reference.sh: FAIL: $API_REFERENCE is missing; generate it with: $API_REFERENCE_COMMAND"
    exit 1
fi
diff -u --label "$API_REFERENCE (committed)" --label "$API_REFERENCE (from proto/)" \
    "$API_REFERENCE" "$tmp" | head -n 80 || true
if ! cmp -s "$API_REFERENCE" "$tmp"; then
    echo "api_reference.sh: FAIL: $API_REFERENCE is not what proto/ generates (diff above, first"
    echo "80 lines). Regenerate it and commit it with the proto change:"
    echo "    $API_REFERENCE_COMMAND"
    exit 1
fi
echo "api_reference.sh: ok: $API_REFERENCE matches proto/"
