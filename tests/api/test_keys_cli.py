"""`rigfit keys create NAME | list | revoke NAME` through the installed `rigfit` executable, on a fresh data
directory (its SQLite store): the key is printed once (stdout holds the key alone), listings never show it,
revoked keys are listed as revoked, and mistakes are one-line errors with exit 1."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO, subprocess_env

RIGFIT = Path(sys.executable).parent / "rigfit"
PREFIX = "rigfit: error: "
TOKEN = re.compile(r"rk_[A-Za-z0-9_-]{40,}")


def rigfit(*args, cwd: Path | None = None, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in subprocess_env().items() if not k.startswith("RIGFIT_")}
    base.update(env)
    return subprocess.run([str(RIGFIT), *map(str, args)], cwd=cwd or REPO, env=base, capture_output=True,
                          text=True, timeout=120)


def ctx(proc) -> str:
    return f"{proc.args}\n--- stdout ---\n{proc.stdout[-2000:]}\n--- stderr ---\n{proc.stderr[-2000:]}"


def one_line_error(proc, *needles: str) -> str:
    assert proc.returncode == 1, ctx(proc)
    assert "Traceback" not in proc.stdout + proc.stderr, ctx(proc)
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(PREFIX), ctx(proc)
    for needle in needles:
        assert needle.lower() in lines[0].lower(), f"{needle!r} not in {lines[0]!r}"
    return lines[0]


def table(stdout: str) -> dict[str, list[str]]:
    lines = stdout.splitlines()
    assert lines and lines[0].split() == ["NAME", "PREFIX", "CREATED", "REVOKED"], stdout
    rows = {}
    for line in lines[1:]:
        cells = re.split(r"\s{2,}", line.strip())
        rows[cells[0]] = cells
    return rows


def test_create_list_revoke(tmp_path):
    data = tmp_path / "data"
    made = rigfit("keys", "create", "alice", "--data", data)
    assert made.returncode == 0, ctx(made)
    token = made.stdout.strip()
    assert TOKEN.fullmatch(token), ctx(made)  # stdout is the key alone: KEY=$(rigfit keys create ...)
    assert (data / "rigfit.db").is_file()
    assert token not in made.stderr

    bob = rigfit("keys", "create", "bob", "--data", data)
    assert bob.returncode == 0 and TOKEN.fullmatch(bob.stdout.strip()) and bob.stdout.strip() != token, ctx(bob)

    listed = rigfit("keys", "list", "--data", data)
    assert listed.returncode == 0, ctx(listed)
    assert token not in listed.stdout and bob.stdout.strip() not in listed.stdout  # shown once only
    rows = table(listed.stdout)
    assert set(rows) == {"alice", "bob"}
    assert rows["alice"][1] == token[:8] and rows["alice"][3] == "-"
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\dZ", rows["alice"][2]), rows["alice"]

    revoked = rigfit("keys", "revoke", "bob", "--data", data)
    assert revoked.returncode == 0, ctx(revoked)
    rows = table(rigfit("keys", "list", "--data", data).stdout)
    assert rows["alice"][3] == "-"
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\dZ", rows["bob"][3]), rows["bob"]  # listed as revoked

    again = rigfit("keys", "revoke", "bob", "--data", data)  # idempotent
    assert again.returncode == 0, ctx(again)


def test_data_from_environment(tmp_path):
    data = tmp_path / "envdata"
    made = rigfit("keys", "create", "ci", RIGFIT_DATA=str(data))
    assert made.returncode == 0 and TOKEN.fullmatch(made.stdout.strip()), ctx(made)
    assert "ci" in table(rigfit("keys", "list", "--data", data).stdout)
    # a flag wins over the variable
    other = tmp_path / "other"
    assert rigfit("keys", "create", "x", "--data", other, RIGFIT_DATA=str(data)).returncode == 0
    assert set(table(rigfit("keys", "list", RIGFIT_DATA=str(data)).stdout)) == {"ci"}


def test_errors_are_one_line(tmp_path):
    data = tmp_path / "data"
    assert rigfit("keys", "create", "alice", "--data", data).returncode == 0
    one_line_error(rigfit("keys", "create", "alice", "--data", data), "alice", "exists")
    one_line_error(rigfit("keys", "revoke", "nobody", "--data", data), "nobody")
    one_line_error(rigfit("keys", "create", "bad name", "--data", data), "name")
    one_line_error(rigfit("keys", "create", "--data", data), "NAME")
    one_line_error(rigfit("keys", "list", "--data", tmp_path / "typo"), "typo")
    assert not (tmp_path / "typo").exists()  # list/revoke never make a new empty store
    one_line_error(rigfit("keys", "revoke", "alice", "--data", tmp_path / "typo2"), "typo2")


def test_database_errors_do_not_echo_the_password(tmp_path):
    line = one_line_error(rigfit("keys", "list", "--database", "mysql://u:s3cr3t@h/db", "--data", tmp_path))
    assert "s3cr3t" not in line
    line = one_line_error(rigfit("keys", "list", "--database", "postgresql://u:s3cr3t@127.0.0.1:1/db"),
                          "127.0.0.1")
    assert "s3cr3t" not in line


def test_usage_errors(tmp_path):
    proc = rigfit("keys", "frobnicate", cwd=tmp_path)
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, ctx(proc)
    assert proc.stderr.startswith(PREFIX) and "frobnicate" in proc.stderr


@pytest.mark.parametrize("verb", ["keys", "up", "api", "trainer"])
def test_help(verb):
    proc = rigfit(verb, "--help")
    assert proc.returncode == 0 and "usage: rigfit " + verb in proc.stdout, ctx(proc)
