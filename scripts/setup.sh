#!/usr/bin/env bash
# README command 1: set everything up and run the main job on the bundled sample rig.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
bash scripts/demo.sh
