"""Blender verbs (`rigfit register`, `rigfit render`) run in a forked child of the CLI process.

Blender is C: a hostile or damaged file can crash it (SIGSEGV) with no Python error to catch, and the user
would see the shell's "Segmentation fault" or nothing at all. `in_child(fn, what)` forks before bpy is
imported; the child runs `fn()` (the CLI's own error handling included) and exits with its code; the parent
waits and turns a child killed by a signal into the one-line `rigfit: error: <what>: the process crashed
(SIGSEGV)...`. The child dies with its parent (PR_SET_PDEATHSIG), so a caller that kills the CLI on a timeout
(the gateway's registrar) leaves no Blender running. Ctrl-C reaches both; the parent waits for the child.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable

from rigfit_proto.children import die_with_parent
from rigfit_proto.errors import ERROR_PREFIX, crash_message


def _die_with_parent(parent: int) -> None:
    if not die_with_parent(signal.SIGKILL):  # not Linux: the child may outlive a killed parent
        return
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def in_child(fn: Callable[[], int], what: str) -> int:
    """fn()'s exit code, run in a forked child; a crash (signal) becomes one error line and exit 1. Call it
    only where returning means exiting (the CLI's main): the child raises SystemExit(fn()) from here, so the
    interpreter shuts down normally (Blender removes its temporary files at that shutdown)."""
    sys.stdout.flush()
    sys.stderr.flush()
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:  # the child leaves through a normal interpreter exit, which Blender's cleanup needs
        _die_with_parent(parent)
        raise SystemExit(fn())
    while True:
        try:
            _, status = os.waitpid(pid, 0)
            break
        except KeyboardInterrupt:  # the child got it too and stops on its own
            continue
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        if sig == signal.SIGINT:
            return 130
        print(f"{ERROR_PREFIX}{crash_message(-sig, what)}", file=sys.stderr)
        return 1
    return os.waitstatus_to_exitcode(status)
