# Placeholder until the gateway issue (api, trainer, PostgreSQL and health checks arrive with it).
# The render pool: one broker and N render workers (`docker compose up --scale renderer=8`).
# Inside one compose network the broker binds all interfaces, so CURVE keys are required
# (`rigfit curve keygen --out keys`, mounted read-only).
services:
  broker:
    build: .
    command: ["rigfit", "broker", "--bind", "tcp://0.0.0.0:5555", "--curve-dir", "/keys"]
    volumes:
      - ${RIGFIT_CURVE_DIR:?set RIGFIT_CURVE_DIR to a folder made by rigfit curve keygen}:/keys:ro
  renderer:
    build: .
    command: ["rigfit", "renderer", "--connect", "tcp://broker:5555", "--curve-dir", "/keys", "--cache", "/cache"]
    depends_on: [broker]
    volumes:
      - ${RIGFIT_CURVE_DIR:?set RIGFIT_CURVE_DIR}:/keys:ro
      - rigfit-cache:/cache
volumes:
  rigfit-cache: {}
