"""docker-compose.yml and the Dockerfile, without a Docker engine.

Static checks: the five services, no default for anything secret (`${VAR:?}`: compose refuses to start
without it), health checks (api on /health through a python urllib one-liner, postgres pg_isready), CURVE on
every broker connection, a scalable renderer, one data volume shared by api and trainer.

Then each service's own `command` runs with its own `environment` as a local process (service hostnames ->
127.0.0.1, the compose ports -> free local ports, the mounted paths -> temp folders, PostgreSQL -> a fresh
database on the `postgres_url` server, CURVE keys from `rigfit curve keygen`), the api's own health check
command is run until it passes, and a 2-frame job goes through them over HTTP to completion. Finally every
process gets SIGTERM (what `docker compose stop` sends) and must exit 0.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import REPO, RIG_FILES, subprocess_env

COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"
RIGFIT = Path(sys.executable).parent / "rigfit"
KAIJU = RIG_FILES["kaiju"]
SERVICES = {"api", "trainer", "broker", "renderer", "postgres"}
RIGFIT_SERVICES = ("broker", "renderer", "trainer", "api")  # start order
SECRET = re.compile(r"PASSWORD|SECRET|TOKEN|CURVE|KEY", re.I)
VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}")
BROKER_PORT, API_PORT = 5555, 8000


class Missing(Exception):
    pass


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's variable substitution: ${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?err}, ${VAR?err}, $$."""
    def one(m: re.Match) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3)
        val = env.get(name)
        if op in (":?", "?") and (val is None or (op == ":?" and val == "")):
            raise Missing(f"{name}: {arg}")
        if op in (":-", "-") and (val is None or (op == ":-" and val == "")):
            return arg
        return val or ""

    return VAR.sub(one, text.replace("$$", "\0")).replace("\0", "$")


@pytest.fixture(scope="module")
def compose() -> dict:
    doc = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict), "docker-compose.yml has no services"
    return doc


def env_of(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: "" if v is None else str(v) for k, v in env.items()}


def test_services_and_images(compose):
    services = compose["services"]
    assert SERVICES <= set(services), sorted(services)
    assert str(services["postgres"]["image"]).startswith("postgres:15")
    for name in RIGFIT_SERVICES:
        s = services[name]
        assert s.get("build") in (".", {"context": "."}) or s.get("image"), name
        assert s["command"][0] == "rigfit" and s["command"][1] == name, s["command"]


def test_no_default_secrets(compose):
    text = COMPOSE.read_text()
    for m in VAR.finditer(text):
        if SECRET.search(m.group(1)):
            assert m.group(2) in (":?", "?"), f"{m.group(0)}: a secret must be required (${{VAR:?msg}})"
    for name, s in compose["services"].items():
        for key, value in env_of(s).items():
            if SECRET.search(key) and key != "RIGFIT_CURVE_DIR":
                assert VAR.fullmatch(value) and VAR.fullmatch(value).group(2) in (":?", "?"), \
                    f"{name}: {key} must come from a required variable, not {value!r}"
            if key == "RIGFIT_DATABASE":
                assert "${POSTGRES_PASSWORD:?" in value, f"{name}: {value}"
                user_pw = value.split("//", 1)[1].rsplit("@", 1)[0]
                assert VAR.search(user_pw), f"{name}: RIGFIT_DATABASE holds a literal password"
    # without the variables compose refuses to start (interpolation fails), naming what to set
    with pytest.raises(Missing, match="POSTGRES_PASSWORD"):
        interpolate(text, {"RIGFIT_CURVE_DIR": "/k"})
    with pytest.raises(Missing, match="RIGFIT_CURVE_DIR"):
        interpolate(text, {"POSTGRES_PASSWORD": "pw"})
    assert yaml.safe_load(interpolate(text, {"POSTGRES_PASSWORD": "pw", "RIGFIT_CURVE_DIR": "/k"}))


def test_health_checks_and_dependencies(compose):
    services = compose["services"]
    api = services["api"]["healthcheck"]["test"]
    assert api[0] == "CMD" and api[1] == "python" and api[2] == "-c" and "urllib" in api[3], api
    assert f":{API_PORT}/health" in api[3], api
    pg = services["postgres"]["healthcheck"]["test"]
    assert "pg_isready" in " ".join(pg), pg
    for name in ("api", "trainer"):
        dep = services[name]["depends_on"]
        assert dep["postgres"]["condition"] == "service_healthy", (name, dep)


def test_curve_everywhere_and_renderer_scales(compose):
    services = compose["services"]
    broker = services["broker"]
    bind = " ".join(broker["command"]) + " " + env_of(broker).get("RIGFIT_BIND", "")
    assert f"tcp://0.0.0.0:{BROKER_PORT}" in bind, bind
    for name in RIGFIT_SERVICES:
        s = services[name]
        curve = env_of(s).get("RIGFIT_CURVE_DIR") or (s["command"][s["command"].index("--curve-dir") + 1]
                                                        if "--curve-dir" in s["command"] else None)
        assert curve, f"{name} talks to the broker without CURVE keys"
        mounts = [str(v) for v in s.get("volumes", [])]
        assert any(v.split(":")[-2 if v.endswith(":ro") else -1] == curve and "RIGFIT_CURVE_DIR:?" in v
                   for v in mounts), (name, mounts)
    renderer = services["renderer"]
    assert "container_name" not in renderer and "ports" not in renderer, "renderer must scale (--scale renderer=8)"


def test_data_volume_shared_by_api_and_trainer(compose):
    services = compose["services"]
    mounts = {}
    for name in ("api", "trainer"):
        data = env_of(services[name])["RIGFIT_DATA"]
        vols = [str(v) for v in services[name]["volumes"] if str(v).split(":")[1] == data]
        assert len(vols) == 1, (name, services[name]["volumes"])
        mounts[name] = vols[0].split(":")[0]
    assert mounts["api"] == mounts["trainer"] and mounts["api"] in compose["volumes"], mounts


def test_dockerfile():
    text = DOCKERFILE.read_text()
    assert re.search(r"^FROM python:3\.11-slim-bookworm\b", text, re.M), "base image"
    for lib in ("libegl1", "libgl1", "libxi6", "libxkbcommon0", "libxxf86vm1", "libxfixes3", "libxrender1",
                "libsm6", "libx11-6"):
        assert lib in text, lib
    assert "-c constraints.txt" in text or "scripts/install.sh" in text
    users = re.findall(r"^USER\s+(\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0"), "the image must run as a non-root user"


# -- the services as local processes ---------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def compose_database(postgres_url):
    """A fresh database on the test server, dropped afterwards."""
    import psycopg
    from sqlalchemy.engine import make_url

    name = f"rigfit_compose_{uuid.uuid4().hex[:10]}"
    admin = make_url(postgres_url).set(drivername="postgresql", database="postgres").render_as_string(
        hide_password=False)
    with psycopg.connect(admin, autocommit=True, connect_timeout=10) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield make_url(postgres_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(admin, autocommit=True, connect_timeout=10) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


class Local:
    """Compose's services as local processes (see the module docstring)."""

    def __init__(self, compose: dict, tmp: Path, database: str):
        self.tmp, self.database = tmp, database
        self.keys = tmp / "keys"
        subprocess.run([str(RIGFIT), "curve", "keygen", "--out", str(self.keys)], check=True, capture_output=True,
                       env=subprocess_env(), timeout=60)
        self.ports = {BROKER_PORT: _free_port(), API_PORT: _free_port()}
        self.env_vars = {"POSTGRES_PASSWORD": "pw-" + uuid.uuid4().hex, "RIGFIT_CURVE_DIR": str(self.keys)}
        self.doc = yaml.safe_load(interpolate(COMPOSE.read_text(), self.env_vars))
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def _paths(self, service: dict) -> dict[str, str]:
        """Container path -> local path, from the service's volumes."""
        out = {}
        for v in service.get("volumes", []):
            src, dst = str(v).split(":")[:2]
            if not src.startswith(("/", ".")):  # a named volume
                src = str(self.tmp / "volumes" / src)
            Path(src).mkdir(parents=True, exist_ok=True)
            out[dst] = src
        return out

    def localize(self, value: str, paths: dict[str, str]) -> str:
        for host in ("broker", "postgres", "api"):  # a service's name as a host (host:port)
            value = re.sub(rf"(//|^){re.escape(host)}(?=:\d)", r"\g<1>127.0.0.1", value)
        value = re.sub(r"(//|^)0\.0\.0\.0(?=:\d|$)", r"\g<1>127.0.0.1", value)  # all interfaces: loopback here
        for container, local in self.ports.items():
            value = re.sub(rf"(?<=:){container}\b", str(local), value)
            if value == str(container):
                value = str(local)
        for dst, src in paths.items():
            if value == dst or value.startswith(dst + "/"):
                value = src + value[len(dst):]
        return value

    def service_env(self, name: str) -> dict[str, str]:
        s = self.doc["services"][name]
        paths = self._paths(s)
        env = {k: v for k, v in subprocess_env().items() if not k.startswith("RIGFIT_")}
        env.update(HOME=str(self.tmp / "home" / name), PYTHONUNBUFFERED="1")
        for key, value in env_of(s).items():
            if key == "RIGFIT_DATABASE":
                want = f"postgresql://rigfit:{self.env_vars['POSTGRES_PASSWORD']}@postgres:5432/rigfit"
                assert value == want, value
                env[key] = self.database  # the real server of this test run
            else:
                env[key] = self.localize(value, paths)
        return env

    def command(self, name: str) -> list[str]:
        s = self.doc["services"][name]
        paths = self._paths(s)
        cmd = [self.localize(str(a), paths) for a in s["command"]]
        assert cmd[0] == "rigfit"
        return [str(RIGFIT), *cmd[1:]]

    def start(self, name: str) -> None:
        self.logs[name] = self.tmp / f"{name}.log"
        self.procs[name] = subprocess.Popen(self.command(name), env=self.service_env(name),
                                            stdout=open(self.logs[name], "wb"), stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL)

    def healthy(self) -> bool:
        test = self.doc["services"]["api"]["healthcheck"]["test"]
        assert test[0] == "CMD" and test[1] == "python"
        cmd = [sys.executable, *test[2:-1], test[-1].replace(f":{API_PORT}/", f":{self.ports[API_PORT]}/")]
        return subprocess.run(cmd, capture_output=True, timeout=30).returncode == 0

    def log(self) -> str:
        return "\n".join(f"--- {n} ---\n{p.read_text(errors='replace')[-4000:]}" for n, p in self.logs.items())

    def check_alive(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                pytest.fail(f"{name} exited with {p.returncode}\n{self.log()}")

    def stop(self) -> dict[str, int]:
        codes = {}
        for name in reversed(list(self.procs)):
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                codes[name] = p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait(10)
        return codes


@pytest.mark.timeout(600)
def test_services_run_a_job_as_configured(compose, tmp_path, compose_database):
    import cv2
    import httpx

    local = Local(compose, tmp_path, compose_database)
    try:
        for name in RIGFIT_SERVICES:
            local.start(name)
        deadline = time.monotonic() + 180
        while not local.healthy():
            local.check_alive()
            assert time.monotonic() < deadline, f"the api's health check never passed\n{local.log()}"
            time.sleep(1)

        # the first key, as the compose file's comment says (`docker compose exec api rigfit keys create ...`)
        made = subprocess.run([str(RIGFIT), "keys", "create", "compose-test"], env=local.service_env("api"),
                              capture_output=True, text=True, timeout=60)
        assert made.returncode == 0, made.stderr
        key = made.stdout.strip()
        base = f"http://127.0.0.1:{local.ports[API_PORT]}"
        with httpx.Client(base_url=base + "/api/v1", headers={"X-API-Key": key}, timeout=120) as client:
            deadline = time.monotonic() + 90
            while httpx.get(base + "/health", timeout=10).json()["workers"] < 1:  # renderer -> broker, CURVE
                local.check_alive()
                assert time.monotonic() < deadline, f"no render worker reached the broker\n{local.log()}"
                time.sleep(0.5)
            with open(KAIJU, "rb") as f:
                r = client.post("/rigs", files={"file": (KAIJU.name, f, "application/octet-stream")})
            assert r.status_code == 201, f"{r.status_code} {r.text}\n{local.log()}"
            rig = r.json()
            png = client.get(f"/rigs/{rig['id']}/neutral.png").content
            img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
            shifted = cv2.imencode(".png", np.roll(img, 2, axis=1))[1].tobytes()
            r = client.post("/jobs", data={"rig_id": rig["id"], "options": json.dumps({"budget": {"renders": 40}})},
                            files=[("frames", ("a.png", png, "image/png")),
                                   ("frames", ("b.png", shifted, "image/png"))])
            assert r.status_code == 202, r.text
            job_id = r.json()["id"]
            deadline = time.monotonic() + 240
            while (job := client.get(f"/jobs/{job_id}").json())["state"] in ("queued", "running"):
                local.check_alive()
                assert time.monotonic() < deadline, f"job still {job}\n{local.log()}"
                time.sleep(0.5)
            assert job["state"] == "completed" and job["frames_done"] == job["frames_total"] == 2, \
                f"{job}\n{local.log()}"
            anim = client.get(f"/jobs/{job_id}/animation", params={"format": "json"}).json()
            assert [f["frame"] for f in anim["frames"]] == [0, 1] and all(f["bones"] for f in anim["frames"])
        # the job went through PostgreSQL, and rigs/frames through the shared data volume
        assert (local.tmp / "volumes" / "rigfit-data" / "jobs" / job_id).is_dir()
        assert not any(local.tmp.glob("volumes/rigfit-data/rigfit.db"))
    finally:
        codes = local.stop()
    assert codes == {name: 0 for name in RIGFIT_SERVICES}, f"{codes}\n{local.log()}"
