#!/usr/bin/env bash
# README command 2: install whatever is missing (idempotent; the Python packages, and chromium for the page
# test), then run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
bash scripts/install_browser.sh   # chromium + chromium-driver for the page test
exec .venv/bin/python -m pytest "$@"
