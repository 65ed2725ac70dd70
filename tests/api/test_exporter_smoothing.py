"""The gateway's animation document applies the job's `smoothing` option (rigfit_trainer.smoothing) to the
stored per-frame results, at the document's fps; without the option the frames are as stored.

Jobs are inserted straight into the store with their options (the HTTP options parsing refused smoothing > 0
when this was written)."""

from __future__ import annotations

import json
import uuid

import numpy as np
import pytest

from rigfit_api.exporter import INFO_FILE, animation_document, job_dir
from rigfit_api.settings import Settings
from rigfit_api.store import Store
from rigfit_trainer.smoothing import smooth_frames

N = 40
FAILED = 20


@pytest.fixture
def store(tmp_path):
    s = Store.open(None, tmp_path)
    s.create_schema()
    yield s
    s.close()


def result(n: int, rng) -> dict:
    jaw = (1.0 if n >= 30 else 0.0) + 0.01 * rng.standard_normal()
    return {"source": f"clip.mp4#{n}", "loss": 0.01 + n * 1e-4, "confidence": None, "flags": [],
            "bones": {"Chin": {"location": [0.02 * rng.standard_normal(), 0.0, 0.0],
                               "rotation_quaternion": [1.0, 0.0, 0.0, 0.0]}},
            "shape_keys": {"Face/JawOpen": jaw}}


def make_job(store, options: dict, *, finish: bool = True, fps: float | None = None, settings=None) -> str:
    """A job whose frames were all fitted (frame FAILED failed), with the same results for every seed."""
    rig = store.find_rig("alice", "f" * 64) or store.add_rig("alice", uuid.uuid4().hex, "f" * 64, "rig.glb", {}, {})
    jid = uuid.uuid4().hex
    store.create_job("alice", jid, rig.id, options, [f"clip.mp4#{i}" for i in range(N)])
    if fps is not None:
        folder = job_dir(settings, jid)
        folder.mkdir(parents=True)
        (folder / INFO_FILE).write_text(json.dumps({"fps": fps, "start_frame": 100}), encoding="utf-8")
    rng = np.random.default_rng(0)
    results = [result(n, rng) for n in range(N)]
    for _ in range(N if finish else N // 2):
        c = store.claim("w1", 30)
        assert c is not None and c.job_id == jid
        if c.n == FAILED:
            assert store.fail(c, "no face found")
        else:
            assert store.complete(c, results[c.n], results[c.n]["loss"], 1.0)
    return jid


def jaw(doc) -> np.ndarray:
    return np.array([f["shape_keys"]["Face/JawOpen"] for f in doc["frames"]])


def test_document_is_smoothed_when_the_option_asks(store, tmp_path):
    settings = Settings(data=tmp_path)
    plain_id = make_job(store, {"method": "cmaes"})
    smooth_id = make_job(store, {"method": "cmaes", "smoothing": 0.5})
    plain, partial = animation_document(settings, store, store.get_job(None, plain_id))
    doc, partial2 = animation_document(settings, store, store.get_job(None, smooth_id))
    assert partial is partial2 is False
    numbers = [n for n in range(N) if n != FAILED]
    assert [f["frame"] for f in plain["frames"]] == [f["frame"] for f in doc["frames"]] == numbers
    # without the option: the stored results, untouched
    rng = np.random.default_rng(0)
    stored = [result(n, rng) for n in range(N)]
    assert [f["shape_keys"] for f in plain["frames"]] == [stored[n]["shape_keys"] for n in numbers]
    assert [f["bones"] for f in plain["frames"]] == [stored[n]["bones"] for n in numbers]
    # with it: exactly smooth_frames of those frames at the document's fps, everything else kept
    assert doc["frames"] == smooth_frames(plain["frames"], 0.5, plain["fps"])
    assert {k: v for k, v in doc.items() if k != "frames"} == {k: v for k, v in plain.items() if k != "frames"}
    assert [(f["source"], f["loss"], f["flags"]) for f in doc["frames"]] == \
           [(f["source"], f["loss"], f["flags"]) for f in plain["frames"]]
    assert jaw(doc).tolist() != jaw(plain).tolist()
    still = slice(0, FAILED)                            # frames 0..19, before the failed one
    assert np.std(jaw(doc)[still]) < np.std(jaw(plain)[still]) / 1.5
    assert doc["frames"][29 - 1]["shape_keys"]["Face/JawOpen"] < 0.1      # frame 29: jaw still closed
    assert doc["frames"][30 - 1]["shape_keys"]["Face/JawOpen"] > 0.9      # frame 30: open, not lagged


def test_smoothing_uses_the_jobs_fps_and_applies_to_partial_documents(store, tmp_path):
    settings = Settings(data=tmp_path)
    raw_id = make_job(store, {"method": "cmaes"}, fps=30.0, settings=settings)
    raw, _ = animation_document(settings, store, store.get_job(None, raw_id))
    jid = make_job(store, {"method": "cmaes", "smoothing": 1.0}, finish=False, fps=30.0, settings=settings)
    doc, partial = animation_document(settings, store, store.get_job(None, jid))
    assert partial is True and doc["partial"] is True and doc["fps"] == 30.0
    assert [f["frame"] for f in doc["frames"]] == [100 + n for n in range(N // 2)]
    assert doc["frames"] == smooth_frames(raw["frames"][:N // 2], 1.0, 30.0)
    assert doc["frames"] != smooth_frames(raw["frames"][:N // 2], 1.0, 24.0)


@pytest.mark.parametrize("options", [{"smoothing": 0}, {"smoothing": 0.0}, {"smoothing": None}, {}])
def test_no_smoothing_leaves_the_frames_as_stored(store, tmp_path, options):
    settings = Settings(data=tmp_path)
    a, _ = animation_document(settings, store, store.get_job(None, make_job(store, {"method": "cmaes", **options})))
    b, _ = animation_document(settings, store, store.get_job(None, make_job(store, {"method": "cmaes"})))
    assert a["frames"] == b["frames"]
