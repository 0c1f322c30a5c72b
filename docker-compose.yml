# AutoRecon at scale: PostgreSQL for jobs, SeaweedFS (S3) for artifacts, one API server and
# N workers.
#
#   docker compose up -d --build                      API and viewer on http://localhost:8080
#   docker compose up -d --scale worker=4             more workers (any number)
#   docker compose exec server autorecon keys create --name me
#   docker compose logs -f server worker
#
# SeaweedFS stands in for MinIO, whose community images are gone: it is actively released
# (Apache-2.0, a release every few weeks), serves S3 from one container, and needs no cluster
# layout step before the first bucket. The server and the workers share nothing but the
# database and the bucket, so each can be scaled on its own. Model weights go in ./models
# (`autorecon models import` there, or copy dinov2_vits14.safetensors in); the workers read
# them. The credentials below are for a local trial: change them (here, in seaweedfs/s3.json
# and in AWS_*) before exposing anything.
name: autorecon

x-autorecon-env: &autorecon-env
  AUTORECON_DATABASE_URL: postgres://autorecon:autorecon@postgres:5432/autorecon
  AUTORECON_STORE_URL: s3://autorecon/artifacts
  AUTORECON_DATA_DIR: /var/lib/autorecon
  AUTORECON_MODELS_DIR: /models
  AUTORECON_LOG_FORMAT: json
  AWS_ACCESS_KEY_ID: autorecon
  AWS_SECRET_ACCESS_KEY: autorecon-secret
  AWS_REGION: us-east-1
  AWS_ENDPOINT_URL: http://seaweedfs:8333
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

  seaweedfs:
    image: chrislusf/seaweedfs:3.97
    command: ["server", "-dir=/data", "-s3", "-s3.port=8333", "-s3.config=/etc/seaweedfs/s3.json"]
    volumes:
      - seaweedfs:/data
      - ./seaweedfs/s3.json:/etc/seaweedfs/s3.json:ro
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:8333/healthz"]
      interval: 2s
      timeout: 5s
      retries: 60
    restart: unless-stopped

  # One-shot: creates the bucket if it is missing, exits 0.
  createbucket:
    image: amazon/aws-cli:2.27.50
    depends_on:
      seaweedfs:
        condition: service_healthy
    environment:
      AWS_ACCESS_KEY_ID: autorecon
      AWS_SECRET_ACCESS_KEY: autorecon-secret
      AWS_REGION: us-east-1
    entrypoint: ["/bin/sh", "-c"]
    command:
      - |
        set -e
        aws --endpoint-url http://seaweedfs:8333 s3api head-bucket --bucket autorecon 2>/dev/null \
          || aws --endpoint-url http://seaweedfs:8333 s3api create-bucket --bucket autorecon
    restart: "no"

  server:
    build:
      context: .
      dockerfile: Dockerfile.server
    image: autorecon-server:latest
    command: ["server", "--bind", "0.0.0.0:8080"]
    environment:
      <<: *autorecon-env
      # Web pages on these origins may call the API (comma-separated; empty: none).
      AUTORECON_CORS_ORIGINS: ""
    ports:
      - "8080:8080"
    depends_on: *autorecon-depends
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/readyz"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  worker:
    build:
      context: .
      dockerfile: Dockerfile.worker
    image: autorecon-worker:latest
    command: ["worker"]
    environment:
      <<: *autorecon-env
    volumes:
      - ./models:/models:ro
    depends_on: *autorecon-depends
    # A worker that cannot reach its database cannot take jobs.
    healthcheck:
      test: ["CMD", "autorecon", "keys", "list"]
      interval: 30s
      timeout: 10s
      retries: 3
    deploy:
      replicas: 2
    # A worker told to stop hands its job back to the queue at the next check.
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  postgres:
  seaweedfs:
