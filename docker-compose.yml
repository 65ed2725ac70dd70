# Placeholder until the gateway issue: the renderer is the only service with a command of its own so far.
# The broker, trainer, api and PostgreSQL services arrive with their issues.
services:
  renderer:
    build: .
    command: ["rigfit", "renderer", "--connect", "${RIGFIT_BROKER:?set RIGFIT_BROKER, e.g. tcp://broker:5555}"]
    environment:
      RIGFIT_CONNECT: ${RIGFIT_BROKER:?set RIGFIT_BROKER}
    volumes:
      - rigfit-data:/data
volumes:
  rigfit-data: {}
