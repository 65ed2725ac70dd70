"""Make a few deepfake-like frames of the sample rig for the demo (not used by any fitting code).

Usage: python scripts/demo_frames.py REG_DIR OUT_DIR
Renders three expressions through `rigfit render` (the registered image path), then damages them as a
puppeteering deepfake would (bench/targets.damage: colour shift, blur, noise, JPEG, a small shift).
"""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from targets import damage  # noqa: E402

EXPRESSIONS = {
    "01_jaw_open": {"jaw": {"rotation_quaternion": [0.9914, 0.1305, 0, 0]}},
    "02_lip_corners": {"lip_corner.L": {"location": [0.004, 0, 0.006]}, "lip_corner.R": {"location": [-0.004, 0, 0.006]}},
    "03_brows_and_lids": {"brow_inner.L": {"location": [0, 0, 0.006]}, "brow_inner.R": {"location": [0, 0, 0.006]},
                          "lid.T.L": {"rotation_quaternion": [0.9659, 0.2588, 0, 0]},
                          "lid.T.R": {"rotation_quaternion": [0.9659, 0.2588, 0, 0]}},
}


def main(reg_dir: str, out_dir: str) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rigfit = str(Path(sys.executable).parent / "rigfit")
    rng = np.random.default_rng(3)
    for name, bones in EXPRESSIONS.items():
        pose = out / f"{name}.pose.json"
        pose.write_text(json.dumps({"bones": bones}))
        clean = out / f"{name}.clean.png"
        subprocess.run([rigfit, "render", reg_dir, "--pose", str(pose), "--out", str(clean)], check=True)
        img = cv2.imread(str(clean))[:, :, ::-1]
        cv2.imwrite(str(out / f"{name}.png"), damage(img, rng)[:, :, ::-1])
        clean.unlink()
        pose.unlink()


if __name__ == "__main__":
    main(*sys.argv[1:3])
