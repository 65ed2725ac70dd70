"""Frames of a registered rig that really move its face, for the end-to-end tests of the studio clients."""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np

from conftest import subprocess_env
from test_up_e2e import RIGFIT


def posed_frames(stack, rig: dict, folder) -> list[str]:
    """Neutral, the control with the widest rotation range turned to 80% of it (kaiju: the jaw), neutral:
    `rigfit render` of the registration into `folder` (p0.png, p1.png, p2.png), so the fitted animation moves
    visibly between frames 0 and 1. Returns the three paths."""
    reg_dir = stack.data / "rigs" / rig["id"] / "reg"
    controls = rig["registration"]["facial_controls"]
    control, axis, angle = max(((c, i, lo if -lo > hi else hi) for c in controls
                                for i, (lo, hi) in enumerate(c["search_space"]["rotation_euler_deg"])),
                               key=lambda t: abs(t[2]))
    half = math.radians(0.8 * angle) / 2
    delta = np.array([math.cos(half), 0.0, 0.0, 0.0])
    delta[1 + axis] = math.sin(half)
    w, x, y, z = (control.get("neutral") or {}).get("rotation_quaternion") or (1.0, 0.0, 0.0, 0.0)
    dw, dx, dy, dz = delta  # q_neutral * q_delta (registration.SearchSpace)
    q = [w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
         w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw]
    pose = folder.parent / f"{folder.name}-pose.json"  # beside the folder: the folder holds only the frames
    pose.write_text(json.dumps({"bones": {control["name"]: {"rotation_quaternion": q}}}))
    posed = folder / "p1.png"
    proc = subprocess.run([str(RIGFIT), "render", str(reg_dir), "--pose", str(pose), "--out", str(posed)],
                          capture_output=True, text=True, timeout=120, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-2000:]
    neutral = (reg_dir / "neutral.png").read_bytes()
    (folder / "p0.png").write_bytes(neutral)
    (folder / "p2.png").write_bytes(neutral)
    return [str(folder / f"p{i}.png") for i in range(3)]
