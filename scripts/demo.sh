#!/usr/bin/env bash
# The main job on the sample rig: register it, then render a pose through the registered image path.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=var/sample
rm -rf "$OUT/registration"
echo "[demo] rigfit register $OUT/sample_rig.blend --out $OUT/registration"
.venv/bin/rigfit register "$OUT/sample_rig.blend" --out "$OUT/registration"
cat > "$OUT/jaw_open.json" <<'JSON'
{"bones": {"jaw": {"rotation_quaternion": [0.9914, 0.1305, 0, 0]},
           "lid.T.L": {"rotation_quaternion": [0.9659, 0.2588, 0, 0]}}}
JSON
.venv/bin/rigfit render "$OUT/registration" --pose "$OUT/jaw_open.json" --out "$OUT/jaw_open.png"
echo "[demo] done: $OUT/registration/neutral.png, $OUT/registration/impact/, $OUT/jaw_open.png"
