#!/usr/bin/env bash
# Rewrites the committed image of the v1 contract (contract/handmodel.v1.binpb) from proto/, after
# an additive change (new field, message, enum value, RPC). Refuses a change that would break
# clients: scripts/ci/contract.sh would fail on it anyway. Commit the image with the proto change.
#
#   bash scripts/contract_image.sh
#
# Environment: CI_VENV (virtualenv for buf, default target/ci-venv).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/lib/ci_venv.sh
source scripts/lib/ci_venv.sh
# shellcheck source=scripts/lib/contract.sh
source scripts/lib/contract.sh

ci_venv_install scripts/ci/requirements.txt
BUF=$CI_VENV_BIN/buf

if [[ -f "$CONTRACT_IMAGE" ]]; then
    if ! "$BUF" breaking --config "$CONTRACT_BUF_CONFIG" --against "$CONTRACT_IMAGE"; then
        echo "contract_image.sh: proto/ breaks the v1 contract (see above); the image is left as it is." >&2
        echo "Keep every existing field, number, name, type and file; add new elements instead." >&2
        exit 1
    fi
fi
mkdir -p "$(dirname "$CONTRACT_IMAGE")"
tmp=$(mktemp)
trap 'rm -f "$tmp"' EXIT
contract_build_image "$tmp"
if [[ -f "$CONTRACT_IMAGE" ]] && cmp -s "$tmp" "$CONTRACT_IMAGE"; then
    echo "contract_image.sh: $CONTRACT_IMAGE is already up to date"
else
    chmod 0644 "$tmp"
    mv "$tmp" "$CONTRACT_IMAGE"
    echo "contract_image.sh: wrote $CONTRACT_IMAGE; commit it with the proto change"
fi
