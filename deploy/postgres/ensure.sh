#!/usr/bin/env bash
# Make a local PostgreSQL server ready for the tuner's storage tests; safe to run again and again.
#
# Installs PostgreSQL from the Debian packages when it is missing (needs root), creates a cluster
# when there is none, starts it, and creates the test role and database. The tests read the
# connection URL from NAVSTACK_TEST_PG_URL or build the same default as below:
#   postgresql://navstack:navstack@127.0.0.1:5432/navstack_test
set -euo pipefail
ROLE="${NAVSTACK_PG_ROLE:-navstack}"
PASSWORD="${NAVSTACK_PG_PASSWORD:-navstack}"
DB="${NAVSTACK_PG_DB:-navstack_test}"

as_postgres() { if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else sudo -n -u postgres "$@"; fi; }

if ! command -v pg_lsclusters >/dev/null 2>&1; then
    if [ "$(id -u)" != 0 ]; then
        echo "ensure.sh: PostgreSQL is not installed and installing it needs root" >&2
        exit 1
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq postgresql >/dev/null
fi

if [ -z "$(pg_lsclusters -h)" ]; then
    version="$(ls /usr/lib/postgresql | sort -V | tail -n 1)"
    pg_createcluster "$version" main >/dev/null
fi
read -r version cluster port status _ < <(pg_lsclusters -h | head -n 1)
if [ "$status" != "online" ]; then
    pg_ctlcluster "$version" "$cluster" start
fi
for _ in $(seq 1 50); do
    pg_isready -q -h 127.0.0.1 -p "$port" && break
    sleep 0.2
done
pg_isready -q -h 127.0.0.1 -p "$port" || { echo "ensure.sh: PostgreSQL did not come up on port $port" >&2; exit 1; }

if [ "$(as_postgres psql -p "$port" -tAc "SELECT 1 FROM pg_roles WHERE rolname = '$ROLE'")" != 1 ]; then
    as_postgres psql -p "$port" -q -c "CREATE ROLE \"$ROLE\" LOGIN PASSWORD '$PASSWORD'"
fi
if [ "$(as_postgres psql -p "$port" -tAc "SELECT 1 FROM pg_database WHERE datname = '$DB'")" != 1 ]; then
    as_postgres createdb -p "$port" -O "$ROLE" "$DB"
fi
echo "ensure.sh: PostgreSQL $version/$cluster ready: postgresql://$ROLE:***@127.0.0.1:$port/$DB"
