# The rigfit stack: gateway (api), trainer, render broker, render workers and PostgreSQL.
#
#   rigfit curve keygen --out keys                # once: CURVE key pairs for broker, workers and clients
#   export RIGFIT_CURVE_DIR=$PWD/keys             # (the key files must be readable by uid 1000)
#   export POSTGRES_PASSWORD=$(openssl rand -hex 24)   # URL-safe characters only: it goes into a database URL
#   docker compose up -d --scale renderer=8
#   docker compose exec api rigfit keys create alice   # an API key (printed once)
#   curl http://127.0.0.1:8000/health
#
# Nothing secret has a default: compose refuses to start without POSTGRES_PASSWORD and RIGFIT_CURVE_DIR.
# Inside the compose network the broker binds all interfaces, so CURVE is required for the broker and for
# everyone who talks to it (renderers, trainer, api). The gateway is published on 127.0.0.1:8000 unless
# RIGFIT_API_PUBLISH says otherwise (for example 0.0.0.0:8000 behind a TLS proxy).
# Settings are RIGFIT_<FLAG> environment variables (docs/contract.md); others, like RIGFIT_MAX_UPLOAD_MB,
# RIGFIT_RETENTION_DAYS or RIGFIT_LEASE_S, can be added to the api and trainer environments.

x-rigfit: &rigfit
  build: .
  image: rigfit:latest
  restart: unless-stopped
  init: true

services:
  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: rigfit
      POSTGRES_DB: rigfit
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (URL-safe characters)}
    volumes:
      - rigfit-postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U rigfit -d rigfit"]
      interval: 5s
      timeout: 5s
      retries: 20
      start_period: 10s

  broker:
    <<: *rigfit
    command: ["rigfit", "broker"]
    environment:
      RIGFIT_BIND: tcp://0.0.0.0:5555
      RIGFIT_CURVE_DIR: /keys
    volumes:
      - ${RIGFIT_CURVE_DIR:?set RIGFIT_CURVE_DIR to a folder made by rigfit curve keygen}:/keys:ro

  renderer:
    <<: *rigfit
    command: ["rigfit", "renderer"]
    environment:
      RIGFIT_CONNECT: tcp://broker:5555
      RIGFIT_CURVE_DIR: /keys
      RIGFIT_CACHE: /cache
    depends_on:
      - broker
    volumes:
      - ${RIGFIT_CURVE_DIR:?set RIGFIT_CURVE_DIR to a folder made by rigfit curve keygen}:/keys:ro
      - rigfit-cache:/cache

  trainer:
    <<: *rigfit
    command: ["rigfit", "trainer"]
    stop_grace_period: 30s  # SIGTERM: it hands its frame in flight back to the queue, then exits
    environment:
      RIGFIT_BROKER: tcp://broker:5555
      RIGFIT_CURVE_DIR: /keys
      RIGFIT_DATABASE: postgresql://rigfit:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/rigfit
      RIGFIT_DATA: /data
    depends_on:
      postgres:
        condition: service_healthy
      broker:
        condition: service_started
    volumes:
      - ${RIGFIT_CURVE_DIR:?set RIGFIT_CURVE_DIR to a folder made by rigfit curve keygen}:/keys:ro
      - rigfit-data:/data

  api:
    <<: *rigfit
    command: ["rigfit", "api"]
    environment:
      RIGFIT_HOST: 0.0.0.0
      RIGFIT_PORT: "8000"
      RIGFIT_BROKER: tcp://broker:5555
      RIGFIT_CURVE_DIR: /keys
      RIGFIT_DATABASE: postgresql://rigfit:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/rigfit
      RIGFIT_DATA: /data
    ports:
      - ${RIGFIT_API_PUBLISH:-127.0.0.1:8000}:8000
    depends_on:
      postgres:
        condition: service_healthy
      broker:
        condition: service_started
    volumes:
      - ${RIGFIT_CURVE_DIR:?set RIGFIT_CURVE_DIR to a folder made by rigfit curve keygen}:/keys:ro
      - rigfit-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 5
      start_period: 60s

volumes:
  rigfit-data: {}
  rigfit-cache: {}
  rigfit-postgres: {}
