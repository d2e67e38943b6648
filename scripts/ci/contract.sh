#!/usr/bin/env bash
# The v1 contract cannot break clients by accident. Three checks, all with buf's FILE rules
# (wire, JSON and generated-code compatibility; a type moved between files counts as breaking):
#
#   1. proto/ against the committed image contract/handmodel.v1.binpb;
#   2. the committed image against its previous version in git history (first parents: the
#      mainline's), so that a breaking change cannot pass by rewriting the image in the same
#      commit, nor by deleting it in one commit and adding a new one in the next;
#   3. the image is exactly what proto/ builds to: an additive change to proto/ must come with
#      the regenerated image (bash scripts/contract_image.sh), or a later removal of the new
#      element would pass check 1 unseen.
#
#   bash scripts/ci/contract.sh
#
# Environment: CI_VENV (virtualenv for buf, default target/ci-venv). In a shallow clone whose
# history stops before the image's previous version, check 2 fetches the full history
# (git fetch --unshallow) and fails if it cannot: it never passes without comparing.
set -euo pipefail
cd "$(dirname "$0")/../.."
# shellcheck source=scripts/lib/ci_venv.sh
source scripts/lib/ci_venv.sh
# shellcheck source=scripts/lib/contract.sh
source scripts/lib/contract.sh

say() { printf 'contract.sh: %s\n' "$*"; }

ci_venv_install scripts/ci/requirements.txt
BUF=$CI_VENV_BIN/buf
say "buf $("$BUF" --version)"

if [[ ! -f "$CONTRACT_IMAGE" ]]; then
    say "FAIL: $CONTRACT_IMAGE is missing; build it with: $CONTRACT_UPDATE_COMMAND"
    exit 1
fi

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
failures=()

# breaking INPUT AGAINST: buf breaking with the contract's rules; prints the violations.
breaking() {
    "$BUF" breaking "$1" --against "$2" --config "$CONTRACT_BUF_CONFIG" \
        --against-config "$CONTRACT_BUF_CONFIG"
}

# is_shallow_boundary REV: true when REV is a commit whose parents this shallow clone lacks.
is_shallow_boundary() {
    local shallow_file
    [[ "$(git rev-parse --is-shallow-repository)" == true ]] || return 1
    shallow_file=$(git rev-parse --git-path shallow)
    [[ -f "$shallow_file" ]] && grep -qx "$(git rev-parse "$1")" "$shallow_file"
}

# first_parent REV: prints REV's first parent, or nothing for a root commit.
first_parent() { git rev-list --parents -n 1 "$1" | cut -s -d' ' -f2; }

# has_image REV: true when REV has the image.
has_image() { git cat-file -e "$1:$CONTRACT_IMAGE" 2>/dev/null; }

# last_change REV: the last commit on REV's first-parent line (the mainline, or the branch itself)
# whose image differs from its first parent's; nothing if the image never existed on that line.
last_change() { git log --first-parent -n 1 --format=%H "$1" -- "$CONTRACT_IMAGE"; }

# previous_version: sets `previous` to the revision holding the image's previous version on this
# line of history, or to nothing for its first version, and `why` to a description. The previous
# version is the one in the first parent of the last commit that changed the image; if that
# commit added it, the version before an earlier deletion (deleting the image in one commit and
# adding a rewritten one in the next does not make a first version). Returns 1 if the history
# needed is missing from a shallow clone and cannot be fetched.
#
# Only first parents count: a version that exists only on a merged side branch never reached
# clients of this line; the merge into the mainline is checked against the mainline's version.
previous_version() {
    local last="" p1="" deleted="" gap=""
    previous=""
    if ! git rev-parse --git-dir >/dev/null 2>&1; then
        say "not a git checkout: the image's previous version cannot be found"
        return 1
    fi
    if ! git diff --quiet HEAD -- "$CONTRACT_IMAGE" 2>/dev/null || ! has_image HEAD; then
        # An uncommitted image: its previous version is HEAD's, or the last one before HEAD.
        if has_image HEAD; then
            previous=$(git rev-parse HEAD)
            why="the image has uncommitted changes; its previous version is HEAD's"
            return 0
        fi
        p1=$(git rev-parse HEAD)
        why="the image is not in HEAD yet"
    else
        last=$(last_change HEAD)
        if [[ -z "$last" ]]; then
            say "git log finds no commit that added $CONTRACT_IMAGE although HEAD has it"
            return 1
        fi
        if is_shallow_boundary "$last"; then gap=$last; fi
        p1=$(first_parent "$last")
        if [[ -n "$p1" ]] && has_image "$p1"; then
            previous=$p1
            why="commit $(git rev-parse --short "$last") changed the image"
            return 0
        fi
        why="commit $(git rev-parse --short "$last") added the image"
    fi
    if [[ -z "$gap" && -n "$p1" ]]; then
        deleted=$(last_change "$p1")
        if [[ -n "$deleted" ]]; then
            if is_shallow_boundary "$deleted"; then
                gap=$deleted
            else
                previous=$(first_parent "$deleted")
                why="$why after commit $(git rev-parse --short "$deleted") deleted it"
                return 0
            fi
        fi
    fi
    # A shallow clone may lack the older history that would hold a previous version.
    if [[ -n "$gap" || "$(git rev-parse --is-shallow-repository)" == true ]]; then
        # Without a remote, git fetch succeeds doing nothing: the clone is checked again after it.
        if [[ -z "${unshallow_tried:-}" ]]; then
            unshallow_tried=1
            say "shallow clone: older history may hold the image's previous version; git fetch --unshallow"
            if git fetch --unshallow --quiet && [[ "$(git rev-parse --is-shallow-repository)" != true ]]; then
                previous_version
                return
            fi
        fi
        say "this shallow clone may lack the image's previous version and git fetch --unshallow"
        say "could not get the full history: clone without --depth to check the image"
        return 1
    fi
    why="$why (first version)"
}

echo "== contract 1/3: proto/ against $CONTRACT_IMAGE (buf breaking, FILE rules)"
step1_ok=1
if breaking . "$CONTRACT_IMAGE"; then
    say "ok: proto/ keeps every element of the committed contract"
else
    step1_ok=0
    say "FAIL: proto/ breaks the v1 contract (violations above). Clients built against it would"
    say "break: keep every existing field, number, name, type, label and file; add new elements"
    say "instead (a new field number, message or RPC)."
    failures+=("proto/ breaks the committed contract")
fi

echo "== contract 2/3: $CONTRACT_IMAGE against its previous version in git history"
if previous_version; then
    say "$why"
    if [[ -z "$previous" ]]; then
        say "ok: no previous version of $CONTRACT_IMAGE in git history, nothing to compare"
    else
        short=$(git rev-parse --short "$previous")
        git show "$previous:$CONTRACT_IMAGE" >"$tmp/previous.binpb"
        if breaking "$CONTRACT_IMAGE" "$tmp/previous.binpb"; then
            say "ok: the image only grew since its version in $short"
        else
            say "FAIL: the image breaks its version in $short (violations above): the image"
            say "must never be rewritten to accept a breaking change."
            failures+=("the image breaks its version in $short")
        fi
    fi
else
    failures+=("the image's previous version could not be checked")
fi

echo "== contract 3/3: $CONTRACT_IMAGE is what proto/ builds to"
contract_build_image "$tmp/current.binpb"
if cmp -s "$tmp/current.binpb" "$CONTRACT_IMAGE"; then
    say "ok: the image is up to date"
elif ((step1_ok)); then
    say "FAIL: proto/ has additive changes that $CONTRACT_IMAGE lacks. Regenerate the image and"
    say "commit it with the proto change:"
    say "    $CONTRACT_UPDATE_COMMAND"
    failures+=("the image is out of date")
else
    say "FAIL: proto/ differs from $CONTRACT_IMAGE in a breaking way (check 1); regenerating"
    say "the image is not the fix: restore the removed or changed elements."
    failures+=("proto/ differs from the image in a breaking way")
fi

if ((${#failures[@]})); then
    for f in "${failures[@]}"; do say "FAIL: $f"; done
    exit 1
fi
say "ok: the v1 contract is intact"
