"""rigfit_proto.children with real child processes (small Python scripts): environment and log file, echoed
output, nice, graceful stop, kill after the timeout, hurry, restart backoff, the one-line reports, and a
child that dies with its killed parent."""

from __future__ import annotations

import logging
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from conftest import REPO, subprocess_env
from rigfit_proto.children import Backoff, Child, ChildSpec, exit_text, stop, watch

psutil = pytest.importorskip("psutil")
pytestmark = pytest.mark.timeout(120)
log = logging.getLogger("rigfit.test_children")

READY = "\nprint('ready', flush=True)\ntime.sleep(60)\n"
TERM_AWARE = "import signal, sys, time\nsignal.signal(signal.SIGTERM, lambda *a: sys.exit(0))" + READY
TERM_DEAF = "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)" + READY


def py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def wait_for(cond, timeout_s: float = 20.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def test_exit_text():
    assert exit_text(3) == "code 3" and exit_text(-9) == "signal SIGKILL" and exit_text(-200) == "signal 200"


def test_env_log_file_and_nice(tmp_path):
    out = tmp_path / "logs" / "child.log"
    code = "import os; print(os.environ['RIGFIT_TEST_X'], os.nice(0), flush=True)"
    spec = ChildSpec(name="c", argv=py(code), env={"RIGFIT_TEST_X": "hello"}, log_file=out, nice=5)
    for _ in range(2):  # appended, not truncated
        c = Child(spec).start()
        assert c.proc.wait(20) == 0
    base = psutil.Process().nice()
    assert out.read_text().splitlines() == [f"hello {base + 5}"] * 2


def test_echo_prefix_whole_lines(capsys):
    c = Child(ChildSpec(name="e", argv=py("print('one'); print('two', flush=True)"), echo_prefix="e | ")).start()
    assert c.proc.wait(20) == 0
    c.drain()
    assert capsys.readouterr().err.splitlines() == ["e | one", "e | two"]


def test_output_dropped_without_log_or_prefix(capfd):
    c = Child(ChildSpec(name="q", argv=py("print('nothing to see', flush=True)"))).start()
    assert c.proc.wait(20) == 0
    assert "nothing to see" not in capfd.readouterr().out


def _ready(tmp_path: Path, name: str, code: str) -> Child:
    out = tmp_path / f"{name}.log"
    c = Child(ChildSpec(name=name, argv=py(code), log_file=out)).start()
    wait_for(lambda: "ready" in out.read_text(), what=f"{name} ready")
    return c


def test_stop_is_graceful_then_kills(tmp_path, caplog):
    polite, deaf = _ready(tmp_path, "polite", TERM_AWARE), _ready(tmp_path, "deaf", TERM_DEAF)
    t0 = time.monotonic()
    with caplog.at_level(logging.INFO, logger=log.name):
        stop([polite, deaf], 1.0, log)
    took = time.monotonic() - t0
    assert polite.poll() == 0 and deaf.poll() == -signal.SIGKILL
    assert 0.9 < took < 10, took
    kills = [r.getMessage() for r in caplog.records if "did not stop" in r.getMessage()]
    assert kills == [f"deaf (pid {deaf.pid}) did not stop in 1 s: killing it"]


def test_hurry_kills_at_once_without_waiting(tmp_path, caplog):
    deaf = _ready(tmp_path, "deaf", TERM_DEAF)
    hurry = threading.Event()
    hurry.set()
    t0 = time.monotonic()
    with caplog.at_level(logging.INFO, logger=log.name):
        stop([deaf], 30.0, log, hurry=hurry)
    assert deaf.poll() == -signal.SIGKILL and time.monotonic() - t0 < 5
    assert not [r for r in caplog.records if "did not stop" in r.getMessage()]


def test_restart_backoff_doubles_to_its_max(tmp_path, caplog):
    c = Child(ChildSpec(name="worker", argv=py("import time; time.sleep(60)"),
                        restart=Backoff(first_s=0.3, max_s=0.6, stable_s=30))).start()
    pids, delays = [c.pid], []
    try:
        with caplog.at_level(logging.WARNING, logger=log.name):
            for _ in range(3):
                victim = c.pid
                c.proc.kill()
                c.proc.wait(10)
                t0 = time.monotonic()
                assert watch([c], log) is None and c.proc is None
                wait_for(lambda: watch([c], log) is None and c.proc is not None, what="the restart")
                delays.append(time.monotonic() - t0)
                assert c.pid != victim
                pids.append(c.pid)
        assert c.restarts == 3 and len(set(pids)) == 4
        assert 0.25 < delays[0] < 0.5 and 0.55 < delays[1] < 0.9 and 0.55 < delays[2] < 0.9, delays
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 3
        assert re.fullmatch(rf"worker \(pid {pids[0]}\) exited with signal SIGKILL: restarting it in 0 s \(restart 1\)",
                            lines[0]), lines
        assert lines[2].endswith("(restart 3)")
    finally:
        stop([c], 5, log)


def test_no_restart_while_stopping_and_unrestartable_exit_is_reported(tmp_path):
    c = Child(ChildSpec(name="w", argv=py("raise SystemExit(0)"), restart=Backoff(first_s=0.0))).start()
    c.proc.wait(20)
    watch([c], log)  # scheduled, due at once
    assert watch([c], log, restarting=False) is None and c.proc is None
    critical = Child(ChildSpec(name="broker", argv=py("raise SystemExit(3)"))).start()
    critical.proc.wait(20)
    assert watch([c, critical], log, restarting=False) == (critical, 3)


PARENT = textwrap.dedent("""
    import sys, time
    from rigfit_proto.children import Child, ChildSpec
    c = Child(ChildSpec(name="orphan", argv=[sys.executable, "-c", "import time; time.sleep(60)"])).start()
    print(c.pid, flush=True)
    time.sleep(60)
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux only")
def test_child_dies_with_its_killed_parent():
    parent = subprocess.Popen(py(PARENT), stdout=subprocess.PIPE, text=True, cwd=REPO, env=subprocess_env())
    try:
        pid = int(parent.stdout.readline())
        child = psutil.Process(pid)
        assert child.ppid() == parent.pid
        parent.kill()
        parent.wait(10)
        _, alive = psutil.wait_procs([child], timeout=10)
        for p in alive:
            p.kill()
        assert not alive, "the child outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
