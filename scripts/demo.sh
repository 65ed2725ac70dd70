#!/usr/bin/env bash
# The main job on the sample rig: register it, make a few deepfake-like frames, fit them, write the
# animation (JSON and FBX) and a preview sheet (target | fit | difference per frame).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=var/sample
rm -rf "$OUT/registration" "$OUT/frames"
echo "[demo] rigfit register $OUT/sample_rig.blend --out $OUT/registration"
.venv/bin/rigfit register "$OUT/sample_rig.blend" --out "$OUT/registration"
echo "[demo] making deepfake-like frames -> $OUT/frames"
.venv/bin/python scripts/demo_frames.py "$OUT/registration" "$OUT/frames"
echo "[demo] rigfit fit $OUT/registration $OUT/frames --out $OUT/animation.json --preview $OUT/preview.png"
.venv/bin/rigfit fit "$OUT/registration" "$OUT/frames" --out "$OUT/animation.json" --preview "$OUT/preview.png" \
  --options '{"method": "approximator", "budget": {"renders": 400}}'
.venv/bin/python -m rigfit_renderer.export "$OUT/registration" "$OUT/animation.json" "$OUT/animation.fbx" > /dev/null
echo "[demo] done: $OUT/animation.json, $OUT/animation.fbx, $OUT/preview.png (open it), $OUT/registration/neutral.png"
