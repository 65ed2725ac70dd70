"""Preview sheets: one row per frame, target | fit | difference, for a person to open."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def sheet(rows: list[tuple[str, np.ndarray, np.ndarray]]) -> np.ndarray:
    """rows: (label, target, fit), each (H, W, 3) uint8 RGB -> one (rows*(H+20), 3*W, 3) uint8 image."""
    import cv2

    out = []
    for label, target, fit in rows:
        diff = np.abs(target.astype(np.int16) - fit.astype(np.int16)).max(axis=2).astype(np.uint8)
        diff = cv2.applyColorMap(np.clip(diff.astype(np.int32) * 4, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
        row = np.concatenate([target, fit, diff[:, :, ::-1]], axis=1)
        bar = np.full((20, row.shape[1], 3), 32, np.uint8)
        cv2.putText(bar, f"{label}   target | fit | difference x4", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (230, 230, 230), 1, cv2.LINE_AA)
        out.append(np.concatenate([bar, row], axis=0))
    return np.concatenate(out, axis=0) if out else np.zeros((1, 1, 3), np.uint8)


def write_sheet(path: str | Path, rows) -> Path:
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), sheet(rows)[:, :, ::-1]):
        raise OSError(f"could not write {path}")
    return path
