"""Shared pytest fixtures for rigfit tests.

Fixture .blend files are built by the generator scripts in tests/fixtures/ (run by path, in a
subprocess with the same interpreter, so bpy state never leaks into the test process).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
EXTRA_PYTHONPATH = [REPO / "services" / "renderer", REPO / "proto"]


def subprocess_env() -> dict:
    """os.environ with services/renderer and proto ADDED to PYTHONPATH (not replacing it)."""
    env = dict(os.environ)
    parts = [str(p) for p in EXTRA_PYTHONPATH]
    if env.get("PYTHONPATH"):
        parts.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(parts)
    return env


def run_python(args, timeout: float, cwd=REPO) -> subprocess.CompletedProcess:
    """Run ``sys.executable *args``; fail the test with the output tail if it fails or times out."""
    cmd = [sys.executable, *map(str, args)]
    try:
        proc = subprocess.run(cmd, cwd=cwd, env=subprocess_env(), capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"")[-4000:] if isinstance(e.stdout, bytes) else (e.stdout or "")[-4000:]
        pytest.fail(f"timed out after {timeout} s: {cmd}\n{out}")
    if proc.returncode != 0:
        pytest.fail(f"exit {proc.returncode}: {cmd}\n--- stdout ---\n{proc.stdout[-4000:]}"
                    f"\n--- stderr ---\n{proc.stderr[-4000:]}")
    return proc


@pytest.fixture(scope="session")
def rigify_blend(tmp_path_factory) -> Path:
    """A generated Rigify human rig ("rig", 706 bones) with a bone-heat skinned "Head" mesh.

    Built once per session (about 8-10 s on 2 cores). Treat it as read-only.
    """
    out = tmp_path_factory.mktemp("rigify") / "rigify_rig.blend"
    run_python([FIXTURES / "make_rigify_rig.py", "--out", out], timeout=300)
    assert out.is_file()
    return out


@pytest.fixture
def canary_blend(tmp_path) -> tuple[Path, Path]:
    """(blend_path, marker_path): a small valid rig whose embedded Python (registered text block
    "canary.py" and a scripted driver) appends to marker_path if it ever runs.

    Function-scoped on purpose (a build takes under a second): every test gets a fresh marker path
    that is guaranteed not to exist yet, so one test running the canary cannot fool another.
    """
    out = tmp_path / "canary.blend"
    marker = tmp_path / "canary_marker.txt"
    run_python([FIXTURES / "make_canary_blend.py", "--out", out, "--marker", marker], timeout=120)
    assert out.is_file()
    assert not marker.exists(), "the canary ran while it was being built"
    return out, marker


RIGS_DIR = REPO / "rigs"  # third-party rigs bundled with their licences (rigs/README.md)
RIG_FILES = {
    "kaiju": RIGS_DIR / "kaiju" / "kaiju-base.glb",
    "godette": RIGS_DIR / "godette" / "Godette_vrm_v4.vrm",
    "rocketbox_f01": RIGS_DIR / "rocketbox_f01" / "Female_Adult_01_facial.fbx",
    "sumerian_alien": RIGS_DIR / "sumerian_alien" / "alien.gltf",
    "sumerian_cristine": RIGS_DIR / "sumerian_cristine" / "cristine.gltf",
}


def rigfit_cli() -> Path:
    """The installed `rigfit` command of this interpreter's environment."""
    return Path(sys.executable).parent / "rigfit"


@pytest.fixture(scope="session")
def sample_rig_blend(tmp_path_factory) -> Path:
    """The generated sample rig: the one setup made (var/sample), else built now."""
    made = REPO / "var" / "sample" / "sample_rig.blend"
    if made.is_file():
        return made
    out = tmp_path_factory.mktemp("sample") / "sample_rig.blend"
    run_python(["-m", "rigfit_renderer.sample_rig", "--out", out], timeout=300)
    return out


@pytest.fixture(scope="session")
def registered(request, tmp_path_factory):
    """`registered(name)` -> registration folder of "sample", "kaiju", "godette" or "rigify", made once."""
    files = dict(RIG_FILES)
    done: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in done:
            if name in ("sample", "rigify"):
                files[name] = request.getfixturevalue(f"{name}_blend" if name == "rigify" else "sample_rig_blend")
            out = tmp_path_factory.mktemp(f"reg-{name}")
            proc = subprocess.run([str(rigfit_cli()), "register", str(files[name]), "--out", str(out)],
                                  capture_output=True, text=True, timeout=300, env=subprocess_env())
            if proc.returncode != 0:
                pytest.fail(f"register {name} failed: {proc.stderr[-3000:]}")
            done[name] = out
        return done[name]

    return get


# ==== PostgreSQL and the job store (fixtures `postgres_url`, `store_url`) ================================
# postgres_url (session): a real PostgreSQL server's URL. RIGFIT_TEST_POSTGRES wins (a server you run);
# else a throwaway cluster is initdb'd from the installed binaries (/usr/lib/postgresql/*/bin, or initdb /
# pg_ctl on PATH), run as the `postgres` user when we are root, on a free 127.0.0.1 port with its socket in
# the temp dir, and stopped at the end. Neither available: FAIL under CI (env CI or RIGFIT_REQUIRE_POSTGRES),
# else skip. store_url (function, parametrized "sqlite" / "postgres"): a fresh, empty database per test.

import glob
import shutil
import socket
import tempfile
import time
import uuid


def _pg_bindir() -> Path | None:
    for initdb in sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"),
                         key=lambda p: [int(x) if x.isdigit() else 0 for x in Path(p).parts[-3].split(".")],
                         reverse=True):
        if (Path(initdb).parent / "pg_ctl").is_file():
            return Path(initdb).parent
    for name in ("pg_ctl", "initdb"):
        found = shutil.which(name)
        if found:
            bindir = Path(os.path.realpath(found)).parent
            if (bindir / "initdb").is_file() and (bindir / "pg_ctl").is_file():
                return bindir
    return None


def _pg_missing(reason: str):
    if os.environ.get("CI") or os.environ.get("RIGFIT_REQUIRE_POSTGRES"):
        pytest.fail(f"PostgreSQL is required here (CI / RIGFIT_REQUIRE_POSTGRES) but {reason}")
    pytest.skip(f"no PostgreSQL: {reason} (install postgresql or set RIGFIT_TEST_POSTGRES=postgresql://...)")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pg_admin(url: str, sql: str) -> None:
    """Run one statement with autocommit (CREATE/DROP DATABASE) on the server of `url`."""
    import psycopg
    from sqlalchemy.engine import make_url
    conninfo = make_url(url).set(drivername="postgresql", database="postgres").render_as_string(
        hide_password=False)
    with psycopg.connect(conninfo, autocommit=True, connect_timeout=10) as conn:
        conn.execute(sql)


@pytest.fixture(scope="session")
def postgres_url():
    if os.environ.get("RIGFIT_TEST_POSTGRES"):
        yield os.environ["RIGFIT_TEST_POSTGRES"]
        return
    bindir = _pg_bindir()
    if bindir is None:
        _pg_missing("no initdb/pg_ctl found (/usr/lib/postgresql/*/bin or PATH)")
    prefix: list[str] = []
    if os.geteuid() == 0:  # initdb refuses root: run the cluster as `postgres`
        import pwd
        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            _pg_missing("running as root and there is no `postgres` user to run the server as")
        prefix = ["runuser", "-u", "postgres", "--"]
    # Not under pytest's tmp dir: that is private to root (0700), the server user could not enter it.
    base = Path(tempfile.mkdtemp(prefix="rigfit-pg-"))
    datadir, sockdir, log = base / "data", base / "sock", base / "server.log"
    sockdir.mkdir()
    if prefix:
        os.chmod(base, 0o755)
        for p in (base, sockdir):
            os.chown(p, pw.pw_uid, pw.pw_gid)

    def run(args, timeout=120):
        return subprocess.run(prefix + [str(a) for a in args], capture_output=True, text=True, timeout=timeout)

    proc = run([bindir / "initdb", "-D", datadir, "-U", "postgres", "-A", "trust", "-E", "UTF8",
                "--locale=C", "--no-sync"])
    if proc.returncode != 0:
        shutil.rmtree(base, ignore_errors=True)
        pytest.fail(f"initdb failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    port = None
    for _ in range(3):  # the free port may be taken between probe and start: try another
        port = _free_port()
        opts = (f"-c listen_addresses=127.0.0.1 -p {port} -k {sockdir} -c fsync=off "
                f"-c synchronous_commit=off -c full_page_writes=off -c max_connections=200")
        proc = run([bindir / "pg_ctl", "-D", datadir, "-l", log, "-o", opts, "-w", "-t", "60", "start"])
        if proc.returncode == 0:
            break
    else:
        tail = log.read_text(errors="replace")[-3000:] if log.exists() else ""
        shutil.rmtree(base, ignore_errors=True)
        pytest.fail(f"PostgreSQL did not start:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}\n{tail}")
    url = f"postgresql://postgres@127.0.0.1:{port}/rigfit_test"
    try:
        _pg_admin(url, "CREATE DATABASE rigfit_test")
        yield url
    finally:
        run([bindir / "pg_ctl", "-D", datadir, "-m", "fast", "-w", "-t", "60", "stop"])
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgres"])
def store_url(request, tmp_path):
    """A fresh, empty store database: `sqlite:///TMP/store.db`, or a new uniquely named PostgreSQL database
    (dropped after the test) on the `postgres_url` server."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'store.db'}"
        return
    from sqlalchemy.engine import make_url
    server = request.getfixturevalue("postgres_url")
    name = f"rigfit_t_{uuid.uuid4().hex[:12]}"
    _pg_admin(server, f'CREATE DATABASE "{name}"')
    try:
        yield make_url(server).set(database=name).render_as_string(hide_password=False)
    finally:
        for attempt in range(3):
            try:
                _pg_admin(server, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
                break
            except Exception:  # noqa: BLE001 - best effort: the whole cluster goes at session end
                time.sleep(0.2)
