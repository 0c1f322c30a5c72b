# AutoRecon at scale: PostgreSQL for jobs, MinIO for artifacts, one API server and N workers.
#
#   docker compose up -d --build                      API on http://localhost:8080, 2 workers
#   docker compose up -d --scale worker=4             more workers (any number)
#   docker compose exec server autorecon keys create --name me
#   docker compose logs -f server worker
#
# The server and the workers share nothing but the database and the bucket, so each can be
# scaled on its own. The credentials below are for a local trial: change them (here and in
# AWS_*) before exposing anything.
name: autorecon

x-autorecon-env: &autorecon-env
  AUTORECON_DATABASE_URL: postgres://autorecon:autorecon@postgres:5432/autorecon
  AUTORECON_STORE_URL: s3://autorecon/artifacts
  AUTORECON_DATA_DIR: /var/lib/autorecon
  AUTORECON_LOG_FORMAT: json
  AWS_ACCESS_KEY_ID: autorecon
  AWS_SECRET_ACCESS_KEY: autorecon-secret
  AWS_REGION: us-east-1
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_ALLOW_HTTP: "true"

x-autorecon-depends: &autorecon-depends
  postgres:
    condition: service_healthy
  createbucket:
    condition: service_completed_successfully

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: autorecon
      POSTGRES_PASSWORD: autorecon
      POSTGRES_DB: autorecon
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U autorecon -d autorecon"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: autorecon
      MINIO_ROOT_PASSWORD: autorecon-secret
    volumes:
      - minio:/data
    ports:
      - "127.0.0.1:9001:9001" # web console, loopback only
    restart: unless-stopped

  # One-shot: waits for MinIO, creates the bucket if it is missing, exits 0.
  createbucket:
    image: minio/mc:latest
    depends_on:
      - minio
    entrypoint: ["/bin/sh", "-c"]
    command:
      - |
        set -e
        tries=0
        until mc alias set store http://minio:9000 autorecon autorecon-secret >/dev/null 2>&1; do
          tries=$$((tries + 1))
          if [ "$$tries" -ge 60 ]; then echo "minio did not answer" >&2; exit 1; fi
          sleep 1
        done
        mc mb --ignore-existing store/autorecon
    restart: "no"

  server:
    build:
      context: .
      dockerfile: Dockerfile.server
    image: autorecon-server:latest
    command: ["server", "--bind", "0.0.0.0:8080"]
    environment:
      <<: *autorecon-env
    ports:
      - "8080:8080"
    depends_on: *autorecon-depends
    restart: unless-stopped

  worker:
    build:
      context: .
      dockerfile: Dockerfile.worker
    image: autorecon-worker:latest
    command: ["worker"]
    environment:
      <<: *autorecon-env
    depends_on: *autorecon-depends
    deploy:
      replicas: 2
    # A worker told to stop hands its job back to the queue at the next check.
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  postgres:
  minio:
