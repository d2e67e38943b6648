#!/usr/bin/env bash
# The repository's files describe the product as it is: no numbered work rounds or issue
# numbers (git history keeps those). Domain text about a patient's therapy sessions says
# "the first session", never a bare number after the word.
set -euo pipefail
cd "$(dirname "$0")/../.."
pattern='\b(issue|session)s? [0-9]+\b'
if git ls-files -z | grep -zv -e '^Cargo.lock$' -e '^fuzz/Cargo.lock$' \
    | xargs -0 grep -nIiE "$pattern" -- ; then
  echo "the lines above name a numbered issue or session: say what is true now (history lives in git)" >&2
  exit 1
fi
echo "no numbered issues or sessions in the repository's files"
