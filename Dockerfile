# The project's image: code location, Dagster webserver and daemon, Celery workers (docker-compose.yml).
FROM python:3.11.11-slim-bookworm
# open3d needs libusb-1.0 and libgomp at import time
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libusb-1.0-0 libgomp1 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/dagster/app
COPY pyproject.toml README.md ./
COPY analytics analytics
COPY sensors sensors
COPY storage storage
COPY pipelines pipelines
RUN pip install --no-cache-dir ".[deploy,distributed]"
COPY deploy/workspace.yaml /opt/dagster/app/workspace.yaml
COPY deploy/dagster.yaml /opt/dagster/home/dagster.yaml
ENV DAGSTER_HOME=/opt/dagster/home
EXPOSE 3000 4000
CMD ["dagster", "code-server", "start", "-h", "0.0.0.0", "-p", "4000", "-m", "pipelines.dagster.celery_definitions"]
