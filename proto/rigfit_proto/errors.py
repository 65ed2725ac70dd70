"""The root of rigfit's typed exceptions. Every service's deliberate errors derive from RigfitError,
so a boundary (the CLI, a route, the worker loop) can turn them into a clean message or reply."""

from __future__ import annotations


class RigfitError(Exception):
    """A deliberate, user-facing error: str(err) is one line that says what to fix."""


ERROR_PREFIX = "rigfit: error: "  # how the `rigfit` CLI starts its one-line errors on stderr


def child_error(stderr: str | None, fallback: str) -> str:
    """The one-line error of a `rigfit` child process from its stderr: the last `rigfit: error: ` line without
    the prefix, else `fallback: <last line>`, else `fallback`."""
    lines = [ln.strip() for ln in (stderr or "").splitlines() if ln.strip()]
    for ln in reversed(lines):
        if ln.startswith(ERROR_PREFIX):
            return ln[len(ERROR_PREFIX):][:500]
    return f"{fallback}: {lines[-1][:300]}" if lines else fallback
