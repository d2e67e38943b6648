#!/usr/bin/env bash
# The v1 contract cannot break clients by accident. Three checks, all with buf's FILE rules
# (wire, JSON and generated-code compatibility; a type moved between files counts as breaking):
#
#   1. proto/ against the committed image contract/handmodel.v1.binpb;
#   2. the committed image against its previous version in git history, so that a breaking
#      change cannot pass by rewriting the image in the same commit;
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

# previous_versions: sets `previous` to the revisions whose image the current image must extend
# (all parents of the last commit that changed it, or HEAD for an uncommitted change) and `why`
# to a description; `previous` stays empty for the first version. Returns 1 if the history
# needed is not available.
previous_versions() {
    local last parents p
    previous=()
    if ! git rev-parse --git-dir >/dev/null 2>&1; then
        say "not a git checkout: the image's previous version cannot be found"
        return 1
    fi
    if ! git cat-file -e "HEAD:$CONTRACT_IMAGE" 2>/dev/null; then
        why="the image is not in HEAD yet (first version)"
        return 0
    fi
    if ! git diff --quiet HEAD -- "$CONTRACT_IMAGE"; then
        previous=(HEAD)
        why="the image has uncommitted changes; its previous version is HEAD's"
        return 0
    fi
    # The last commit on this line of history (first parents: the mainline, or the branch
    # itself) whose image differs from its first parent's. A merge is compared with every parent,
    # so a merge cannot drop what either side added.
    last=$(git log --first-parent -n 1 --format=%H -- "$CONTRACT_IMAGE")
    if [[ -z "$last" ]]; then
        say "git log finds no commit that added $CONTRACT_IMAGE although HEAD has it"
        return 1
    fi
    if is_shallow_boundary "$last"; then
        # Without a remote, git fetch succeeds doing nothing: the clone is checked again after it.
        if [[ -z "${unshallow_tried:-}" ]]; then
            unshallow_tried=1
            say "shallow clone: the history before $(git rev-parse --short "$last") is missing; git fetch --unshallow"
            if git fetch --unshallow --quiet; then
                previous_versions
                return
            fi
        fi
        say "this shallow clone lacks the image's previous version and git fetch --unshallow"
        say "could not get it: clone with full history (no --depth) to check the image"
        return 1
    fi
    read -r -a parents <<<"$(git rev-list --parents -n 1 "$last" | cut -d' ' -f2-)"
    [[ "${parents[0]}" == "$last" ]] && parents=()
    for p in "${parents[@]}"; do
        if git cat-file -e "$p:$CONTRACT_IMAGE" 2>/dev/null; then
            previous+=("$p")
        fi
    done
    if ((${#previous[@]} == 0)); then
        why="commit $(git rev-parse --short "$last") added the image (first version)"
    else
        why="commit $(git rev-parse --short "$last") changed the image"
    fi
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
if previous_versions; then
    say "$why"
    if ((${#previous[@]} == 0)); then
        say "ok: no previous version of $CONTRACT_IMAGE in git history, nothing to compare"
    fi
    for rev in "${previous[@]}"; do
        short=$(git rev-parse --short "$rev")
        git show "$rev:$CONTRACT_IMAGE" >"$tmp/previous-$short.binpb"
        if breaking "$CONTRACT_IMAGE" "$tmp/previous-$short.binpb"; then
            say "ok: the image only grew since its version in $short"
        else
            say "FAIL: the committed image breaks its version in $short (violations above):"
            say "the image must never be rewritten to accept a breaking change."
            failures+=("the image breaks its version in $short")
        fi
    done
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
