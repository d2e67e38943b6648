# shellcheck shell=bash
# Shared by scripts/api_reference.sh (writes docs/api.md) and scripts/ci/api_reference.sh
# (checks it): the one command that renders the API reference. Sourced, not run; the caller is at
# the repository root and has run ci_venv_install (CI_VENV_BIN set).

# shellcheck disable=SC2034 # constants for the sourcing scripts
API_REFERENCE=docs/api.md
# shellcheck disable=SC2034
API_REFERENCE_COMMAND="bash scripts/api_reference.sh"

# api_reference_render OUT: renders the reference of proto/ as it is in the working tree into
# OUT. The descriptor set keeps source info (the comments) and leaves out the imported
# well-known types (linked to protobuf's documentation instead).
api_reference_render() {
    local fds
    fds=$(mktemp)
    "$CI_VENV_BIN/buf" build --config '{"version":"v2","modules":[{"path":"proto"}]}' \
        --as-file-descriptor-set --exclude-imports -o "$fds#format=binpb" || { rm -f "$fds"; return 1; }
    "$CI_VENV_BIN/python" scripts/api_reference.py "$fds" "$1" || { rm -f "$fds"; return 1; }
    rm -f "$fds"
}
