"""Temporal smoothing (rigfit_trainer.smoothing): identity at 0, jitter removed, no lag, fast motion kept,
quaternion signs, gaps, no_face frames, no NaN, inputs untouched."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from rigfit_trainer.smoothing import min_cutoff, smooth_frames

FPS = 24.0


def frames_of(values: dict[str, np.ndarray], numbers=None, quats=None, flags=None, conf=None) -> list[dict]:
    """Frames with one shape key per entry of `values`, a Chin bone (location from "loc" if given)."""
    n = len(next(iter(values.values())))
    numbers = list(range(n)) if numbers is None else list(numbers)
    out = []
    for i in range(n):
        bone = {"location": [float(values["loc"][i]) if "loc" in values else 0.0, 0.0, 0.0],
                "rotation_quaternion": [float(v) for v in quats[i]] if quats is not None else [1.0, 0, 0, 0],
                "scale": [1.0, 1.0, 1.0]}
        out.append({"frame": numbers[i], "source": f"clip.mp4#{i}", "loss": 0.01,
                    "confidence": None if conf is None else conf[i], "flags": list((flags or {}).get(i, [])),
                    "bones": {"Chin": bone},
                    "shape_keys": {f"Face/{k}": float(v[i]) for k, v in values.items() if k != "loc"}})
    return out


def key(frames, name="Face/A") -> np.ndarray:
    return np.array([f["shape_keys"][name] for f in frames])


def crossing(y: np.ndarray, level: float) -> float:
    """The (linearly interpolated) position where y first rises through `level`."""
    i = int(np.flatnonzero(y >= level)[0])
    return i - 1 + (level - y[i - 1]) / (y[i] - y[i - 1])


def noisy(n, sigma=0.01, seed=0):
    return sigma * np.random.default_rng(seed).standard_normal(n)


def all_numbers(frames):
    for f in frames:
        for chans in f["bones"].values():
            for v in chans.values():
                yield from v
        yield from f["shape_keys"].values()


def test_zero_smoothing_is_identity_and_inputs_are_untouched():
    fr = frames_of({"A": 0.3 + noisy(50), "loc": noisy(50, seed=1)})
    before = copy.deepcopy(fr)
    for s in (0, 0.0, None):
        got = smooth_frames(fr, s, FPS)
        assert got == before and got[0] is not fr[0] and got[0]["bones"] is not fr[0]["bones"]
    got = smooth_frames(fr, 1.0, FPS)
    assert fr == before, "smooth_frames modified its input"
    assert [set(f) for f in got] == [set(f) for f in fr] and got[3]["source"] == "clip.mp4#3"
    assert key(got).tolist() != key(fr).tolist()


def test_jitter_on_a_still_segment_is_removed_and_strength_is_monotonic():
    x = 0.3 + noisy(960)
    ratios = []
    for s in (0.1, 0.3, 0.6, 1.0):
        y = key(smooth_frames(frames_of({"A": x}), s, FPS))
        ratios.append(np.std(x) / np.std(y))
        assert abs(np.mean(y) - np.mean(x)) < 0.005
    assert ratios == sorted(ratios) and ratios[0] > 1.0
    assert ratios[-1] > 4.0, ratios
    assert [min_cutoff(s, FPS) for s in (0.01, 0.5, 1.0)] == sorted([min_cutoff(s, FPS) for s in (0.01, 0.5, 1.0)],
                                                                    reverse=True)
    assert min_cutoff(1.0, FPS) == pytest.approx(0.5) and min_cutoff(1e-9, FPS) == pytest.approx(FPS / 2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_step_is_not_lagged_and_stays_sharp(seed):
    t = np.arange(120)
    x = np.where(t >= 60, 1.0, 0.0) + noisy(120, seed=seed)
    y = key(smooth_frames(frames_of({"A": x}), 1.0, FPS))
    assert crossing(y, 0.5) == pytest.approx(crossing(x, 0.5), abs=0.5)
    assert y[60] > 0.9 and y[59] < 0.1              # the jaw opens in one frame, smoothed or not
    assert np.std(y[:40]) < np.std(x[:40]) / 3      # jitter away from the motion is still removed


def test_a_fast_jaw_opening_over_two_frames_is_kept():
    t = np.arange(96)
    truth = np.clip((t - 47) / 2.0, 0.0, 1.0)       # 0 up to frame 47, 0.5 at 48, 1 from 49
    y = key(smooth_frames(frames_of({"A": truth + noisy(96, 0.005)}), 1.0, FPS))
    assert y[49] > 0.9 and y[47] < 0.1 and abs(y[48] - 0.5) < 0.1


def test_a_ramp_and_a_sine_are_followed_without_delay():
    t = np.arange(200)
    inner = slice(24, -24)
    ramp = 0.005 * t
    y = key(smooth_frames(frames_of({"A": ramp + noisy(200, seed=3)}), 1.0, FPS))
    err = (y - ramp)[inner]
    assert abs(np.mean(err)) / 0.005 < 0.5                      # the offset in frames: a lag would show here
    assert np.sqrt(np.mean(err ** 2)) < 0.008                   # and the jitter (0.01) is reduced on it too
    phase = 2 * np.pi * 0.5 * t / FPS                           # 0.5 Hz: a slow mouth movement
    x = 0.5 + 0.4 * np.sin(phase) + noisy(200, seed=4)
    y = key(smooth_frames(frames_of({"A": x}), 1.0, FPS))
    basis = np.stack([np.sin(phase), np.cos(phase), np.ones_like(phase)], axis=1)[inner]
    (a, b, c), *_ = np.linalg.lstsq(basis, y[inner], rcond=None)
    assert a == pytest.approx(0.4, abs=0.01) and c == pytest.approx(0.5, abs=0.005)   # not flattened
    assert abs(math.atan2(b, a)) / (2 * np.pi * 0.5 / FPS) < 0.25                     # phase shift, in frames


def test_zero_phase_reversing_the_input_reverses_the_output():
    rng = np.random.default_rng(5)
    x = np.cumsum(rng.standard_normal(80)) * 0.02 + noisy(80, seed=6)
    fwd = key(smooth_frames(frames_of({"A": x}), 0.7, FPS))
    rev = key(smooth_frames(frames_of({"A": x[::-1].copy()}), 0.7, FPS))
    np.testing.assert_allclose(fwd, rev[::-1], atol=1e-12)


def test_quaternion_sign_flips_make_no_spikes():
    n = 80
    ang = 0.3 + noisy(n, 0.01, seed=7)             # a still rotation about x, jittered
    q = np.stack([np.cos(ang / 2), np.sin(ang / 2), np.zeros(n), np.zeros(n)], axis=1)
    flipped = q.copy()
    flipped[1::3] *= -1.0                          # the same rotations, every third one as -q
    got = smooth_frames(frames_of({"A": np.zeros(n)}, quats=flipped), 1.0, FPS)
    out = np.array([f["bones"]["Chin"]["rotation_quaternion"] for f in got])
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-9)
    assert (out @ out[0] > 0).all(), "the output is sign-continuous"
    out_ang = 2 * np.arctan2(np.abs(out[:, 1]), np.abs(out[:, 0]))
    assert np.max(np.abs(out_ang - 0.3)) < 0.02 and np.std(out_ang) < np.std(ang) / 3
    ref = np.array([f["bones"]["Chin"]["rotation_quaternion"]
                    for f in smooth_frames(frames_of({"A": np.zeros(n)}, quats=q), 1.0, FPS)])
    np.testing.assert_allclose(out, ref, atol=1e-12)


def test_a_gap_in_frame_numbers_splits_the_sequence():
    numbers = list(range(30)) + list(range(31, 61))     # frame 30 failed
    x = np.r_[np.zeros(30), np.ones(30)] + noisy(60, seed=8)
    fr = frames_of({"A": x}, numbers=numbers)
    y = key(smooth_frames(fr, 1.0, FPS))
    y_a = key(smooth_frames(fr[:30], 1.0, FPS))
    y_b = key(smooth_frames(fr[30:], 1.0, FPS))
    np.testing.assert_allclose(y, np.r_[y_a, y_b], atol=1e-12)
    shuffled = [fr[i] for i in np.random.default_rng(0).permutation(60)]
    got = smooth_frames(shuffled, 1.0, FPS)
    assert [f["frame"] for f in got] == numbers and key(got).tolist() == y.tolist()


def test_a_channel_missing_in_some_frames_is_smoothed_where_present():
    x = 0.3 + noisy(60, seed=9)
    fr = frames_of({"A": x, "B": x})
    for f in fr[20:25]:
        del f["shape_keys"]["Face/B"]
    del fr[40]["bones"]["Chin"]
    got = smooth_frames(fr, 1.0, FPS)
    assert all("Face/B" not in f["shape_keys"] for f in got[20:25]) and "Chin" not in got[40]["bones"]
    b_first = np.array([f["shape_keys"]["Face/B"] for f in got[:20]])
    np.testing.assert_allclose(b_first, key(smooth_frames(fr[:20], 1.0, FPS), "Face/B"), atol=1e-12)
    assert np.std(key(got)) < np.std(x) / 3           # A (present everywhere) is one series


def test_no_face_frames_are_not_evidence():
    n = 60
    x = 0.3 + noisy(n, seed=10)
    x[25:30] = [5.0, float("nan"), -3.0, 0.9, 0.0]      # garbage where no face was seen
    fr = frames_of({"A": x}, flags={i: ["no_face"] for i in range(25, 30)})
    got = smooth_frames(fr, 1.0, FPS)
    y = key(got)
    assert np.all(np.isfinite(y)) and np.max(np.abs(y - 0.3)) < 0.03
    assert got[26]["flags"] == ["no_face"]
    ys = key(smooth_frames(frames_of({"A": x}, flags={i: ["no_face"] for i in range(n)}), 1.0, FPS))
    assert np.array_equal(ys, x, equal_nan=True)       # no evidence at all: left as it was


def test_low_confidence_frames_pull_less():
    x = np.full(60, 0.3)
    x[30] = 0.8                                         # an outlier
    conf = [1.0] * 60
    sure = key(smooth_frames(frames_of({"A": x}, conf=conf), 1.0, FPS))
    conf[30] = 0.1
    doubt = key(smooth_frames(frames_of({"A": x}, conf=conf), 1.0, FPS))
    assert abs(doubt[30] - 0.3) < abs(sure[30] - 0.3)


def test_shape_keys_stay_within_their_input_range_and_no_nan():
    rng = np.random.default_rng(11)
    x = np.clip(np.cumsum(rng.standard_normal(100)) * 0.05, 0.0, 1.0)
    loc = rng.standard_normal(100)
    q = rng.standard_normal((100, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for s in (0.05, 0.5, 1.0):
        got = smooth_frames(frames_of({"A": x, "loc": loc}, quats=q), s, FPS)
        y = key(got)
        assert y.min() >= x.min() and y.max() <= x.max()
        assert all(math.isfinite(v) for v in all_numbers(got))
    assert smooth_frames([], 1.0, FPS) == []
    one = frames_of({"A": np.array([0.5])})
    assert smooth_frames(one, 1.0, FPS) == one
    const = frames_of({"A": np.full(10, 0.25)})
    assert all(math.isfinite(v) for v in all_numbers(smooth_frames(const, 1.0, FPS)))
    assert key(smooth_frames(const, 1.0, FPS)) == pytest.approx(np.full(10, 0.25))
