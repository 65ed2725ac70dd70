"""The root of rigfit's typed exceptions. Every service's deliberate errors derive from RigfitError,
so a boundary (the CLI, a route, the worker loop) can turn them into a clean message or reply."""

from __future__ import annotations

import re
import signal


class RigfitError(Exception):
    """A deliberate, user-facing error: str(err) is one line that says what to fix."""


ERROR_PREFIX = "rigfit: error: "  # how the `rigfit` CLI starts its one-line errors on stderr


def child_error(stderr: str | None, fallback: str, returncode: int | None = None) -> str:
    """The one-line error of a `rigfit` child process from its stderr: the last `rigfit: error: ` line without
    the prefix, else `fallback: <last line>`, else `fallback`. A child killed by a signal (`returncode` < 0)
    gives crash_message instead. Never a traceback line, never an absolute path (untraced, scrub_paths)."""
    crashed = crash_message(returncode, fallback)
    if crashed:
        return crashed
    lines = [ln.strip() for ln in (stderr or "").splitlines() if ln.strip()]
    for ln in reversed(lines):
        if ln.startswith(ERROR_PREFIX):
            return scrub_paths(ln[len(ERROR_PREFIX):])[:500]
    last = untraced("\n".join(lines[-40:])) if lines else ""
    return f"{fallback}: {last[:300]}" if last else fallback


_PATH = re.compile(r"""(?:(?<=^)|(?<=[\s'"(\[=,]))(?:[A-Za-z]:)?[\\/][^\s'"()\[\],;]*""")
_TRACE_FRAME = re.compile(r"""^\s*(File ".*", line \d+|Traceback \(most recent call last\))""")
_EXC_LINE = re.compile(r"^([A-Za-z_][\w.]*(?:Error|Exception|Warning|Exit|Interrupt)): (.*)$")


def scrub_paths(text: str) -> str:
    """`text` with every absolute path (POSIX, `C:\\...`, `D:/...`) replaced by its last component, so a message
    names files without telling where they lie on the machine that wrote it: '/srv/x/D:/t/skin.tga' -> 'skin.tga'."""
    def base(m: re.Match) -> str:
        parts = [p for p in re.split(r"[\\/]", m.group(0)) if p]
        return parts[-1] if parts else m.group(0)
    return _PATH.sub(base, text)


def untraced(text: str) -> str:
    """One line of `text` without a traceback: the exception line of a traceback (`ValueError: why`) when it
    holds one, else its first non-empty line; paths scrubbed (scrub_paths)."""
    lines = [ln.strip() for ln in (text or "").splitlines() if ln.strip()]
    if any(_TRACE_FRAME.match(ln) or "Traceback (most recent call last)" in ln for ln in lines):
        exc = [m for ln in lines if (m := _EXC_LINE.match(ln))]
        line = f"{exc[-1].group(1).rsplit('.', 1)[-1]}: {exc[-1].group(2)}" if exc else ""
    else:
        line = lines[0] if lines else ""
    return scrub_paths(line)[:500]


def crash_message(returncode: int | None, what: str) -> str | None:
    """'<what>: the process crashed (SIGSEGV)...' for a child killed by a signal (negative return code), else
    None."""
    if returncode is None or returncode >= 0:
        return None
    try:
        name = signal.Signals(-returncode).name
    except ValueError:
        name = f"signal {-returncode}"
    return (f"{what}: the process crashed ({name}): the file is damaged or uses something this version cannot read; "
            "check it opens in Blender, or send it as .glb")
