#!/bin/sh
# The compose deployment's one-shot 'minio-init' (image minio/mc), at every `docker compose up`: the
# bucket, and two users instead of the root credentials: the writer (BORE_S3_WRITER_KEY_ID: read,
# write and delete objects in bore-store; the code location and the workers) and the
# reader (BORE_S3_READER_KEY_ID: list and get in bore-store only; the planner). Neither may create or
# delete buckets, change policies or manage users. Idempotent: a secret rotated in .env is set again.
# The alias 'bore' (root) comes from MC_HOST_bore in the environment, never from a command line.
set -eu
mc mb --ignore-existing bore/bore-store
mc admin policy create bore bore-store-write /deploy/store-write.json
mc admin policy create bore bore-store-read /deploy/store-read.json
attach() {  # policy user: attach, and accept "already attached"
    out=$(mc admin policy attach bore "$1" --user "$2" 2>&1) || case "$out" in
        *"already in effect"*|*"already attached"*) ;;
        *) echo "$out" >&2; exit 1 ;;
    esac
}
mc admin user add bore "$BORE_S3_WRITER_KEY_ID" "$BORE_S3_WRITER_SECRET"
attach bore-store-write "$BORE_S3_WRITER_KEY_ID"
mc admin user add bore "$BORE_S3_READER_KEY_ID" "$BORE_S3_READER_SECRET"
attach bore-store-read "$BORE_S3_READER_KEY_ID"
echo "minio-init: bucket bore-store; users $BORE_S3_WRITER_KEY_ID (bore-store-write), $BORE_S3_READER_KEY_ID (bore-store-read)"
