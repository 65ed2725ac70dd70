"""Temporal smoothing of an animation's frames that does not lag (pure numpy: `rigfit fit` and the gateway use it).

    smooth_frames(frames, smoothing, fps) -> list[dict]

Contract:
- `frames`: rigfit.animation/1 frame dicts (docs/contract.md "Pose and animation JSON"). Returns NEW dicts (deep
  copies: the input is never modified), ordered by "frame", with the same keys; only the values of the bone
  channels (location, rotation_quaternion, scale) and of "shape_keys" change. smoothing <= 0 (or NaN) gives
  equal copies; smoothing > 1 counts as 1.
- A series is one channel (one bone's location / rotation_quaternion / scale, or one shape key) over a run
  of CONSECUTIVE frame numbers where it is present: a gap in the frame numbers (a failed or missing frame) or
  a frame without that channel ends the run, and nothing is smoothed across it.
- Filter: zero-phase, adaptive (One-Euro-style). Frame t gets the exponential smoothing factor
  alpha_t = 1 / (1 + fps / (2 pi fc_t)), cutoff fc_t = min_cutoff + 0.5 fps * max(0, z_t - 0.5) Hz, where z_t is
  the series' speed (the central difference (x[t+1] - x[t-1]) / 2, low-passed at 2 Hz like One-Euro's
  d_cutoff, the largest over the components) in units of the series' own jitter sigma (a robust noise level
  from the median absolute deviation of the second differences). So still, jittery segments get min_cutoff,
  while a real movement (a jaw opening in 1-2 frames) opens the filter to almost no smoothing; one setting
  suits locations in any unit, quaternions and shape keys alike. The exponential filter runs forward and
  backward with these alphas and the two results are averaged (and the speed is low-passed the same way).
  The whole is exactly reversal-symmetric (the reversed series gives the reversed result), so the lag of
  the forward pass is cancelled by the equal lead of the backward pass: zero phase, a step still crosses its
  midpoint at the same frame and a ramp is not delayed (a symmetric kernel reproduces a straight line).
  Unlike the causal One-Euro filter, the speed is measured on the input, centred, not on the lagging output.
- Strength: min_cutoff = (fps/2)^(1-s) * 0.5^s Hz for smoothing s in (0, 1]: geometric, monotonic, from the
  Nyquist frequency (almost no smoothing) as s -> 0 down to 0.5 Hz (about +-8 frames at 24 fps) at s = 1.
- Quaternions (w first) are made sign-continuous first (q and -q are one rotation: each is flipped into the
  hemisphere of the previous frame's), filtered per component and renormalised; the output keeps the
  sign-continuous choice (Blender's per-component keyframe interpolation needs it). Other channels: per
  component, clipped to the series' input [min, max] (the filter never extrapolates anyway).
- Evidence: a frame flagged "no_face", with confidence <= 0 or with non-finite values is not evidence: its value
  is replaced by the linear interpolation of the nearest evidence frames of its series (held constant beyond
  the first / last one), then smoothed with its neighbours. A series without evidence is left as is. An
  evidence frame's confidence c (0..1, None = 1) scales its alpha (c * alpha_t): a doubtful frame pulls less.
- The output never holds NaN or inf where the series had evidence.
"""

from __future__ import annotations

import math

import numpy as np

BONE_CHANNELS = ("location", "rotation_quaternion", "scale")
MIN_CUTOFF_HZ = 0.5       # the cutoff on still segments at smoothing = 1
D_CUTOFF_HZ = 2.0         # the low-pass on the speed estimate (One-Euro's d_cutoff)
DEAD_ZONE = 0.5           # speeds below this (noise sigmas per frame) are jitter: they do not open the filter
BETA = 0.5                # cutoff increase per noise sigma per frame above the dead zone, in units of fps


def min_cutoff(smoothing: float, fps: float) -> float:
    """The cutoff (Hz) on still segments for smoothing in (0, 1] (see the module docstring)."""
    hi = fps / 2.0
    lo = min(MIN_CUTOFF_HZ, hi)
    s = min(max(float(smoothing), 0.0), 1.0)
    return hi ** (1.0 - s) * lo ** s


def _copy(v):
    """A deep copy of JSON-like data (dicts and lists; other values are shared: they are immutable)."""
    if isinstance(v, dict):
        return {k: _copy(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_copy(x) for x in v]
    return v


def _weight(frame: dict) -> float:
    if "no_face" in (frame.get("flags") or []):
        return 0.0
    c = frame.get("confidence")
    try:
        c = 1.0 if c is None else float(c)
    except (TypeError, ValueError):
        return 1.0
    return min(max(c, 0.0), 1.0) if math.isfinite(c) else 1.0


def _channels(frame: dict):
    """(key, value) of every channel in a frame: key ("bone", name, channel) or ("shape", name)."""
    for name, chans in (frame.get("bones") or {}).items():
        for ch in BONE_CHANNELS:
            if isinstance((chans or {}).get(ch), (list, tuple)):
                yield ("bone", name, ch), chans[ch]
    for name, v in (frame.get("shape_keys") or {}).items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            yield ("shape", name), v


def _set(frame: dict, key: tuple, value: np.ndarray) -> None:
    if key[0] == "shape":
        frame["shape_keys"][key[1]] = float(value[0])
    else:
        frame["bones"][key[1]][key[2]] = value.tolist()


def _alpha(cutoff, fps: float):
    """The exponential smoothing factor of a first-order low-pass at `cutoff` Hz, sampled at fps."""
    return 1.0 / (1.0 + fps / (2.0 * math.pi * cutoff))


def _zero_phase_ema(x: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """The mean of the forward and the backward exponential filter of x (n, k) with per-frame alphas."""
    n = len(x)
    fwd, bwd = x.copy(), x.copy()
    for t in range(1, n):
        fwd[t] = fwd[t - 1] + alpha[t] * (x[t] - fwd[t - 1])
        u = n - 1 - t
        bwd[u] = bwd[u + 1] + alpha[u] * (x[u] - bwd[u + 1])
    return (fwd + bwd) / 2.0


def _prepare(x: np.ndarray, w: np.ndarray, quat: bool):
    """One series x (n, k), evidence weights w (n,) -> (x sign-continuous with its non-evidence frames
    interpolated, per-frame alpha scale, jitter sigma per component, central difference), or None."""
    n = len(x)
    ok = (w > 0) & np.isfinite(x).all(axis=1)
    if not ok.any():
        return None
    x = x.copy()
    if quat:                                            # sign-continuous over the evidence frames
        prev = None
        for t in np.flatnonzero(ok):
            if prev is not None and float(np.dot(x[t], x[prev])) < 0:
                x[t] = -x[t]
            prev = t
    idx = np.arange(n)
    for c in range(x.shape[1]):                         # non-evidence frames: interpolated from evidence
        x[~ok, c] = np.interp(idx[~ok], idx[ok], x[ok, c])
    cd = np.zeros_like(x)
    if n >= 2:
        cd[1:-1] = (x[2:] - x[:-2]) / 2.0
        cd[0], cd[-1] = x[1] - x[0], x[-1] - x[-2]
    sigma = np.zeros(x.shape[1])
    if n >= 3:
        d2 = (x[2:] - 2.0 * x[1:-1] + x[:-2])[ok[2:] & ok[1:-1] & ok[:-2]]
        if len(d2):
            sigma = 1.4826 * np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0) / math.sqrt(6.0)
    sigma = np.maximum(sigma, 1e-9 * (1.0 + np.abs(x).max()))
    return x, np.where(ok, w, 1.0), sigma, cd


def _smooth_group(items: list, fps: float, fc0: float) -> list[np.ndarray]:
    """Smooth prepared series of the same frames together (one batched recursion): their new values."""
    n = len(items[0][0])
    widths = np.cumsum([x.shape[1] for x, *_ in items])[:-1]
    speeds = np.split(_zero_phase_ema(np.hstack([cd for *_, cd in items]),
                                      np.full((n, 1), _alpha(D_CUTOFF_HZ, fps))), widths, axis=1)
    alphas = []
    for (x, scale, sigma, _), speed in zip(items, speeds):
        z = (np.abs(speed) / sigma).max(axis=1)         # noise sigmas per frame
        alpha = _alpha(fc0 + BETA * fps * np.maximum(z - DEAD_ZONE, 0.0), fps) * scale
        alphas.append(np.repeat(alpha[:, None], x.shape[1], axis=1))
    return np.split(_zero_phase_ema(np.hstack([x for x, *_ in items]), np.hstack(alphas)), widths, axis=1)


def smooth_frames(frames: list[dict], smoothing: float, fps: float) -> list[dict]:
    """Smoothed deep copies of `frames`, ordered by "frame" (see the module docstring)."""
    out = sorted((_copy(f) for f in frames), key=lambda f: f["frame"])
    s = float(smoothing) if smoothing is not None else 0.0
    if not s > 0 or len(out) < 2:
        return out
    fps = float(fps) if fps and float(fps) > 0 else 24.0
    fc0 = min_cutoff(s, fps)
    weights = np.array([_weight(f) for f in out])
    runs: dict[tuple, list[list[tuple[int, list | float]]]] = {}
    for i, f in enumerate(out):
        for key, value in _channels(f):
            series = runs.setdefault(key, [])
            last = series[-1][-1][0] if series else None
            if last is None or last != i - 1 or out[last]["frame"] + 1 != f["frame"]:
                series.append([])                      # a gap, or the channel missing in between: a new run
            series[-1].append((i, value))
    groups: dict[tuple[int, ...], list[tuple[tuple, bool, tuple]]] = {}
    for key, series in runs.items():
        quat = key[0] == "bone" and key[2] == "rotation_quaternion"
        for run in series:
            rows = tuple(i for i, _ in run)
            try:
                x = np.array([v for _, v in run], dtype=float)
            except (TypeError, ValueError):
                continue                                # ragged (malformed) channel: left as is
            x = x[:, None] if x.ndim == 1 else x
            if x.ndim != 2 or x.shape[1] == 0 or (quat and x.shape[1] != 4):
                continue
            prepared = _prepare(x, weights[list(rows)], quat)
            if prepared is not None:
                groups.setdefault(rows, []).append((key, quat, prepared))
    for rows, items in groups.items():
        news = _smooth_group([p for *_, p in items], fps, fc0)
        for (key, quat, (x, *_)), y in zip(items, news):
            if quat:
                norm = np.linalg.norm(y, axis=1, keepdims=True)
                y = np.where(norm > 1e-12, y / np.maximum(norm, 1e-12), x)
            else:
                y = np.clip(y, x.min(axis=0), x.max(axis=0))
            for i, v in zip(rows, y):
                _set(out[i], key, v)
    return out
