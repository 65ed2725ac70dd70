"""The root of rigfit's typed exceptions. Every service's deliberate errors derive from RigfitError,
so a boundary (the CLI, a route, the worker loop) can turn them into a clean message or reply."""

from __future__ import annotations


class RigfitError(Exception):
    """A deliberate, user-facing error: str(err) is one line that says what to fix."""
