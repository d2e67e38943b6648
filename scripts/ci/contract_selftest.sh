#!/usr/bin/env bash
# Proves that scripts/ci/contract.sh catches what it is meant to catch: in a throw-away clone of
# this repository (the working tree's contract scripts copied in), makes one scratch change per
# case, runs the check and requires the expected verdict and message. Nothing here touches the
# repository itself.
#
#   bash scripts/ci/contract_selftest.sh
#
# Cases: a renamed field (check 1); a renamed field and a moved message with the image rewritten
# in the same commit, or deleted in one commit and rewritten in the next (check 2); an additive
# change without the image (check 3), then with it (passes); a merge that takes the side branch's
# image and drops the main line's addition (check 2); the first merge of the contract into a line
# without it (passes); a shallow clone with and without a remote; contract_image.sh refusing a
# breaking change.
#
# Environment: CI_VENV (virtualenv for buf, default target/ci-venv).
set -euo pipefail
cd "$(dirname "$0")/../.."
# shellcheck source=scripts/lib/ci_venv.sh
source scripts/lib/ci_venv.sh
ci_venv_install scripts/ci/requirements.txt
# The clones reuse this virtualenv (absolute path, pip already done) instead of making their own.
export CI_VENV CI_VENV_INSTALLED=1
CI_VENV=$(dirname "$CI_VENV_BIN")
BUF=$CI_VENV_BIN/buf
REPO=$(pwd)

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
log() { printf 'contract_selftest.sh: %s\n' "$*"; }
fail() {
    log "FAIL: $*"
    exit 1
}
first_parent_of() { git rev-parse "$1^"; }
git_scratch() { git -c user.name=selftest -c user.email=selftest@invalid -c commit.gpgsign=false "$@"; }

git clone -q "$REPO" "$work/repo"
cd "$work/repo"
git checkout -q -b selftest
for f in scripts/ci/contract.sh scripts/lib/contract.sh scripts/lib/ci_venv.sh \
    scripts/contract_image.sh scripts/ci/requirements.txt buf.yaml; do
    mkdir -p "$(dirname "$f")"
    cp "$REPO/$f" "$f"
done
git add -A
git_scratch commit -q --allow-empty -m "selftest: the working tree's contract scripts"
base=$(git rev-parse HEAD)
IMAGE=contract/handmodel.v1.binpb
COMMON=proto/handmodel/v1/common.proto

# expect CASE RC PATTERN: runs contract.sh (output in $work/CASE.log), requires exit code RC and
# a line matching PATTERN (grep -E).
expect() {
    local name=$1 want_rc=$2 pattern=$3 rc=0
    bash scripts/ci/contract.sh >"$work/$name.log" 2>&1 || rc=$?
    if [[ "$rc" != "$want_rc" ]] || ! grep -qE "$pattern" "$work/$name.log"; then
        cat "$work/$name.log"
        fail "$name: expected exit $want_rc and a line matching /$pattern/, got exit $rc (log above)"
    fi
    log "ok: $name: exit $rc, $(grep -E "$pattern" "$work/$name.log" | head -n 1)"
}
rewrite_image() { "$BUF" build --exclude-source-info -o "$IMAGE"; }
reset() {
    git merge --abort 2>/dev/null || true
    git checkout -q selftest
    git reset -q --hard "$base"
}
rename_field() { sed -i 's/^  double x = 1;/  double x_renamed = 1;/' "$COMMON"; }
grep -q '^  double x = 1;' "$COMMON" || fail "Vector3.x (the field the cases rename) is not in $COMMON"

expect baseline 0 "ok: the v1 contract is intact"

rename_field
expect rename-image-untouched 1 "FAIL: proto/ breaks the committed contract"
if bash scripts/contract_image.sh >"$work/refuse.log" 2>&1; then
    fail "contract_image.sh wrote an image for a breaking change"
fi
git diff --quiet -- "$IMAGE" || fail "contract_image.sh changed the image of a breaking change"
log "ok: contract_image.sh refuses a breaking change and leaves the image as it is"

rewrite_image
expect rename-image-rewritten-uncommitted 1 "FAIL: the image breaks its version in"
git_scratch commit -qam "selftest: rename a field and rewrite the image"
expect rename-image-rewritten-committed 1 'changed name from "x" to "x_renamed"'

reset
git rm -q "$IMAGE"
git_scratch commit -qm "selftest: delete the image"
rename_field
rewrite_image
expect readd-uncommitted 1 "FAIL: the image breaks its version in"
git add -A
git_scratch commit -qm "selftest: rename a field and add a rewritten image"
expect readd-committed 1 "after commit [0-9a-f]+ deleted it"
grep -q "FAIL: the image breaks its version in" "$work/readd-committed.log" \
    || fail "readd-committed: the rewritten image was not compared with the deleted one"

reset
# Vector3 moves to a new file that common.proto imports publicly: every file still compiles and
# the wire is unchanged, but generated code now declares it elsewhere.
python3 - "$COMMON" <<'EOF'
import re, sys
path = sys.argv[1]
text = open(path).read()
block = re.search(r"^message Vector3 \{.*?^\}\n", text, re.M | re.S).group(0)
text = text.replace(block, "")
text = text.replace("package handmodel.v1;\n",
                    'package handmodel.v1;\n\nimport public "handmodel/v1/moved.proto";\n', 1)
open(path, "w").write(text)
open(path.replace("common.proto", "moved.proto"), "w").write(
    'syntax = "proto3";\n\npackage handmodel.v1;\n\n' + block)
EOF
rewrite_image
git add -A
git_scratch commit -qm "selftest: move a message to another file and rewrite the image"
expect move-image-rewritten 1 'Previously present message "Vector3" was deleted from file'

reset
printf '\n// Selftest addition.\nmessage SelftestAddition {\n  // A value.\n  int32 a = 1;\n}\n' >>"$COMMON"
git_scratch commit -qam "selftest: an additive change without the image"
expect additive-without-image 1 "bash scripts/contract_image.sh"
bash scripts/contract_image.sh >/dev/null
git_scratch commit -qam "selftest: the image regenerated"
expect additive-with-image 0 "ok: the image only grew since its version in"

# Two lines of history add one message each; the merge takes the side branch's image and drops
# the main line's addition from the proto, so proto/ and the image agree (checks 1 and 3 pass).
git checkout -q -b side
printf '\n// Side addition.\nmessage SelftestSide {\n  // A value.\n  int32 a = 1;\n}\n' \
    >>proto/handmodel/v1/clinic.proto
bash scripts/contract_image.sh >/dev/null
git_scratch commit -qam "selftest: side adds a message"
git checkout -q selftest
printf '\n// Main addition.\nmessage SelftestMain {\n  // A value.\n  int32 a = 1;\n}\n' >>"$COMMON"
bash scripts/contract_image.sh >/dev/null
git_scratch commit -qam "selftest: main adds a message"
git_scratch merge -q --no-commit side >/dev/null 2>&1 || true
git checkout -q --theirs "$IMAGE"
python3 - "$COMMON" <<'EOF'
import sys
path = sys.argv[1]
text = open(path).read()
marker = "\n// Main addition.\n"
open(path, "w").write(text[: text.index(marker)] if marker in text else text)
EOF
git add -A
git_scratch commit -qm "selftest: merge that loses the main line's message"
expect merge-drops-one-side 1 'Previously present message "SelftestMain" was deleted'

# The first merge of the contract into a line of history that has no image yet, and whose proto
# changed meanwhile in a way the branch's image calls breaking: regenerated from scratch in the
# merge, it is that line's first version. Where both sides changed the same lines (comments
# added next to the renamed field), the line's own change wins (-X ours).
reset
added=$(git log --diff-filter=A --format=%H -n 1 -- "$IMAGE")
git checkout -q -b pre-contract "$(first_parent_of "$added")"
rename_field
git_scratch commit -qam "selftest: a line without the contract renames a field"
git_scratch merge -q --no-commit -X ours selftest >/dev/null 2>&1 || fail "merge into pre-contract failed"
rm "$IMAGE"
bash scripts/contract_image.sh >/dev/null
git add -A
git_scratch commit -qm "selftest: merge the contract with the image regenerated"
expect merge-into-line-without-image 0 "added the image \(first version\)"
git checkout -q selftest

# Shallow clones whose only commit changed the image: its previous version is not in the clone.
reset
printf '\n// Selftest addition.\nmessage SelftestAddition {\n  // A value.\n  int32 a = 1;\n}\n' >>"$COMMON"
bash scripts/contract_image.sh >/dev/null
git_scratch commit -qam "selftest: an additive change with its image"
cd "$work"
git clone -q --depth 1 --branch selftest "file://$work/repo" shallow
cd shallow
[[ "$(git rev-parse --is-shallow-repository)" == true ]] || fail "the shallow clone is not shallow"
expect shallow-with-remote 0 "git fetch --unshallow"
cd "$work"
git clone -q --depth 1 --branch selftest "file://$work/repo" shallow-offline
cd shallow-offline
git remote remove origin
expect shallow-without-remote 1 "FAIL: the image's previous version could not be checked"

log "ok: every case gave the expected verdict"
