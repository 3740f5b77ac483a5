# Two API replicas, PostgreSQL, a Dask scheduler and two workers on one machine, from one image
# (docs/cluster.md). Build the image first (docker build -t hitchfit .), then:
#   docker compose -f deploy/compose.yaml up
# The APIs answer on 127.0.0.1:8000 and :8001; nothing else is published. Every API and worker
# mounts the shared store (the data directory) at the same path. Change the password.
name: hitchfit

x-hitchfit: &hitchfit
  image: hitchfit
  environment: &env
    HITCHFIT_DATABASE_URL: postgresql+psycopg://hitchfit:change-me@postgres:5432/hitchfit
    HITCHFIT_DATA_DIR: /var/lib/hitchfit
    HITCHFIT_DASK_SCHEDULER: tcp://scheduler:8786
  volumes:
    - hitchfit-data:/var/lib/hitchfit
  depends_on:
    postgres:
      condition: service_healthy
    scheduler:
      condition: service_started
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: hitchfit
      POSTGRES_PASSWORD: change-me
      POSTGRES_DB: hitchfit
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "hitchfit"]
      interval: 5s
      retries: 10
    restart: unless-stopped

  scheduler:
    image: hitchfit
    entrypoint: ["dask"]
    command: ["scheduler", "--port", "8786", "--no-dashboard"]
    healthcheck:
      disable: true
    restart: unless-stopped

  worker-1:
    <<: *hitchfit
    hostname: worker-1
    command: ["worker", "tcp://scheduler:8786", "--nworkers", "1"]
    healthcheck:
      disable: true

  worker-2:
    <<: *hitchfit
    hostname: worker-2
    command: ["worker", "tcp://scheduler:8786", "--nworkers", "1"]
    healthcheck:
      disable: true

  api-1:
    <<: *hitchfit
    hostname: api-1
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8000:8000"

  api-2:
    <<: *hitchfit
    hostname: api-2
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8001:8000"

volumes:
  hitchfit-data:
  postgres-data:
