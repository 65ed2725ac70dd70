"""The request mix of the soak (bench/soak.py): what each kind of request sends and what it must get back.

A kind is a group ("read": cheap reads that must answer 2xx; "hostile": requests that must be refused with a
4xx `{"error": {"code", "message"}}`; "good": a small job on the sample rig that must be accepted and later
complete), a weight in the seeded mix and a builder. The hostile requests reuse the project's hostile corpus:
its rig and frame files (tests/fixtures/make_hostile_inputs.py) and its cases with their statuses and codes
(tests/api/hostile_cases.py: RIG_REFUSALS, the refused FRAME_CASES, FIELD_CASES), plus bad keys, bad routes,
bad queries, garbage frames and oversized bodies and fields. `check` lists what is wrong with an answer:
a 5xx, an unexpected status or code, a malformed body, a traceback or a server path in the body.
"""

from __future__ import annotations

import json
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "api"))
from hostile_cases import FIELD_CASES, FRAME_CASES, RIG_REFUSALS, assert_no_leak  # noqa: E402

GOOD_OPTIONS = {"budget": {"renders": 20}}
UPLOAD_LIMIT_MB = 16  # RIGFIT_MAX_UPLOAD_MB of the soak's `rigfit up`: an oversized body costs 17 MiB, not 513
BLENDER_RIGS = {"damaged.fbx", "outside_lib.blend"}  # refused only once Blender has opened them: seconds each


@dataclass
class Req:
    kind: str
    method: str
    url: str
    expect: tuple[int, ...]      # statuses that are right
    code: str | None = None      # the error code that is right (None: any, for a refusal)
    key: str | None = "own"      # "own", "other", None (no header) or a literal key
    params: dict | None = None
    data: dict | None = None
    files: list | None = None
    headers: dict = field(default_factory=dict)
    frames: int = 0              # > 0: a good job of that many frames (tracked to its end)


@dataclass
class Context:
    key: str
    other_key: str
    rig_id: str
    bone: str
    neutral: bytes
    rig_file: Path
    corpus: dict[str, Path]
    roots: list[str]
    jobs: list[tuple[str, int]] = field(default_factory=list)  # good jobs: (id, frames sent)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add_job(self, job_id: str, frames: int) -> None:
        with self.lock:
            self.jobs.append((job_id, frames))

    def some_job(self, rng: np.random.Generator) -> str:
        with self.lock:
            return self.jobs[int(rng.integers(len(self.jobs)))][0]


def good_frames(neutral: bytes, n: int, rng: np.random.Generator) -> list[tuple]:
    """The neutral render and copies of it shifted by a few pixels, as `frames` multipart parts."""
    img = cv2.imdecode(np.frombuffer(neutral, np.uint8), cv2.IMREAD_COLOR)
    parts = []
    for i in range(n):
        shift = (0, 0) if i == 0 else tuple(int(v) for v in rng.integers(-3, 4, size=2))
        ok, png = cv2.imencode(".png", np.roll(img, shift=shift, axis=(0, 1)))
        parts.append(("frames", (f"f{i}.png", png.tobytes(), "image/png")))
    return parts


def _job(ctx: Context, kind: str, expect, code, files, **fields) -> Req:
    return Req(kind, "POST", "/jobs", expect, code, data={"rig_id": ctx.rig_id, **fields}, files=files)


def _neutral(ctx: Context) -> list[tuple]:
    return [("frames", ("neutral.png", ctx.neutral, "image/png"))]


def _corpus_file(ctx: Context, name: str, part: str) -> list[tuple]:
    return [(part, (name, ctx.corpus[name].read_bytes(), "application/octet-stream"))]


Builder = Callable[[Context, np.random.Generator], Req]
KINDS: dict[str, tuple[str, float, Builder]] = {}


def kind(name: str, group: str, weight: float):
    def register(fn: Builder) -> Builder:
        KINDS[name] = (group, weight, fn)
        return fn
    return register


# -- good jobs (their count is fixed by the plan, not drawn) ---------------------------------------------------
@kind("good_job", "good", 0.0)
def _good(ctx, rng):
    n = int(rng.integers(2, 4))
    req = _job(ctx, "good_job", (202,), None, good_frames(ctx.neutral, n, rng), options=json.dumps(GOOD_OPTIONS))
    req.frames = n
    return req


# -- cheap reads ---------------------------------------------------------------------------------------------
kind("health", "read", 5)(lambda ctx, rng: Req("health", "GET", "/health", (200,), key=None))
kind("rigs_list", "read", 4)(lambda ctx, rng: Req("rigs_list", "GET", "/rigs", (200,)))
kind("rig_get", "read", 4)(lambda ctx, rng: Req("rig_get", "GET", f"/rigs/{ctx.rig_id}", (200,)))
kind("neutral_png", "read", 4)(lambda ctx, rng: Req("neutral_png", "GET", f"/rigs/{ctx.rig_id}/neutral.png", (200,)))
kind("impact_png", "read", 2)(
    lambda ctx, rng: Req("impact_png", "GET", f"/rigs/{ctx.rig_id}/impact/{ctx.bone}.png", (200,)))
kind("jobs_list", "read", 4)(lambda ctx, rng: Req("jobs_list", "GET", "/jobs", (200,), params={"limit": 20}))
kind("job_get", "read", 7)(lambda ctx, rng: Req("job_get", "GET", f"/jobs/{ctx.some_job(rng)}", (200,)))
kind("job_animation", "read", 4)(lambda ctx, rng: Req(
    "job_animation", "GET", f"/jobs/{ctx.some_job(rng)}/animation", (200,), params={"format": "json"}))
kind("openapi", "read", 1)(lambda ctx, rng: Req("openapi", "GET", "/openapi.json", (200,), key=None))
kind("rig_reupload", "read", 1)(lambda ctx, rng: Req(  # the same file again: 200 with the existing rig
    "rig_reupload", "POST", "/rigs", (200,), files=[("file", (ctx.rig_file.name, ctx.rig_file.read_bytes()))]))


# -- keys, routes, queries -----------------------------------------------------------------------------------
@kind("bad_key", "hostile", 4)
def _bad_key(ctx, rng):
    fake = "rk_" + "".join(rng.choice(list("abcdefghijklmnopqrstuvwxyz0123456789"), size=43))
    return Req("bad_key", "GET", "/jobs", (401,), "unauthorized", key=[fake, "", "rk_", "x" * 4096][rng.integers(4)])


kind("no_key", "hostile", 2)(lambda ctx, rng: Req("no_key", "GET", f"/rigs/{ctx.rig_id}", (401,), "unauthorized", key=None))


@kind("other_key", "hostile", 3)
def _other_key(ctx, rng):
    if rng.random() < 0.5:
        return Req("other_key", "GET", f"/rigs/{ctx.rig_id}", (404,), "rig_not_found", key="other")
    return Req("other_key", "GET", f"/jobs/{ctx.some_job(rng)}", (404,), "job_not_found", key="other")


@kind("bad_route", "hostile", 3)
def _bad_route(ctx, rng):
    url = ["/nope", "/rigs/x/y/z", "/jobs/%2e%2e/%2e%2e/etc/passwd", "/" + "a" * 8000][rng.integers(4)]
    return Req("bad_route", "GET", url, (404,))


@kind("bad_method", "hostile", 2)
def _bad_method(ctx, rng):
    method, url = [("DELETE", "/jobs"), ("PUT", "/health"), ("PATCH", f"/rigs/{ctx.rig_id}")][rng.integers(3)]
    return Req("bad_method", method, url, (405,), "method_not_allowed")


@kind("unknown_id", "hostile", 2)
def _unknown_id(ctx, rng):
    if rng.random() < 0.5:
        return Req("unknown_id", "GET", "/jobs/" + "0" * 32, (404,), "job_not_found")
    return Req("unknown_id", "GET", f"/jobs/{ctx.some_job(rng)}/frames/99999/preview.png", (404,), "frame_not_found")


@kind("bad_query", "hostile", 2)
def _bad_query(ctx, rng):
    params = [{"limit": 1000}, {"limit": -1}, {"offset": "x"}, {"state": "bogus"}, {"limit": "9" * 5000}][rng.integers(5)]
    return Req("bad_query", "GET", "/jobs", (422,), "invalid_request", params=params)


kind("bad_format", "hostile", 1)(lambda ctx, rng: Req(
    "bad_format", "GET", f"/jobs/{ctx.some_job(rng)}/animation", (400,), "format_unknown", params={"format": "exe"}))
kind("bad_event_id", "hostile", 1)(lambda ctx, rng: Req(
    "bad_event_id", "GET", f"/jobs/{ctx.some_job(rng)}/events", (422,), headers={"Last-Event-ID": "not-a-number"}))


# -- options and form fields ---------------------------------------------------------------------------------
@kind("bad_options", "hostile", 8)
def _bad_options(ctx, rng):
    extra = [("frobnicate", 422, "option_unsupported", '{"frobnicate": 1}'),
             ("nan", 400, "bad_options", '{"smoothing": NaN}'),
             ("not_json", 400, "bad_options", "{budget: renders}"),
             ("unknown_bone", 400, "bad_options", '{"bones": ["no_such_bone"]}')]
    cases = [(c.name, c.status, c.code, c.http_fields) for c in FIELD_CASES] + [
        (n, s, c, {"options": v}) for n, s, c, v in extra]
    _name, status, code, fields = cases[rng.integers(len(cases))]
    return _job(ctx, "bad_options", (status,), code, _neutral(ctx), **fields)


@kind("bad_form", "hostile", 2)
def _bad_form(ctx, rng):
    which = rng.integers(4)
    if which == 0:
        return Req("bad_form", "POST", "/jobs", (422,), "invalid_request", files=_neutral(ctx))  # no rig_id
    if which == 1:
        return Req("bad_form", "POST", "/jobs", (404,), "rig_not_found", data={"rig_id": "0" * 32}, files=_neutral(ctx))
    if which == 2:
        return _job(ctx, "bad_form", (422,), "invalid_request", _neutral(ctx), bogus_field="1")
    return _job(ctx, "bad_form", (422,), "frames_invalid", None)  # no frames at all


# -- frames --------------------------------------------------------------------------------------------------
FRAME_REFUSALS = [c for c in FRAME_CASES if c.refuse]


@kind("bad_frames", "hostile", 8)
def _bad_frames(ctx, rng):
    which = int(rng.integers(3 + len(FRAME_REFUSALS)))
    if which == 0:
        files, code = [("frames", ("noise.png", rng.bytes(4096), "image/png"))], "frame_invalid"
    elif which == 1:
        files, code = [("frames", ("cut.png", ctx.neutral[: len(ctx.neutral) // 2], "image/png"))], "frame_invalid"
    elif which == 2:
        files, code = [("frames", ("notes.txt", b"not a frame\n" * 10, "text/plain"))], "frames_invalid"
    else:
        case = FRAME_REFUSALS[which - 3]
        return _job(ctx, "bad_frames", (case.status,), case.code, _corpus_file(ctx, case.name, "frames"))
    return _job(ctx, "bad_frames", (422,), code, files)


@kind("oversized", "hostile", 2)
def _oversized(ctx, rng):
    if rng.random() < 0.5:  # a body past the upload limit
        big = ctx.neutral + b"\0" * ((UPLOAD_LIMIT_MB + 1) * 2**20)
        return _job(ctx, "oversized", (413,), "upload_too_large", [("frames", ("big.png", big, "image/png"))])
    return _job(ctx, "oversized", (400, 413, 422), None, _neutral(ctx), options='{"a": "' + "x" * (2 * 2**20) + '"}')


# -- rigs ----------------------------------------------------------------------------------------------------
@kind("bad_rig", "hostile", 3)
def _bad_rig(ctx, rng):
    cheap = [c for c in RIG_REFUSALS if c.name not in BLENDER_RIGS and c.name in ctx.corpus]
    which = int(rng.integers(len(cheap) + 2))
    if which == len(cheap):
        return Req("bad_rig", "POST", "/rigs", (415,), "rig_unsupported", files=[("file", ("rig.txt", b"hello"))])
    if which == len(cheap) + 1:
        return Req("bad_rig", "POST", "/rigs", (422,), "rig_invalid", files=[("file", ("empty.glb", b""))])
    case = cheap[which]
    return Req("bad_rig", "POST", "/rigs", (case.status,), case.code, files=_corpus_file(ctx, case.name, "file"))


@kind("bad_rig_blender", "hostile", 0.5)
def _bad_rig_blender(ctx, rng):
    cases = [c for c in RIG_REFUSALS if c.name in BLENDER_RIGS and c.name in ctx.corpus]
    case = cases[rng.integers(len(cases))]
    return Req("bad_rig_blender", "POST", "/rigs", (case.status,), case.code, files=_corpus_file(ctx, case.name, "file"))


# -- the plan and the checks ---------------------------------------------------------------------------------
def plan(n: int, good: int, seed: int) -> list[str]:
    """n kinds in a seeded order: `good` good jobs spread evenly, the rest drawn by weight."""
    rng = np.random.default_rng(seed)
    names = [k for k, (g, w, _) in KINDS.items() if w > 0]
    weights = np.array([KINDS[k][1] for k in names], float)
    kinds = list(rng.choice(names, size=max(n - good, 0), p=weights / weights.sum()))
    for pos in np.linspace(0, n - 1, good + 2)[1:-1].round().astype(int):
        kinds.insert(int(pos), "good_job")
    return [str(k) for k in kinds[:n]]


def build(name: str, ctx: Context, seed: int, index: int) -> Req:
    return KINDS[name][2](ctx, np.random.default_rng([seed, index]))


def check(req: Req, status: int, ctype: str, text: str | None, roots: list[str]) -> tuple[str | None, list[str]]:
    """(the error code in the body, problems). `text` is the body as text (None for a binary body)."""
    problems, code = [], None
    if status >= 500:
        problems.append(f"{status} from the server")
    elif status not in req.expect:
        problems.append(f"status {status}, expected {'/'.join(map(str, req.expect))}")
    if status >= 400:
        try:
            body = json.loads(text or "")
            ok = (isinstance(body, dict) and set(body) == {"error"} and isinstance(body["error"], dict)
                  and set(body["error"]) == {"code", "message"} and isinstance(body["error"]["message"], str))
        except ValueError:
            ok = False
        if not ok or "json" not in ctype:
            problems.append(f"malformed error body ({ctype}): {(text or '')[:200]!r}")
        else:
            code = body["error"]["code"]
            if req.code and code != req.code:
                problems.append(f"code {code!r}, expected {req.code!r}")
            if "\n" in body["error"]["message"]:
                problems.append("a message of several lines")
    elif "json" in ctype:
        try:
            json.loads(text or "")
        except ValueError:
            problems.append(f"malformed JSON body: {(text or '')[:200]!r}")
    elif req.url.endswith(".png") and not ctype.startswith("image/png"):
        problems.append(f"content-type {ctype!r} for a PNG")
    if text is not None:
        try:
            assert_no_leak(text, roots)
        except AssertionError as e:
            problems.append(f"leak: {str(e)[:300]}")
    return code, problems
