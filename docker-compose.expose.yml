# Opt-in, for an operator on the deployment's own host: publishes PostgreSQL, MinIO (S3 API and
# console) and Redis on 127.0.0.1 only, never on the range's network:
#   docker compose -f docker-compose.yml -f docker-compose.expose.yml up -d
# Then e.g. the planner's commands from this host, with the reader's credentials from .env:
#   BORE_READ_ONLY=1 BORE_STORE=s3://bore-store/fleet BORE_S3_ENDPOINT=http://127.0.0.1:9000 \
#   AWS_ACCESS_KEY_ID=<BORE_S3_READER_KEY_ID> AWS_SECRET_ACCESS_KEY=<BORE_S3_READER_SECRET> \
#   BORE_CATALOG_URL=postgresql+psycopg://bore_reader:<BORE_PG_READER_PASSWORD>@127.0.0.1:5432/bore_catalog \
#   bore plan --launcher L01
# From another machine, reach them through SSH (ssh -L 5432:127.0.0.1:5432 host), not by widening
# these bindings. Checked by tests/test_deploy_security.py.
services:
  postgres:
    ports:
      - "127.0.0.1:${BORE_PG_HOST_PORT:-5432}:5432"
  minio:
    ports:
      - "127.0.0.1:${BORE_MINIO_HOST_PORT:-9000}:9000"
      - "127.0.0.1:${BORE_MINIO_CONSOLE_HOST_PORT:-9001}:9001"
  redis:
    ports:
      - "127.0.0.1:${BORE_REDIS_HOST_PORT:-6379}:6379"
