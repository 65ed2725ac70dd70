"""Helpers shared by the CLI bad-input tests: run `rigfit` in an isolated case folder and check that
every refusal is one clean line (see test_bad_input.py's docstring for the case-folder layout)."""

from __future__ import annotations

import json
import os
import stat
import struct
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import pytest

from conftest import FIXTURES, REPO, run_python, subprocess_env  # noqa: F401

RIGFIT = Path(sys.executable).parent / "rigfit"
KAIJU = REPO / "rigs" / "kaiju" / "kaiju-base.glb"
TIMEOUT_S = 180
PREFIX = "rigfit: error: "



# -- helpers --------------------------------------------------------------------------------------
def _env(tmpdir: Path | None = None, **extra: str) -> dict:
    env = {k: v for k, v in subprocess_env().items() if not k.startswith("RIGFIT_")}
    if tmpdir is not None:
        env["TMPDIR"] = str(tmpdir)
    env.update(extra)
    return env


def rigfit(*args, cwd: Path | None = None, tmpdir: Path | None = None, timeout: float = TIMEOUT_S,
           **env) -> subprocess.CompletedProcess:
    cmd = [str(RIGFIT), *map(str, args)]
    try:
        return subprocess.run(cmd, cwd=cwd or REPO, env=_env(tmpdir, **env), capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"timed out after {timeout} s: {cmd}")


def assert_clean_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """Non-zero exit, exactly one non-empty stderr line `rigfit: error: ...` naming every needle."""
    ctx = f"{proc.args}\n--- stdout ---\n{proc.stdout[-2000:]}\n--- stderr ---\n{proc.stderr[-3000:]}"
    assert proc.returncode != 0, f"expected a failure: {ctx}"
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, ctx
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, f"expected exactly one stderr line, got {len(lines)}: {ctx}"
    line = lines[0]
    assert line.startswith(PREFIX) and line[len(PREFIX):].strip(), ctx
    for needle in needles:
        assert needle.lower() in line.lower(), f"{needle!r} not named in {line!r}"
    return line


def assert_ok(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    ctx = f"{proc.args}\n--- stdout ---\n{proc.stdout[-2000:]}\n--- stderr ---\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0, ctx
    assert "Traceback" not in proc.stderr, ctx
    return proc


def snapshot(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): (p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*")}


class Case:
    """One isolated run folder (see the module docstring)."""

    def __init__(self, root: Path):
        self.root = root
        self.inp, self.out, self.tmp, self.cwd = (root / n for n in ("in", "out", "tmp", "cwd"))
        for d in (self.inp, self.tmp, self.cwd):
            d.mkdir(parents=True, exist_ok=True)

    def add(self, src: Path | None = None, name: str | None = None, data: bytes | None = None) -> Path:
        dst = self.inp / (name or src.name)
        dst.write_bytes(src.read_bytes() if data is None else data)
        return dst

    def run(self, *args) -> subprocess.CompletedProcess:
        before = snapshot(self.root)
        proc = rigfit(*args, cwd=self.cwd, tmpdir=self.tmp)
        after = snapshot(self.root)
        changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k)
                         and not (k == "out" or k.startswith("out/")))
        # the case folder itself and `in` may change mtime only if something was created in them,
        # which then shows up as a changed child anyway; directories' own mtimes are not compared
        changed = [k for k in changed if not (k in before and k in after and before[k][0] and after[k][0])]
        assert not changed, f"written outside --out: {changed}\n{proc.stderr[-2000:]}"
        assert not any(self.tmp.iterdir()), f"left behind in TMPDIR: {sorted(self.tmp.rglob('*'))}"
        assert not any(self.cwd.iterdir()), f"written into the working directory: {sorted(self.cwd.rglob('*'))}"
        return proc


def minimal_png() -> bytes:
    """A valid 8x8 gray PNG."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    rows = b"".join(b"\x00" + bytes(range(0, 256, 32)) for _ in range(8))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 8, 8, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def controls_of(folder: Path) -> list[str]:
    return [c["name"] for c in json.loads((folder / "registration.json").read_text())["facial_controls"]]


@pytest.fixture(scope="module")
def kaiju_reg(tmp_path_factory) -> Path:
    """The kaiju rig registered once for this module (read-only)."""
    out = tmp_path_factory.mktemp("kaiju") / "reg"
    assert_ok(rigfit("register", KAIJU, "--out", out))
    assert (out / "registration.json").is_file() and (out / "scene.blend").is_file()
    return out


def _zip(path: Path, entries: list[tuple[zipfile.ZipInfo | str, bytes]], compression=zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        for info, data in entries:
            zf.writestr(info, data)
    return path
