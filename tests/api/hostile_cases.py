"""The hostile corpus's cases and the checks every answer must pass (used by test_hostile_corpus.py).

A case is one file (or one abuse of a form field) sent both ways: through the real `rigfit` CLI in an isolated
folder (input copy, --out, TMPDIR and cwd of its own) and through the gateway (FastAPI's TestClient).
`refuse` cases must be refused: one `rigfit: error: ` line (CLI) / a 4xx `{"error": {"code", "message"}}`
(HTTP), each naming the `needles`; `accept` cases must go through. Every message (refusal or warning) is
checked for tracebacks and server paths (`assert_no_leak`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
RIGFIT = Path(sys.executable).parent / "rigfit"
PREFIX = "rigfit: error: "
DEEP_HTTP = 100_000   # nesting levels sent over HTTP
DEEP_CLI = 50_000     # through argv (one argument is limited to 128 KiB by the kernel)
DEEP_CLI_OBJECT = 20_000
MAX_FRAME = 1_048_574


@dataclass
class Case:
    name: str
    kind: str                    # "rig" (register), "frames" (fit / POST /jobs), "field" (a form field / flag)
    refuse: bool = True
    needles: tuple[str, ...] = ()
    status: int = 422            # HTTP status of a refusal
    code: str | None = None      # HTTP error code of a refusal
    cli: bool = True             # False: HTTP only (the CLI does not take this kind of input)
    http_fields: dict = field(default_factory=dict)
    cli_args: tuple[str, ...] = ()


RIG_REFUSALS = [
    Case("uri_parent.gltf", "rig", needles=("uri_parent.gltf", "climbs out"), code="rig_invalid"),
    Case("uri_abs.gltf", "rig", needles=("absolute path",), code="rig_invalid"),
    Case("uri_file.gltf", "rig", needles=("file:///etc/passwd", "url"), code="rig_invalid"),
    Case("uri_http.gltf", "rig", needles=("http://", "url"), code="rig_invalid"),
    Case("uri_encoded.gltf", "rig", needles=("climbs out",), code="rig_invalid"),
    Case("uri_image.glb", "rig", needles=("images[1].uri", "../secret.png"), code="rig_invalid"),
    Case("uri_http.vrm", "rig", needles=("uri_http.vrm", "url"), code="rig_invalid"),
    Case("uri_symlink.zip", "rig", needles=("symbolic link",), code="rig_invalid"),
    Case("damaged.fbx", "rig", needles=("damaged.fbx", "could not import"), code="rig_invalid"),
    Case("casefold_rig.zip", "rig", needles=("4 rig files",), code="rig_invalid"),
    Case("outside_lib.blend", "rig", needles=("library.blend", "outside its folder"), code="rig_invalid"),
    Case("many_bones.blend", "rig", needles=("10000 bones", "limit 5000"), code="rig_invalid"),
    Case("dense_mesh.blend", "rig", needles=("1002001 vertices", "limit 1000000"), code="rig_invalid"),
]
FRAME_CASES = [
    Case("bomb.png", "frames", needles=("bomb.png", "pixels"), code="image_too_large"),
    Case("strip.png", "frames", needles=("1x100000",), code="frame_invalid"),
    Case("casefold.zip", "frames", refuse=False, cli=False),
    Case("animated.gif", "frames", refuse=False),
    Case("exif_rotated.jpg", "frames", refuse=False),
    Case("growing.mkv", "frames", refuse=False),
    Case("fast_rate.mp4", "frames", needles=("own rate", "1000"), code="frames_invalid"),
    Case("long.mp4", "frames", needles=("more than", "frames"), code="too_many_frames"),
]
FIELD_CASES = [
    Case("deep_array_options", "field", needles=("deeper than",), status=400, code="bad_options",
         http_fields={"options": "[" * DEEP_HTTP + "]" * DEEP_HTTP},
         cli_args=("--options", "[" * DEEP_CLI + "]" * DEEP_CLI)),
    Case("deep_object_options", "field", needles=("deeper than",), status=400, code="bad_options",
         http_fields={"options": '{"a":' * DEEP_HTTP + "1" + "}" * DEEP_HTTP},
         cli_args=("--options", '{"a":' * DEEP_CLI_OBJECT + "1" + "}" * DEEP_CLI_OBJECT)),
    Case("huge_int_options", "field", needles=("too many digits",), status=400, code="bad_options",
         http_fields={"options": '{"budget": {"renders": ' + "7" * 5000 + "}}"},
         cli_args=("--options", '{"budget": {"renders": ' + "7" * 5000 + "}}")),
    Case("fps_1e308", "field", needles=("fps", "1000"), code="invalid_request",
         http_fields={"fps": "1e308"}, cli_args=("--fps", "1e308")),
    Case("fps_tiny", "field", needles=("fps", "0.01"), code="invalid_request",
         http_fields={"fps": "1e-300"}, cli_args=("--fps", "1e-300")),
    Case("start_frame_1e30", "field", needles=("start", str(MAX_FRAME)), code="invalid_request",
         http_fields={"start_frame": str(10 ** 30)}, cli_args=("--start-frame", str(10 ** 30))),
    Case("start_frame_past_end", "field", needles=("start", str(MAX_FRAME)), code="invalid_request",
         http_fields={"start_frame": str(MAX_FRAME + 1)}, cli_args=("--start-frame", str(MAX_FRAME + 1))),
]
ALL = RIG_REFUSALS + FRAME_CASES + FIELD_CASES


def server_roots(*extra: Path) -> list[str]:
    """Absolute paths that must never appear in a message: the repo, the interpreter's prefix, the temp
    folder and whatever the test adds (the data directory, the case folders)."""
    roots = {str(REPO), sys.prefix, os.path.realpath(sys.prefix), tempfile.gettempdir().rstrip("/") + "/",
             *(str(p) for p in extra)}
    return sorted(r for r in roots if r and r != "/")


def assert_no_leak(text: str, roots: list[str]) -> None:
    assert "Traceback" not in text and 'File "' not in text, text
    assert "site-packages" not in text, text
    for root in roots:
        assert root not in text, f"server path {root!r} in {text!r}"


def rigfit(args, *, cwd: Path, tmpdir: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RIGFIT_")}
    env["TMPDIR"] = str(tmpdir)
    try:
        return subprocess.run([str(RIGFIT), *map(str, args)], cwd=cwd, env=env, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"timed out after {timeout} s: rigfit {' '.join(map(str, args))[:200]}")


def snapshot(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*") if p.is_file()}


class CliRun:
    """One isolated CLI run: CASE/in (a copy of the input), CASE/out (--out), CASE/tmp (TMPDIR), CASE/cwd."""

    def __init__(self, root: Path):
        self.root = root
        self.inp, self.out, self.tmp, self.cwd = (root / n for n in ("in", "out", "tmp", "cwd"))
        for d in (self.inp, self.out, self.tmp, self.cwd):
            d.mkdir(parents=True, exist_ok=True)

    def add(self, src: Path) -> Path:
        dst = self.inp / src.name
        dst.write_bytes(src.read_bytes())
        return dst

    def run(self, *args) -> subprocess.CompletedProcess:
        before = snapshot(self.root)
        proc = rigfit(args, cwd=self.cwd, tmpdir=self.tmp)
        after = snapshot(self.root)
        changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k)
                         and not k.startswith("out/"))
        assert not changed, f"written outside --out: {changed}\n{proc.stderr[-2000:]}"
        assert not any(self.tmp.iterdir()), f"left behind in TMPDIR: {sorted(self.tmp.rglob('*'))}"
        assert not any(self.cwd.iterdir()), f"written into the working directory: {sorted(self.cwd.rglob('*'))}"
        return proc


def assert_cli_refusal(proc: subprocess.CompletedProcess, needles, roots) -> str:
    ctx = f"{proc.args[:4]}\n--- stdout ---\n{proc.stdout[-1500:]}\n--- stderr ---\n{proc.stderr[-2500:]}"
    assert proc.returncode not in (0, 2) and proc.returncode > 0, f"expected a refusal (exit 1): {ctx}"
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(PREFIX), f"expected one error line: {ctx}"
    for needle in needles:
        assert needle.lower() in lines[0].lower(), f"{needle!r} not in {lines[0]!r}"
    assert_no_leak(proc.stderr + proc.stdout, roots)
    return lines[0]


def assert_http_refusal(resp, case: Case, roots) -> str:
    assert 400 <= resp.status_code < 500, resp.text[:2000]
    assert resp.status_code == case.status, resp.text[:2000]
    body = resp.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    if case.code:
        assert body["error"]["code"] == case.code, body
    msg = body["error"]["message"]
    assert "\n" not in msg, msg
    for needle in case.needles:
        assert needle.lower() in msg.lower(), f"{needle!r} not in {msg!r}"
    assert_no_leak(resp.text, roots)
    return msg


def animation(path: Path) -> dict:
    return json.loads(path.read_text())
