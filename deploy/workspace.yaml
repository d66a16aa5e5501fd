# Dagster webserver and daemon load the project's code from the `code` service (gRPC, port 4000).
load_from:
  - grpc_server:
      host: code
      port: 4000
      location_name: bore
