#!/usr/bin/env bash
# The progress chart and report in a real browser (headless Chromium through selenium):
# labels that do not overlap or leave their panel, DejaVu Sans at 9 px or more, and a report
# that prints on at most two A4 pages. Screenshots, the SVGs, the HTML and the PDF go to
# target/browser/.
#
#   scripts/ci/browser_checks.sh path/to/handmodel
#
# Installs Debian's chromium, chromium-driver, fonts-dejavu-core and poppler-utils when one is
# missing (as root; otherwise it stops and says what to install). The Python packages of
# scripts/ci/browser_requirements.txt go into the virtualenv $HANDMODEL_CI_VENV (default
# target/ci-venv), refilled when that file changes.
set -euo pipefail
cd "$(dirname "$0")/../.."

[[ $# -eq 1 ]] || { echo "usage: $0 path/to/handmodel" >&2; exit 2; }
binary=$1
[[ -x $binary ]] || { echo "browser_checks: $binary is not an executable" >&2; exit 2; }

missing=()
command -v chromium >/dev/null || missing+=(chromium)
command -v chromedriver >/dev/null || missing+=(chromium-driver)
command -v pdfinfo >/dev/null || missing+=(poppler-utils)
[[ -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ]] || missing+=(fonts-dejavu-core)
if [[ ${#missing[@]} -gt 0 ]]; then
  if [[ $(id -u) -ne 0 ]]; then
    echo "browser_checks: install ${missing[*]} (apt-get install -y ${missing[*]})" >&2
    exit 1
  fi
  echo "== apt-get install ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq chromium chromium-driver fonts-dejavu-core poppler-utils >/dev/null
fi

venv=${HANDMODEL_CI_VENV:-target/ci-venv}
req=scripts/ci/browser_requirements.txt
stamp="$venv/.browser-requirements.sha256"
want=$(sha256sum "$req" | cut -d' ' -f1)
if [[ ! -x "$venv/bin/python" ]] || [[ "$(cat "$stamp" 2>/dev/null)" != "$want" ]]; then
  echo "== virtualenv $venv += $req"
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install --disable-pip-version-check --no-input -q -r "$req"
  echo "$want" > "$stamp"
fi

exec "$venv/bin/python" scripts/ci/browser_checks.py "$binary" --out target/browser
