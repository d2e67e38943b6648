#!/usr/bin/env bash
# Regenerates the API reference docs/api.md from the comments in proto/ (scripts/api_reference.py).
# Run it after changing a proto file and commit docs/api.md with the change; CI
# (scripts/ci/api_reference.sh) fails when the committed file differs from what this writes.
#
#   bash scripts/api_reference.sh
#
# Environment: CI_VENV (virtualenv for buf and protobuf, default target/ci-venv).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/lib/ci_venv.sh
source scripts/lib/ci_venv.sh
# shellcheck source=scripts/lib/api_reference.sh
source scripts/lib/api_reference.sh

ci_venv_install scripts/ci/requirements.txt
mkdir -p "$(dirname "$API_REFERENCE")"
api_reference_render "$API_REFERENCE"
echo "api_reference.sh: wrote $API_REFERENCE"
