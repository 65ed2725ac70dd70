#!/usr/bin/env bash
# Create .venv and install rigfit's four packages with the pinned versions (idempotent: a stamp of
# the inputs skips pip when nothing changed), then generate the sample rig (deterministic) if missing.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for c in python3.11 python3; do
    if command -v "$c" >/dev/null && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then PY=$c; break; fi
  done
fi
[ -n "$PY" ] || { echo "rigfit needs Python 3.11 (bpy 5.0 is built for it): install python3.11 or set PYTHON=" >&2; exit 1; }

[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp_want=$( (echo "$ROOT"; cat constraints.txt proto/pyproject.toml services/*/pyproject.toml scripts/install.sh) | sha256sum | cut -c1-16)
stamp_have=$(cat .venv/.rigfit-stamp 2>/dev/null || true)
if [ "$stamp_want" != "$stamp_have" ]; then
  echo "[install] pip install (constraints.txt)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -c constraints.txt \
    -e proto -e services/renderer -e services/trainer -e services/api \
    pytest pytest-timeout psutil hypothesis schemathesis PyYAML selenium
  echo "$stamp_want" > .venv/.rigfit-stamp
else
  echo "[install] up to date"
fi

SAMPLE=var/sample/sample_rig.blend
if [ ! -f "$SAMPLE" ] || [ services/renderer/rigfit_renderer/sample_rig.py -nt "$SAMPLE" ]; then
  echo "[install] generating the sample rig -> $SAMPLE"
  mkdir -p var/sample
  .venv/bin/python -m rigfit_renderer.sample_rig --out "$SAMPLE" > var/sample/build.log 2>&1 || {
    tail -20 var/sample/build.log >&2; echo "sample rig generation failed (log: $ROOT/var/sample/build.log)" >&2; exit 1; }
fi
