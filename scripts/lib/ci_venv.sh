# shellcheck shell=bash
# Shared by the scripts that need Python tools (buf from PyPI, the protobuf runtime): creates the
# CI virtualenv if needed and installs pinned requirements into it, so that nothing has to be
# installed by hand on a fresh machine. Sourced, not run; the caller is at the repository root.
#
# The virtualenv is $CI_VENV (default target/ci-venv, the one .ci/run uses; never committed).
# CI_VENV_INSTALLED=1 skips pip for a virtualenv that a calling script has just installed into.

# ci_venv_install REQUIREMENTS_FILE...: makes "$CI_VENV" usable and pip-installs the files into
# it; sets CI_VENV_BIN to its bin directory (absolute path). Exits non-zero on failure.
ci_venv_install() {
    local venv=${CI_VENV:-target/ci-venv}
    if ! "$venv/bin/python" -c 'import sys' 2>/dev/null; then
        rm -rf "$venv"
        mkdir -p "$(dirname "$venv")"
        python3 -m venv "$venv" || {
            echo "cannot create a virtualenv with python3 -m venv at $venv (apt-get install python3-venv)" >&2
            exit 1
        }
    fi
    if [[ "${CI_VENV_INSTALLED:-}" == 1 ]]; then
        CI_VENV_BIN=$(cd "$venv/bin" && pwd)
        return 0
    fi
    local req args=()
    for req in "$@"; do args+=(-r "$req"); done
    "$venv/bin/python" -m pip install --disable-pip-version-check --no-input -q "${args[@]}" || {
        echo "pip install ${args[*]} into $venv failed" >&2
        exit 1
    }
    # shellcheck disable=SC2034 # read by the sourcing script
    CI_VENV_BIN=$(cd "$venv/bin" && pwd)
}
