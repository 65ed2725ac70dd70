"""`rigfit up` end to end, as a real process: the first key and the URL it prints, GET /health, a kaiju rig
uploaded over HTTP, a 3-frame job followed through its event stream to `done`, the JSON and FBX animations;
then a job during which the trainer is SIGKILLed (found as a child of `rigfit up`): `up` restarts it and the
job still completes with every frame exactly once; finally SIGINT, exit 0 within 30 s, no child left.

One stack for the module (kaiju's registration takes ~20 s); the tests run in file order and share it.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import RIG_FILES, subprocess_env

psutil = pytest.importorskip("psutil")
httpx = pytest.importorskip("httpx")
cv2 = pytest.importorskip("cv2")

RIGFIT = Path(sys.executable).parent / "rigfit"
KAIJU = RIG_FILES["kaiju"]
OPTIONS = {"budget": {"renders": 40}}
START_S = 240
JOB_S = 240
LEASE_S = 5

pytestmark = pytest.mark.timeout(900)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    def __init__(self, tmp: Path, data: Path | None = None, run: str = "up"):
        self.tmp, self.port, self.data = tmp, _free_port(), data or tmp / "data"
        self.out, self.err = tmp / f"{run}.stdout", tmp / f"{run}.stderr"
        env = {k: v for k, v in subprocess_env().items() if not k.startswith("RIGFIT_")}
        env["HOME"] = str(tmp / "home")  # the render workers' rig cache lands here, not in the real ~
        self.proc = subprocess.Popen(
            [str(RIGFIT), "up", "--port", str(self.port), "--workers", "1", "--data", str(self.data),
             "--lease-s", str(LEASE_S)],
            stdout=open(self.out, "wb"), stderr=open(self.err, "wb"), stdin=subprocess.DEVNULL, env=env)
        self.key = self.url = None
        self.children: dict[int, psutil.Process] = {}

    def log(self) -> str:
        out = self.out.read_text(errors="replace") if self.out.exists() else ""
        err = self.err.read_text(errors="replace") if self.err.exists() else ""
        return f"--- up stdout ---\n{out[-3000:]}\n--- up stderr ---\n{err[-12000:]}"

    def wait_up(self) -> None:
        deadline = time.monotonic() + START_S
        while time.monotonic() < deadline:
            text = self.out.read_text(errors="replace")
            url = re.search(r"(http://\S+/api/v1)\b", text)
            if url:
                key = re.search(r"\brk_[A-Za-z0-9_-]+", text)
                self.key, self.url = (key.group(0) if key else None), url.group(1)
                return
            if self.proc.poll() is not None:
                pytest.fail(f"rigfit up exited with {self.proc.returncode} before printing its URL\n{self.log()}")
            time.sleep(0.5)
        pytest.fail(f"rigfit up printed no URL in {START_S} s\n{self.log()}")

    def remember_children(self) -> None:
        for p in psutil.Process(self.proc.pid).children(recursive=True):
            self.children[p.pid] = p

    def verbs(self) -> dict[str, list[psutil.Process]]:
        """`up`'s direct children by verb (their command line is [python,] .../rigfit VERB ...)."""
        out: dict[str, list[psutil.Process]] = {}
        for p in psutil.Process(self.proc.pid).children():
            try:
                cmd = p.cmdline()
            except psutil.Error:
                continue
            i = next((i for i, a in enumerate(cmd) if a.endswith("rigfit") or a == "rigfit_api.cli"), None)
            if i is not None and i + 1 < len(cmd):
                out.setdefault(cmd[i + 1], []).append(p)
        return out

    def child(self, verb: str) -> psutil.Process:
        found = self.verbs().get(verb)
        assert found and len(found) == 1, f"`rigfit {verb}` children of rigfit up: {found}\n{self.log()}"
        return found[0]

    def kill(self) -> None:
        """Last resort cleanup (a failed test): SIGINT, then SIGKILL everything."""
        if self.proc.poll() is None:
            self.remember_children()
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(40)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        for p in self.children.values():
            try:
                p.kill()
            except psutil.Error:
                pass


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("up"))
    try:
        s.wait_up()
        yield s
    finally:
        s.kill()


@pytest.fixture(scope="module")
def client(stack):
    assert stack.key, f"rigfit up printed no first key on a new data dir\n{stack.log()}"
    with httpx.Client(base_url=stack.url, headers={"X-API-Key": stack.key}, timeout=120) as c:
        yield c


@pytest.fixture(scope="module")
def rig(stack, client):
    with open(KAIJU, "rb") as f:
        r = client.post("/rigs", files={"file": (KAIJU.name, f, "application/octet-stream")})
    assert r.status_code == 201, f"{r.status_code} {r.text}\n{stack.log()}"
    body = r.json()
    assert body["id"] and body["registration"]["format"] == "rigfit.registration/1"
    return body


def frames(client, rig, n: int) -> list[tuple]:
    """The rig's neutral render, and copies shifted by a few pixels (the same aspect ratio, so accepted)."""
    r = client.get(f"/rigs/{rig['id']}/neutral.png")
    assert r.status_code == 200 and r.headers["content-type"].startswith("image/png"), r.text[:300]
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.ndim == 3
    out = []
    for i in range(n):
        shifted = np.roll(img, shift=(i % 2 * 2, i // 2 * 2), axis=(0, 1)) if i else img
        ok, png = cv2.imencode(".png", shifted)
        assert ok
        out.append(("frames", (f"f{i}.png", png.tobytes(), "image/png")))
    return out


def post_job(client, rig, n: int) -> str:
    r = client.post("/jobs", data={"rig_id": rig["id"], "options": json.dumps(OPTIONS)}, files=frames(client, rig, n))
    assert r.status_code == 202, f"{r.status_code} {r.text}"
    assert r.json()["state"] == "queued"
    return r.json()["id"]


def events(client, job_id: str, timeout_s: float = JOB_S) -> list[tuple[str, dict]]:
    """Follow GET /jobs/{id}/events until `done`; returns [(event, data)]."""
    got: list[tuple[str, dict]] = []
    deadline = time.monotonic() + timeout_s
    with client.stream("GET", f"/jobs/{job_id}/events", timeout=httpx.Timeout(30, read=timeout_s)) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream"), r.read()[:300]
        name, data = "message", []
        for line in r.iter_lines():
            if time.monotonic() > deadline:
                pytest.fail(f"no done event in {timeout_s} s: {got}")
            if line.startswith(":"):
                continue
            if line == "":
                if data:
                    got.append((name, json.loads("\n".join(data))))
                    if name == "done":
                        return got
                name, data = "message", []
            elif line.startswith("event:"):
                name = line[6:].strip()
            elif line.startswith("data:"):
                data.append(line[5:].strip())
    pytest.fail(f"the event stream ended without done: {got}")


def check_animation(client, job_id: str, n: int) -> dict:
    r = client.get(f"/jobs/{job_id}/animation", params={"format": "json"})
    assert r.status_code == 200, r.text[:500]
    anim = r.json()
    assert anim["format"] == "rigfit.animation/1"
    assert [f["frame"] for f in anim["frames"]] == list(range(n)), [f.get("frame") for f in anim["frames"]]
    assert len({f["source"] for f in anim["frames"]}) == n
    for f in anim["frames"]:
        assert f["bones"], f
        for ch in f["bones"].values():
            assert len(ch["rotation_quaternion"]) == 4
    return anim


# -- the tests, in order ---------------------------------------------------------------------------------
def test_prints_first_key_and_url(stack):
    assert stack.url == f"http://127.0.0.1:{stack.port}/api/v1"
    text = stack.out.read_text()
    assert re.findall(r"\brk_[A-Za-z0-9_-]+", text) == [stack.key], text  # printed once
    listed = subprocess.run([str(RIGFIT), "keys", "list", "--data", str(stack.data)], capture_output=True,
                            text=True, env=subprocess_env(), timeout=60)
    assert listed.returncode == 0 and "default" in listed.stdout and stack.key not in listed.stdout, listed


def test_health_counts_the_render_worker(stack):
    deadline = time.monotonic() + 90
    while True:
        r = httpx.get(f"http://127.0.0.1:{stack.port}/health", timeout=10)
        assert r.status_code == 200 and r.json()["status"] == "ok", r.text
        if r.json()["workers"] == 1:
            break
        assert time.monotonic() < deadline, f"workers still {r.json()['workers']}\n{stack.log()}"
        time.sleep(0.5)
    assert httpx.get(f"{stack.url}/jobs", timeout=10).status_code == 401  # everything else needs the key


def test_job_completes_with_json_and_fbx(stack, client, rig):
    job_id = post_job(client, rig, 3)
    got = events(client, job_id)
    assert got[-1][1]["state"] == "completed", (got, stack.log())
    assert sorted(d["n"] for e, d in got if e == "frame") == [0, 1, 2], got
    job = client.get(f"/jobs/{job_id}").json()
    assert job["state"] == "completed" and job["frames_done"] == job["frames_total"] == 3, job
    check_animation(client, job_id, 3)
    r = client.get(f"/jobs/{job_id}/animation", params={"format": "fbx"})
    assert r.status_code == 200, r.text[:500]
    assert len(r.content) > 1000 and r.content.startswith(b"Kaydara FBX Binary"), r.content[:40]


def test_the_cli_fits_the_same_frames_to_the_same_poses(stack, client, rig, tmp_path):
    """One frame path: `rigfit fit` on the job's registration and frames gives the job's poses (warm starts
    included: frames 1 and 2 start from the frame before)."""
    from posed_frames import posed_frames  # here: posed_frames imports this module

    folder = tmp_path / "frames"
    folder.mkdir()
    paths = [Path(p) for p in posed_frames(stack, rig, folder)]  # neutral, the jaw opened, neutral
    r = client.post("/jobs", data={"rig_id": rig["id"], "options": json.dumps(OPTIONS)},
                    files=[("frames", (p.name, p.read_bytes(), "image/png")) for p in paths])
    assert r.status_code == 202, f"{r.status_code} {r.text}"
    job_id = r.json()["id"]
    assert events(client, job_id)[-1][1]["state"] == "completed"
    served = check_animation(client, job_id, 3)
    out = tmp_path / "cli.json"
    proc = subprocess.run([str(RIGFIT), "fit", str(stack.data / "rigs" / rig["id"] / "reg"), str(folder),
                           "--out", str(out), "--options", json.dumps(OPTIONS), "--workers", "1"],
                          capture_output=True, text=True, timeout=JOB_S, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-2000:]
    cli = json.loads(out.read_text())
    f0, f1 = served["frames"][0]["bones"], served["frames"][1]["bones"]
    assert any(not np.allclose(ch[k], f1[b][k], atol=1e-4) for b, ch in f0.items() for k in ch), \
        "the opened jaw was fitted like the neutral frame: the comparison below would prove nothing"
    for a, b in zip(served["frames"], cli["frames"], strict=True):
        assert a["bones"].keys() == b["bones"].keys() and a["shape_keys"].keys() == b["shape_keys"].keys()
        for bone, ch in a["bones"].items():
            for key, v in ch.items():
                assert np.allclose(v, b["bones"][bone][key], atol=1e-4), (a["source"], bone, key, v, b["bones"][bone][key])
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-3, abs=1e-6)


def test_killed_trainer_is_restarted_and_the_job_completes(stack, client, rig):
    job_id = post_job(client, rig, 3)
    old = stack.child("trainer")
    deadline = time.monotonic() + 120
    while client.get(f"/jobs/{job_id}").json()["state"] == "queued":  # a frame is being fitted
        assert time.monotonic() < deadline, stack.log()
        time.sleep(0.1)
    job = client.get(f"/jobs/{job_id}").json()
    assert job["frames_done"] < 3, "the job ended before the trainer could be killed: make it longer"
    old.kill()  # SIGKILL: no chance to release its frame (the lease expires instead)
    old.wait(10)
    got = events(client, job_id)
    assert got[-1][1]["state"] == "completed", (got, stack.log())
    job = client.get(f"/jobs/{job_id}").json()
    assert job["state"] == "completed", job
    assert job["frames_done"] == job["frames_total"] == 3 and job.get("frames_failed", 0) == 0, job
    check_animation(client, job_id, 3)  # every frame exactly once
    new = stack.child("trainer")
    assert new.pid != old.pid
    assert re.search(r"trainer \(pid \d+\) exited with signal SIGKILL: restarting", stack.err.read_text()), stack.log()


def test_sigint_stops_everything_with_exit_0(stack):
    stack.remember_children()
    kinds = {verb: len(ps) for verb, ps in stack.verbs().items()}
    assert kinds == {"api": 1, "broker": 1, "renderer": 1, "trainer": 1}, kinds
    started = time.monotonic()
    stack.proc.send_signal(signal.SIGINT)
    try:
        rc = stack.proc.wait(30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"rigfit up did not stop within 30 s of SIGINT\n{stack.log()}")
    assert rc == 0, stack.log()
    gone, alive = psutil.wait_procs(list(stack.children.values()), timeout=5)
    assert not alive, f"children left: {[p.pid for p in alive]}\n{stack.log()}"
    err = stack.err.read_text(errors="replace")
    assert "Traceback" not in err, stack.log()
    print(f"rigfit up stopped in {time.monotonic() - started:.1f} s")


def test_a_crashed_stack_restarted_on_its_data_resumes_the_job(tmp_path_factory):
    """Power loss mid-job: `up` and every child SIGKILLed (nothing requeued cleanly). A new `up` on the same
    data dir prints no new key, the old key still works, and the job completes: frames fitted before the
    crash are kept as they were, the frame in flight is fitted again once its lease runs out, each once."""
    tmp = tmp_path_factory.mktemp("crash")
    first = Stack(tmp, run="first")
    try:
        first.wait_up()
        with httpx.Client(base_url=first.url, headers={"X-API-Key": first.key}, timeout=120) as c:
            with open(KAIJU, "rb") as f:
                rig_body = c.post("/rigs", files={"file": (KAIJU.name, f, "application/octet-stream")}).json()
            job_id = post_job(c, rig_body, 4)
            deadline = time.monotonic() + 180
            while (job := c.get(f"/jobs/{job_id}").json())["frames_done"] < 1:
                assert time.monotonic() < deadline, first.log()
                time.sleep(0.1)
            assert job["frames_done"] < 4, "the job ended before the crash: make it longer"
            before = {f["frame"]: f for f in c.get(f"/jobs/{job_id}/animation").json()["frames"]}
        first.remember_children()
        for p in [psutil.Process(first.proc.pid), *first.children.values()]:
            try:
                p.kill()
            except psutil.Error:
                pass
        first.proc.wait(10)
        psutil.wait_procs(list(first.children.values()), timeout=10)
    finally:
        first.kill()
    second = Stack(tmp, data=first.data, run="second")
    try:
        second.wait_up()
        assert second.key is None, "a new key was printed for a data dir that has one"
        with httpx.Client(base_url=second.url, headers={"X-API-Key": first.key}, timeout=120) as c:
            got = events(c, job_id)
            assert got[-1][1]["state"] == "completed", (got, second.log())
            job = c.get(f"/jobs/{job_id}").json()
            assert job["frames_done"] == job["frames_total"] == 4 and job.get("frames_failed", 0) == 0, job
            after = {f["frame"]: f for f in check_animation(c, job_id, 4)["frames"]}
        for n, f in before.items():  # written once: the frames fitted before the crash are untouched
            assert after[n] == f, (n, f, after[n])
    finally:
        second.kill()
