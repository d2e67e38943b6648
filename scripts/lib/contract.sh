# shellcheck shell=bash
# Shared by scripts/contract_image.sh (writes the committed image of the v1 contract) and
# scripts/ci/contract.sh (checks the proto and the image against it): where the image lives, the
# buf configuration and the one command that builds an image. Sourced, not run; the caller is at
# the repository root and has buf at $BUF.

# The committed image of the v1 contract: every file under proto/ (and the well-known types they
# import), without source info, so that editing comments does not change it.
# shellcheck disable=SC2034 # constants for the sourcing scripts
CONTRACT_IMAGE=contract/handmodel.v1.binpb

# The rules are fixed here rather than read from buf.yaml so that loosening buf.yaml cannot let a
# breaking change through. FILE is buf's strictest category: besides wire and JSON compatibility
# it keeps every type in the file that declares it (generated code is per file: a type moved to
# another file breaks clients' imports).
CONTRACT_BUF_CONFIG='{"version":"v2","modules":[{"path":"proto"}],"breaking":{"use":["FILE"]}}'

# The command a developer runs after an additive change to proto/.
# shellcheck disable=SC2034
CONTRACT_UPDATE_COMMAND="bash scripts/contract_image.sh"

# contract_build_image OUT: builds the image of proto/ as it is in the working tree into OUT.
contract_build_image() {
    "$BUF" build --config "$CONTRACT_BUF_CONFIG" --exclude-source-info -o "$1"
}
