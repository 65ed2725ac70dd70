"""/api/v1/jobs through FastAPI's TestClient: frames decoded and written at upload, every upload limit, options,
paging, cancel, isolation between keys, events, previews, animations and retention. No trainer: frames are
ended through the store's queue (claim / complete / fail), the protocol trainers use. The sample rig is
registered once for the module (a real `rigfit register` subprocess)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from api_helpers import assert_error
from jobs_helpers import (  # noqa: F401 - env is a fixture
    API, MAX_FRAMES, MAX_UPLOAD_MB, MB, H, env, jpeg, parse_sse, png, post_job, snapshot, video, zip_bytes,
)


# -- creating jobs ----------------------------------------------------------------------------------------------

def test_image_frames_become_a_queued_job(env):
    frames = [(f"take_{i}.png", png(seed=i), "image/png") for i in (3, 1, 2)]
    resp = post_job(env, frames)
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert job["state"] == "queued" and job["id"]
    assert (job["frames_total"], job["frames_done"], job["eta_s"], job["error"]) == (3, 0, None, None)
    assert job["rig_id"] == env["rig"]["id"]
    folder = env["data"] / "jobs" / job["id"] / "frames"
    assert sorted(p.name for p in folder.iterdir()) == ["0.png", "1.png", "2.png"]
    for n, (_, data, _) in enumerate(frames):  # upload order, pixels kept (same size)
        want = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert np.array_equal(cv2.imread(str(folder / f"{n}.png")), want)
    assert [f.source for f in env["store"].frames(job["id"])] == ["take_3.png", "take_1.png", "take_2.png"]
    info = json.loads((env["data"] / "jobs" / job["id"] / "job.json").read_text())
    assert (info["fps"], info["start_frame"]) == (24.0, 0)
    assert env["client"].get(f"{API}/jobs/{job['id']}", headers=H(env)).json() == job
    assert list((env["data"] / "tmp").iterdir()) == []


def test_frames_are_conformed_to_the_registration(env):
    """Grayscale is expanded, RGBA composited on the background, other sizes of the same aspect resampled."""
    resp = post_job(env, [("gray.png", png(512, 512, 1, value=200), "image/png"),
                          ("clear.png", png(128, 128, 4, value=0), "image/png")])
    assert resp.status_code == 202, resp.text
    folder = env["data"] / "jobs" / resp.json()["id"] / "frames"
    gray, clear = (cv2.imread(str(folder / f"{n}.png"), cv2.IMREAD_UNCHANGED) for n in (0, 1))
    assert gray.shape == clear.shape == (256, 256, 3)
    assert (gray == 200).all() and (clear == 0).all()


def test_zip_of_frames_in_natural_order(env):
    entries = {"take/": b"", "take/f10.png": png(seed=10), "take/f2.png": png(seed=2), "take/f1.png": png(seed=1),
               "take/readme.txt": b"notes", "__MACOSX/take/._f1.png": b"junk", "take/.hidden.png": b"junk"}
    resp = post_job(env, [("frames.zip", zip_bytes(entries), "application/zip")])
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert job["frames_total"] == 3
    assert [f.source for f in env["store"].frames(job["id"])] == ["take/f1.png", "take/f2.png", "take/f10.png"]
    got = cv2.imread(str(env["data"] / "jobs" / job["id"] / "frames" / "2.png"))
    assert np.array_equal(got, cv2.imdecode(np.frombuffer(entries["take/f10.png"], np.uint8), cv2.IMREAD_COLOR))


def test_video_frames_and_fps(env):
    resp = post_job(env, [("clip.mp4", video(4, fps=10), "video/mp4")], start_frame="5")
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert job["frames_total"] == 4
    assert [f.source for f in env["store"].frames(job["id"])] == [f"clip.mp4#{i}" for i in range(4)]
    info = json.loads((env["data"] / "jobs" / job["id"] / "job.json").read_text())
    assert (info["fps"], info["start_frame"]) == (10.0, 5)
    assert cv2.imread(str(env["data"] / "jobs" / job["id"] / "frames" / "3.png")).shape == (256, 256, 3)


def test_file_without_a_usable_name_is_sniffed(env):
    resp = post_job(env, [("blob", png(seed=4), "application/octet-stream")])
    assert resp.status_code == 202, resp.text
    assert [f.source for f in env["store"].frames(resp.json()["id"])] == ["blob"]


def _symlink(name, info):
    info.create_system = 3
    info.external_attr = (0o120777 << 16)


def encrypted_zip() -> bytes:
    """A zip whose entry says it is encrypted (flag bit 0 in the local and central headers)."""
    data = bytearray(zip_bytes({"a.png": png()}))
    for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        at = data.index(sig) + off
        data[at] |= 0x1
    return bytes(data)


LIMITS = {
    "too_many_images": (lambda: [(f"f{i}.png", png(64, 64, seed=i), "image/png") for i in range(MAX_FRAMES + 1)],
                        422, "too_many_frames", str(MAX_FRAMES)),
    "far_too_many_images": (lambda: [(f"f{i}.png", b"x", "image/png") for i in range(MAX_FRAMES + 3)], 422,
                            "too_many_frames", str(MAX_FRAMES)),
    "too_many_in_zip": (lambda: [("z.zip", zip_bytes({f"f{i}.png": png(64, 64, seed=i) for i in range(MAX_FRAMES + 1)}),
                                  "application/zip")], 422, "too_many_frames", str(MAX_FRAMES)),
    "too_many_in_video": (lambda: [("long.mp4", video(MAX_FRAMES + 2), "video/mp4")], 422, "too_many_frames",
                          str(MAX_FRAMES)),
    "image_too_large_png": (lambda: [("big.png", png(700, 700, value=1), "image/png")], 422, "image_too_large",
                            "big.png"),
    "image_too_large_jpeg": (lambda: [("ok.png", png(), "image/png"), ("big.jpg", jpeg(800, 800), "image/jpeg")],
                             422, "image_too_large", "big.jpg"),
    "image_too_large_in_zip": (lambda: [("z.zip", zip_bytes({"a/big.png": png(700, 700, value=1)}), "application/zip")],
                               422, "image_too_large", "a/big.png"),
    "video_too_large": (lambda: [("wide.mp4", video(2, 640, 640), "video/mp4")], 422, "image_too_large", "wide.mp4"),
    "wrong_aspect_ratio": (lambda: [("wide.png", png(320, 256), "image/png")], 422, "frame_invalid", "aspect ratio"),
    "video_wrong_aspect_ratio": (lambda: [("wide.mp4", video(2, 96, 64), "video/mp4")], 422, "frame_invalid",
                                 "aspect ratio"),
    "tiny_frame": (lambda: [("tiny.png", png(16, 16), "image/png")], 422, "frame_invalid", "tiny.png"),
    "corrupt_image": (lambda: [("broken.png", b"\x89PNG\r\n\x1a\n" + b"\0" * 50, "image/png")], 422, "frame_invalid",
                      "broken.png"),
    "second_frame_bad": (lambda: [("good.png", png(), "image/png"), ("bad.jpg", b"not a jpeg", "image/jpeg")], 422,
                         "frame_invalid", "frame 1"),
    "empty_zip": (lambda: [("empty.zip", zip_bytes({}), "application/zip")], 422, "frames_invalid", "no images"),
    "zip_without_images": (lambda: [("docs.zip", zip_bytes({"a.txt": b"x", "b/": b""}), "application/zip")], 422,
                           "frames_invalid", "no images"),
    "zip_dot_dot_entry": (lambda: [("evil.zip", zip_bytes({"ok.png": png(), "../evil.png": png()}), "application/zip")],
                          422, "zip_unsafe", "../evil.png"),
    "zip_absolute_entry": (lambda: [("evil.zip", zip_bytes({"/tmp/evil.png": png()}), "application/zip")], 422,
                           "zip_unsafe", "outside"),
    "zip_symlink": (lambda: [("link.zip", zip_bytes({"link.png": b"/etc/passwd"}, tweak=_symlink), "application/zip")],
                    422, "zip_unsafe", "symbolic link"),
    "zip_encrypted": (lambda: [("secret.zip", encrypted_zip(), "application/zip")], 422,
                      "zip_unsafe", "encrypted"),
    "zip_bomb_ratio": (lambda: [("bomb.zip", zip_bytes({"bomb.png": b"\0" * (8 * MB)}), "application/zip")], 422,
                       "zip_unsafe", "bomb"),
    "zip_bomb_total": (lambda: [("bomb.zip", zip_bytes({f"b{i}.png": b"\0" * (9 * MB) for i in range(2)}),
                                 "application/zip")], 422, "zip_unsafe", "unpacks to"),
    "zip_corrupt": (lambda: [("bad.zip", b"PK\x03\x04" + b"\x01" * 200, "application/zip")], 422, "zip_invalid",
                    "bad.zip"),
    "video_without_frames": (lambda: [("empty.avi", video(0, ext="avi"), "video/x-msvideo")], 422, "frames_invalid",
                             "no frames"),
    "unreadable_video": (lambda: [("junk.mp4", b"\0\0\0\x18ftypmp42" + b"\0" * 100, "video/mp4")], 422,
                         "frames_invalid", "junk.mp4"),  # and no server path in the message (checked below)
    "video_and_image": (lambda: [("a.png", png(), "image/png"), ("clip.mp4", video(2), "video/mp4")], 422,
                        "frames_invalid", "not a mix"),
    "two_zips": (lambda: [("a.zip", zip_bytes({"a.png": png()}), "application/zip"),
                          ("b.zip", zip_bytes({"b.png": png()}), "application/zip")], 422, "frames_invalid", "mix"),
    "unknown_type": (lambda: [("notes.txt", b"hello", "text/plain")], 422, "frames_invalid", "notes.txt"),
    "upload_too_large": (lambda: [("huge.png", b"\0" * (MAX_UPLOAD_MB * MB + MB // 2), "image/png")], 413,
                         "upload_too_large", f"{MAX_UPLOAD_MB} MB"),
    "request_too_large": (lambda: [(f"h{i}.png", b"\0" * (2 * MB), "image/png") for i in range(3)], 413,
                          "upload_too_large", f"{MAX_UPLOAD_MB} MB"),
}


@pytest.mark.parametrize("case", list(LIMITS))
def test_every_limit_and_bad_input_is_a_4xx_that_leaves_nothing(env, case):
    make, status, code, needle = LIMITS[case]
    before = snapshot(env)
    resp = post_job(env, make())
    msg = assert_error(resp, status, code, needle)
    print(f"BAD-INPUT | {case} | {resp.status_code} {code} | {msg} |")  # `pytest -s` lists every answer
    assert str(env["data"].parent) not in msg, "an error message shows a server path"
    assert snapshot(env) == before


def test_options(env):
    c = env["client"]
    ok = post_job(env, [("a.png", png(), "image/png")],
                  options=json.dumps({"method": "cmaes", "budget": {"renders": 50}, "bones": ["jaw", "lip.T"]}))
    assert ok.status_code == 202, ok.text
    assert ok.json()["options"] == {"method": "cmaes", "budget": {"renders": 50}, "bones": ["jaw", "lip.T"]}
    assert env["store"].get_job(None, ok.json()["id"]).options == ok.json()["options"]
    head = post_job(env, [("a.png", png(), "image/png")],  # the head bone is a name `bones` may hold (head_motion)
                    options=json.dumps({"bones": ["jaw", "head"], "head_motion": True}))
    assert head.status_code == 202, head.text
    before = snapshot(env)
    for options, status, code, needle in [
            ('{"smoothing": 1.5}', 400, "bad_options", "smoothing"),
            ('{"head_motion": "maybe"}', 400, "bad_options", "head_motion"),
            ('{"colour": "red"}', 422, "option_unsupported", "colour"),
            ("{not json", 400, "bad_options", "JSON"),
            ("[1, 2]", 400, "bad_options", "object"),
            ('{"expressiveness": 5}', 400, "bad_options", "expressiveness"),
            ('{"method": "magic"}', 400, "bad_options", "magic"),
            ('{"bones": ["jaw", "tail"]}', 400, "bad_options", "tail")]:
        assert_error(post_job(env, [("a.png", png(), "image/png")], options=options), status, code, needle)
    assert snapshot(env) == before
    assert c.get(f"{API}/jobs/{ok.json()['id']}", headers=H(env)).json()["options"]["method"] == "cmaes"


def test_isolation_between_keys(env):
    c = env["client"]
    assert_error(post_job(env, [("a.png", png(), "image/png")], who="bob"), 404, "rig_not_found")
    job = post_job(env, [("a.png", png(), "image/png")]).json()
    jid = job["id"]
    (env["data"] / "jobs" / jid / "previews").mkdir()
    (env["data"] / "jobs" / jid / "previews" / "0.png").write_bytes(png())
    for method, suffix in [("GET", ""), ("GET", "/events"), ("GET", "/animation"), ("GET", "/animation?format=fbx"),
                           ("GET", "/frames/0/preview.png"), ("POST", "/cancel")]:
        other = c.request(method, f"{API}/jobs/{jid}{suffix}", headers=H(env, "bob"))
        missing = c.request(method, f"{API}/jobs/{'0' * 32}{suffix}", headers=H(env, "bob"))
        assert_error(other, 404, "job_not_found")
        assert other.json()["error"]["message"].replace(jid, "ID") == missing.json()["error"]["message"].replace("0" * 32, "ID")
    assert jid not in {j["id"] for j in c.get(f"{API}/jobs?limit=100", headers=H(env, "bob")).json()["items"]}
    assert c.get(f"{API}/jobs/{jid}", headers=H(env)).json()["state"] == "queued"


def test_paging_and_state_filter(env):
    c = env["client"]
    bob_rig = c.post(f"{API}/rigs", headers=H(env, "bob"),
                     files={"file": ("s.blend", (env["data"] / "rigs" / env["rig"]["id"] / "upload" / "sample.blend").read_bytes())})
    assert bob_rig.status_code == 201, bob_rig.text
    ids = []
    for i in range(3):
        resp = post_job(env, [("a.png", png(seed=i), "image/png")], who="bob", rig_id=bob_rig.json()["id"])
        assert resp.status_code == 202, resp.text
        ids.append(resp.json()["id"])
    assert c.post(f"{API}/jobs/{ids[0]}/cancel", headers=H(env, "bob")).status_code == 200
    page = c.get(f"{API}/jobs?limit=2", headers=H(env, "bob")).json()
    assert (page["total"], page["offset"], page["limit"]) == (3, 0, 2)
    assert [j["id"] for j in page["items"]] == [ids[2], ids[1]]  # newest first
    assert [j["id"] for j in c.get(f"{API}/jobs?limit=2&offset=2", headers=H(env, "bob")).json()["items"]] == [ids[0]]
    cancelled = c.get(f"{API}/jobs?state=cancelled", headers=H(env, "bob")).json()
    assert (cancelled["total"], [j["id"] for j in cancelled["items"]]) == (1, [ids[0]])
    assert c.get(f"{API}/jobs?state=queued", headers=H(env, "bob")).json()["total"] == 2
    assert_error(c.get(f"{API}/jobs?limit=101", headers=H(env, "bob")), 422, "invalid_request", "limit")


def test_cancel(env):
    c = env["client"]
    jid = post_job(env, [("a.png", png(), "image/png"), ("b.png", png(seed=1), "image/png")]).json()["id"]
    resp = c.post(f"{API}/jobs/{jid}/cancel", headers=H(env))
    assert resp.status_code == 200, resp.text
    job = resp.json()
    assert job["state"] == "cancelled" and job["finished_at"] and job["eta_s"] is None
    assert_error(c.post(f"{API}/jobs/{jid}/cancel", headers=H(env)), 409, "job_finished", "cancelled")
    events = parse_sse(c.get(f"{API}/jobs/{jid}/events", headers=H(env)).text)
    assert events[-1]["event"] == "done" and events[-1]["data"]["state"] == "cancelled"
    assert_error(c.get(f"{API}/jobs/{jid}/animation?format=bvh", headers=H(env)), 409, "animation_empty")


