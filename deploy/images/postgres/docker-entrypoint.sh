#!/bin/bash
# The official postgres image's contract, the parts docker-compose.yml relies on:
#   POSTGRES_USER (default postgres), POSTGRES_DB (default: the user), POSTGRES_PASSWORD,
#   POSTGRES_HOST_AUTH_METHOD (the pg_hba.conf method of every TCP client; without it a
#   password is required, scram-sha-256), POSTGRES_INITDB_ARGS, PGDATA; on the first start
#   only (no PG_VERSION in PGDATA) initdb, the database created and
#   /docker-entrypoint-initdb.d/*.sh|*.sql run by a server listening on no TCP port; then
#   `postgres` as the user postgres, listening on every address.
set -Eeuo pipefail

if [ "${1:0:1}" = '-' ]; then
  set -- postgres "$@"
fi

if [ "$1" = postgres ] && [ "$(id -u)" = 0 ]; then
  mkdir -p "$PGDATA"
  chown postgres:postgres "$PGDATA"
  chmod 700 "$PGDATA"
  exec setpriv --reuid=postgres --regid=postgres --init-groups "${BASH_SOURCE[0]}" "$@"
fi

if [ "$1" = postgres ] && [ ! -s "$PGDATA/PG_VERSION" ]; then
  : "${POSTGRES_USER:=postgres}"
  : "${POSTGRES_DB:=$POSTGRES_USER}"
  auth="${POSTGRES_HOST_AUTH_METHOD:-}"
  if [ -z "${POSTGRES_PASSWORD:-}" ] && [ "$auth" != trust ]; then
    echo "error: the database is uninitialized and POSTGRES_PASSWORD is not set" >&2
    echo "  (set it, or POSTGRES_HOST_AUTH_METHOD=trust to allow every connection)" >&2
    exit 1
  fi
  auth="${auth:-scram-sha-256}"
  pwargs=()
  if [ -n "${POSTGRES_PASSWORD:-}" ]; then
    pwargs=(--pwfile=<(printf '%s\n' "$POSTGRES_PASSWORD"))
  fi
  # shellcheck disable=SC2086  # POSTGRES_INITDB_ARGS is words, as in the official image
  initdb --username="$POSTGRES_USER" "${pwargs[@]}" --auth-local=trust ${POSTGRES_INITDB_ARGS:-}
  printf "\nlisten_addresses = '*'\n" >> "$PGDATA/postgresql.conf"
  printf '\nhost all all all %s\n' "$auth" >> "$PGDATA/pg_hba.conf"
  pg_ctl -D "$PGDATA" -o "-c listen_addresses='' -p ${PGPORT:-5432}" -w start
  psql=(psql -v ON_ERROR_STOP=1 --username "$POSTGRES_USER" --no-password --no-psqlrc)
  if [ "$POSTGRES_DB" != postgres ]; then
    "${psql[@]}" --dbname postgres --set db="$POSTGRES_DB" <<<'CREATE DATABASE :"db";'
  fi
  for f in /docker-entrypoint-initdb.d/*; do
    case "$f" in
      *.sh) echo "running $f"; . "$f" ;;
      *.sql) echo "running $f"; "${psql[@]}" --dbname "$POSTGRES_DB" -f "$f" ;;
      *) [ -e "$f" ] && echo "ignoring $f" ;;
    esac
  done
  pg_ctl -D "$PGDATA" -m fast -w stop
  echo "PostgreSQL init process complete; ready for start up."
fi

exec "$@"
