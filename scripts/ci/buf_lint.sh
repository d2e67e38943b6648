#!/usr/bin/env bash
# Lints the gRPC contract (proto/handmodel/v1) with buf, by the rules of buf.yaml: STANDARD and
# COMMENTS (every service, RPC, message, field, oneof, enum and enum value has a comment), except
# the three AIP-style request/response naming rules. buf comes from PyPI (buf-bin, a static
# binary) in a virtualenv under target/ (never committed), so no Go toolchain or network
# download outside pip is needed.
#
#   bash scripts/ci/buf_lint.sh
#
# Environment (defaults): BUF_VENV (target/ci-venv, the virtualenv .ci/run uses for the Python
# tests; created when missing). Exits non-zero, saying why, when the virtualenv or buf cannot be
# installed or buf lint finds anything.
set -euo pipefail
cd "$(dirname "$0")/../.."

BUF_PIN="buf-bin==1.75.0"
BUF_VERSION="1.75.0"
VENV=${BUF_VENV:-target/ci-venv}

if ! "$VENV/bin/python" -c 'import sys' 2>/dev/null; then
  rm -rf "$VENV"
  python3 -m venv "$VENV" || { echo "buf_lint.sh: cannot create a virtualenv at $VENV with python3 -m venv" >&2; exit 1; }
fi
"$VENV/bin/python" -m pip install --disable-pip-version-check --no-input -q "$BUF_PIN" \
  || { echo "buf_lint.sh: pip install $BUF_PIN into $VENV failed" >&2; exit 1; }

BUF="$VENV/bin/buf"
[[ -x "$BUF" ]] || { echo "buf_lint.sh: $BUF_PIN installed no $BUF" >&2; exit 1; }
version=$("$BUF" --version)
[[ "$version" == "$BUF_VERSION" ]] \
  || { echo "buf_lint.sh: $BUF is version $version, expected $BUF_VERSION" >&2; exit 1; }

echo "== buf lint (buf $version, rules of buf.yaml)"
if ! "$BUF" lint; then
  echo "buf_lint.sh: buf lint found problems in proto/ (above: file:line:column and the rule)." >&2
  echo "Every proto element needs a comment saying what it is, its unit, range and default, and" >&2
  echo "for an RPC the errors it answers (gRPC code and ErrorInfo reason)." >&2
  exit 1
fi
echo "buf lint: no findings"
