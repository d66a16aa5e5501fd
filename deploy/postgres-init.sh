#!/bin/bash
# First start of the compose PostgreSQL (an empty data volume), as its superuser over the local
# socket (docker-entrypoint-initdb.d): the writer role 'bore' (password BORE_PG_PASSWORD from .env)
# and its two databases, 'dagster' (Dagster's instance) and 'bore_catalog' (the run catalog; its own
# database since both use an alembic_version table). No other role may connect to them: the
# catalog's migrations give the reader role 'bore_reader' CONNECT and SELECT on the catalog only.
# 'bore' has CREATEROLE only so that the migrations can create bore_reader and 'bore deploy catalog'
# set its password (PostgreSQL 16: a CREATEROLE role manages only the roles it created).
# Checked by tests/test_deploy_security.py against Debian's PostgreSQL.
set -euo pipefail
: "${BORE_PG_PASSWORD:?BORE_PG_PASSWORD is not set: run make deploy-init (or bore deploy init) to write .env}"
psql -v ON_ERROR_STOP=1 --username "${POSTGRES_USER:-postgres}" --dbname postgres \
     --set=pw="$BORE_PG_PASSWORD" <<'SQL'
CREATE ROLE bore LOGIN CREATEROLE PASSWORD :'pw';
CREATE DATABASE dagster OWNER bore;
CREATE DATABASE bore_catalog OWNER bore;
REVOKE ALL ON DATABASE dagster FROM PUBLIC;
REVOKE ALL ON DATABASE bore_catalog FROM PUBLIC;
SQL
