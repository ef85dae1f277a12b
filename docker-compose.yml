# dlolab on PostgreSQL + Redis: the same commands `make run` starts, with the environment switched.
# Scale workers with `docker compose up --scale worker=4`.
# DLOLAB_ADMIN_TOKEN has no default: `DLOLAB_ADMIN_TOKEN=$(openssl rand -hex 24) docker compose up`
# (the api, worker and viewer also refuse a token under 24 characters or a well-known default
# when they listen beyond loopback, as here: docs/ACCESS.md).
x-dlolab: &dlolab
  image: dlolab:latest
  build: .
  working_dir: /app
  environment: &env
    DATABASE_URL: postgresql+psycopg2://dlolab:dlolab@postgres:5432/dlolab
    DLOLAB_BROKER_URL: redis://redis:6379/0
    DLOLAB_DATA_DIR: /data
    DLOLAB_HOST: 0.0.0.0
    DLOLAB_ADMIN_TOKEN: ${DLOLAB_ADMIN_TOKEN:?set DLOLAB_ADMIN_TOKEN to a random secret of at least 24 characters (openssl rand -hex 24 makes one)}
  volumes:
    - dlolab-data:/data
  depends_on: &infra
    postgres:
      condition: service_healthy
    redis:
      condition: service_started

# the api, worker and viewer start once the migrations have run
x-after-migrate: &after_migrate
  <<: *infra
  migrate:
    condition: service_completed_successfully

services:
  migrate:
    <<: *dlolab
    command: [".venv/bin/python", "-m", "backend.cli", "migrate"]
    restart: "no"

  api:
    <<: *dlolab
    command: [".venv/bin/python", "-m", "backend.cli", "api"]
    depends_on: *after_migrate
    ports:
      - "8000:8000"

  worker:
    <<: *dlolab
    command: [".venv/bin/python", "-m", "backend.cli", "worker"]
    depends_on: *after_migrate

  viewer:
    <<: *dlolab
    command: [".venv/bin/python", "-m", "backend.cli", "viewer"]
    depends_on: *after_migrate
    environment:
      <<: *env
      DLOLAB_VIEWER_PORT: "8080"
      # inside the container it listens on all of the container's addresses, so that the
      # published port reaches it; the host publishes it on loopback only (docs/VIEWER.md:
      # put a TLS proxy in front to serve it further, and set DLOLAB_VIEWER_URL on the api)
      DLOLAB_VIEWER_HOST: "0.0.0.0"
    ports:
      - "127.0.0.1:8080:8080"

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: dlolab
      POSTGRES_PASSWORD: dlolab
      POSTGRES_DB: dlolab
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U dlolab"]
      interval: 2s
      retries: 30

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data

volumes:
  dlolab-data:
  pg-data:
  redis-data:
