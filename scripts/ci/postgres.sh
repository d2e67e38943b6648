#!/usr/bin/env bash
# A real PostgreSQL for the tests: installs Debian's `postgresql` (only if missing), starts a
# throw-away cluster with pg_virtualenv (fsync and synchronous_commit on; removed when the
# command ends), creates the two roles of docs/postgres.md -- the owner (NOSUPERUSER, CREATEDB,
# BYPASSRLS: migrations, the admin path, a fresh database per test) and the service role
# (NOSUPERUSER, NOBYPASSRLS: what row-level security applies to) -- exports
# HANDMODEL_TEST_POSTGRES_URL and HANDMODEL_TEST_POSTGRES_APP_URL, and runs a command in that
# environment.
#
#   bash scripts/ci/postgres.sh                        # the store contract suite and the replica test
#   bash scripts/ci/postgres.sh cargo test --workspace # any command, with the server up
#
# Under CI=true a PostgreSQL test without these variables fails (it never skips quietly), so in
# .ci/run the whole `cargo test --workspace` runs through this script.
set -euo pipefail
cd "$(dirname "$0")/../.."

if [ "${HANDMODEL_PG_INSIDE:-}" != 1 ]; then
  if ! command -v pg_virtualenv >/dev/null 2>&1 || ! compgen -G '/usr/lib/postgresql/*/bin/initdb' >/dev/null; then
    echo "== installing Debian's postgresql"
    SUDO=""
    if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends postgresql
  fi
  if [ $# -eq 0 ]; then
    set -- bash -c 'cargo test --lib store:: && cargo test --test postgres_replicas'
  fi
  echo "== throw-away PostgreSQL cluster (pg_virtualenv -t) for: $*"
  export HANDMODEL_PG_INSIDE=1
  exec pg_virtualenv -t -o fsync=on -o synchronous_commit=on bash "$0" "$@"
fi

# ---- inside pg_virtualenv: PGHOST, PGPORT, PGUSER (a superuser) and PGPASSWORD are set ----
owner_pw="owner-$(od -An -N8 -tx8 /dev/urandom | tr -d ' ')"
app_pw="app-$(od -An -N8 -tx8 /dev/urandom | tr -d ' ')"
psql -q -v ON_ERROR_STOP=1 -d postgres <<SQL
CREATE ROLE handmodel_owner LOGIN PASSWORD '$owner_pw' NOSUPERUSER CREATEDB BYPASSRLS;
CREATE ROLE handmodel_app LOGIN PASSWORD '$app_pw' NOSUPERUSER NOBYPASSRLS;
SQL
psql -At -d postgres -c "SHOW fsync" -c "SHOW synchronous_commit" -c "SELECT version()" \
  | sed 's/^/   /'
export HANDMODEL_TEST_POSTGRES_URL="postgres://handmodel_owner:${owner_pw}@127.0.0.1:${PGPORT}/postgres"
export HANDMODEL_TEST_POSTGRES_APP_URL="postgres://handmodel_app:${app_pw}@127.0.0.1:${PGPORT}/postgres"
unset HANDMODEL_PG_INSIDE
"$@"
