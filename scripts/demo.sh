#!/usr/bin/env bash
# The main job on the sample rig: register it, prepare it (the start encoder, a shortened budget here), make a
# few deepfake-like frames, fit them with the default method (flow, head motion on), write the animation
# (JSON and FBX) and a preview sheet (target | fit | difference per frame).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=var/sample
rm -rf "$OUT/registration" "$OUT/frames"
echo "[demo] rigfit register $OUT/sample_rig.blend --out $OUT/registration"
.venv/bin/rigfit register "$OUT/sample_rig.blend" --out "$OUT/registration"
echo "[demo] rigfit prepare $OUT/registration --renders 1000 --seconds 30"
.venv/bin/rigfit prepare "$OUT/registration" --renders 1000 --seconds 30 > /dev/null
echo "[demo] making deepfake-like frames -> $OUT/frames"
.venv/bin/python scripts/demo_frames.py "$OUT/registration" "$OUT/frames"
echo "[demo] rigfit fit $OUT/registration $OUT/frames --out $OUT/animation.json --preview $OUT/preview.png"
.venv/bin/rigfit fit "$OUT/registration" "$OUT/frames" --out "$OUT/animation.json" --preview "$OUT/preview.png"
.venv/bin/python -m rigfit_renderer.export "$OUT/registration" "$OUT/animation.json" "$OUT/animation.fbx" > /dev/null
echo "[demo] done: $OUT/animation.json, $OUT/animation.fbx, $OUT/preview.png (open it), $OUT/registration/neutral.png"
