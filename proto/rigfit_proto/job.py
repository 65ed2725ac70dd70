"""The job contract (docs/contract.md "Job options", "Command line" frames, HTTP states): what a job asks for.

Shared by the `rigfit` command line, the gateway (rigfit_api), its store and the trainers (rigfit_trainer), so
none of them imports another for it. Pydantic only: no numpy, no torch, no bpy.

- Options: {"method": NAME, "budget": {"renders": N} | {"seconds": S} | {"iterations": N}, "bones": [NAMES],
  "smoothing": 0..1, "expressiveness": 0..2, "head_motion": true|false, "method_options": {...}}, parsed once
  at the edge by `parse_options` (JSON text or a dict; raises OptionError with code option_unsupported for an
  unknown name, bad_options for anything else wrong). `method` left out means DEFAULT_METHOD ("flow") for a
  rig with an exact or approximate rig model and FALLBACK_METHOD ("approximator", render-only) otherwise:
  `resolve_method`.
  `smoothing` > 0 smooths the finished sequence (rigfit_proto.smoothing, zero-phase). `head_motion` (default
  true) fits the head bone's rotation and location beside the facial controls and exports them; false fits
  the face only. `method_options` may not name what a method takes from the registration (its registration
  context in the trainer, INTERNAL_METHOD_OPTIONS: refused, never passed on).
- Frame files: IMAGE_EXT, VIDEO_EXT, SEQUENCE_EXT (one GIF: a sequence like a video); MIN_SIDE..MAX_SIDE pixels
  a side.
- States: JOB_STATES and FRAME_STATES with their allowed moves (TRANSITIONS); `check_transition(kind, old,
  new)` raises TransitionError for a move the table does not allow, `sources(kind, new)` lists the states
  that may move to `new` (what a store's conditional UPDATE matches).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import RigfitError
from .pose import validation_summary

# --- methods and options ---------------------------------------------------------------------------------

METHODS = ("approximator", "cmaes", "autoencoder", "flow")
DEFAULT_METHOD = "flow"  # for rigs with an exact rig model (rig_model.exact) or an approximate one (rig_model.kind)
FALLBACK_METHOD = "approximator"  # for the others
DEFAULT_BUDGET = {"renders": 300, "seconds": 120.0}
MAX_DEPTH = 32  # nesting of the options JSON (method_options included); deeper is refused
INTERNAL_METHOD_OPTIONS = frozenset({"reg_dir", "impact_tree"})  # the registration's, never a job's


@dataclass
class Budget:
    """Per-frame limits a method stops at (None: unbounded); the first one reached ends the fit."""
    renders: int | None = None
    seconds: float | None = None
    iterations: int | None = None


class OptionError(RigfitError):
    """Bad job options; `code` is option_unsupported or bad_options."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


class BudgetOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    renders: int | None = Field(None, gt=0)
    seconds: float | None = Field(None, gt=0)
    iterations: int | None = Field(None, gt=0)


class JobOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    method: str | None = None  # None: resolve_method picks one per rig
    budget: BudgetOptions = Field(default_factory=lambda: BudgetOptions(**DEFAULT_BUDGET))
    bones: list[str] | None = None
    smoothing: float = Field(0.0, ge=0.0, le=1.0)
    expressiveness: float = Field(1.0, ge=0.0, le=2.0)
    head_motion: bool = True  # fit and export the head bone's motion
    method_options: dict[str, Any] = Field(default_factory=dict)  # passed to the method (rigfit extension)

    @field_validator("method")
    @classmethod
    def _known(cls, v: str | None) -> str | None:
        if v is not None and v not in METHODS:
            raise ValueError(f"unknown method {v!r}: choose one of {', '.join(METHODS)}")
        return v

    @field_validator("method_options")
    @classmethod
    def _not_internal(cls, v: dict[str, Any]) -> dict[str, Any]:
        if taken := sorted(set(v) & INTERNAL_METHOD_OPTIONS):
            raise ValueError(f"method_options {', '.join(taken)} come from the registration, not from a job")
        return v

    def to_budget(self) -> Budget:
        return Budget(self.budget.renders, self.budget.seconds, self.budget.iterations)


def _constant(name: str):
    raise ValueError(f"{name} is not a number options accept")


def _depth_ok(value, limit: int = MAX_DEPTH) -> bool:
    """True when `value` nests at most `limit` arrays/objects deep (walked without recursion)."""
    stack = [(value, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, (dict, list)):
            if depth > limit:
                return False
            stack.extend((v, depth + 1) for v in (node.values() if isinstance(node, dict) else node))
    return True


def _load_json(text: str):
    """json.loads with the failures of hostile input as OptionError bad_options: syntax, nesting past MAX_DEPTH
    (RecursionError in the decoder), integers past Python's digit limit, NaN/Infinity."""
    try:
        raw = json.loads(text, parse_constant=_constant)
    except json.JSONDecodeError as e:
        raise OptionError("bad_options", f"--options is not JSON: {e}") from None
    except RecursionError:
        raise OptionError("bad_options", f"--options nests deeper than {MAX_DEPTH} levels") from None
    except ValueError as e:  # a number past the int digit limit (4300), NaN, Infinity
        why = "a number has too many digits" if "digits" in str(e) else str(e).splitlines()[0][:100]
        raise OptionError("bad_options", f"--options is not usable JSON: {why}") from None
    if not _depth_ok(raw):
        raise OptionError("bad_options", f"--options nests deeper than {MAX_DEPTH} levels")
    return raw


def parse_options(text: str | dict | None, method: str | None = None) -> JobOptions:
    """Options from JSON text or a dict (+ a --method flag, which wins). Raises OptionError."""
    raw: dict = {}
    if isinstance(text, dict):
        raw = dict(text)
    elif text:
        raw = _load_json(text)
        if not isinstance(raw, dict):
            raise OptionError("bad_options", "--options must be a JSON object")
    if method:
        raw["method"] = method
    known = set(JobOptions.model_fields)
    unknown = sorted(set(raw) - known)
    if unknown:
        raise OptionError("option_unsupported", f"this version does not support option(s) {', '.join(unknown)}")
    try:
        opts = JobOptions.model_validate(raw)
    except ValidationError as e:
        raise OptionError("bad_options", validation_summary(e)) from None
    return opts


def resolve_method(method: str | None, registration) -> str:
    """The method to run: `method` when given, else DEFAULT_METHOD when the registration (a Registration or its
    dict) has an exact rig model or an approximate one (rig_model.kind "lbs", "linear" or "quadratic"),
    else FALLBACK_METHOD."""
    if method:
        return method
    rm = registration.get("rig_model") if isinstance(registration, dict) else getattr(registration, "rig_model", None)
    exact = rm.get("exact") if isinstance(rm, dict) else getattr(rm, "exact", False)
    kind = rm.get("kind") if isinstance(rm, dict) else getattr(rm, "kind", None)
    return DEFAULT_METHOD if exact or kind in ("lbs", "linear", "quadratic") else FALLBACK_METHOD


# --- frame files -----------------------------------------------------------------------------------------

IMAGE_EXT = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"})
VIDEO_EXT = frozenset({".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v"})
SEQUENCE_EXT = frozenset({".gif"})  # animated images: read as a sequence of frames, like a video
MIN_SIDE, MAX_SIDE = 32, 4096  # pixels a side of one frame, checked from the header before decoding

# --- job and frame states --------------------------------------------------------------------------------

JOB_STATES = ("queued", "running", "completed", "failed", "cancelled")
JOB_ACTIVE = ("queued", "running")  # may still hand out frames
JOB_ENDED = ("completed", "failed", "cancelled")
FRAME_STATES = ("queued", "active", "done", "failed")
FRAME_ENDED = ("done", "failed")

TRANSITIONS: dict[str, dict[str, tuple[str, ...]]] = {
    "job": {
        "queued": ("running", "cancelled"),  # its first frame is claimed; cancel
        "running": ("completed", "failed", "cancelled"),  # every frame ended (some fitted / none); cancel
        "completed": (), "failed": (), "cancelled": (),
    },
    "frame": {
        "queued": ("active",),  # claimed (a lease)
        "active": ("active", "done", "failed", "queued"),  # re-leased after expiry; complete; fail; release
        "done": (), "failed": (),
    },
}


class TransitionError(ValueError):
    """A state change the table does not allow (a bug in the caller, never user input)."""


def check_transition(kind: str, old: str, new: str) -> None:
    """Raise TransitionError unless a `kind` ("job" or "frame") in state `old` may move to `new`."""
    table = TRANSITIONS.get(kind)
    if table is None:
        raise TransitionError(f"unknown kind {kind!r}: job or frame")
    if old not in table or new not in table:
        raise TransitionError(f"unknown {kind} state {old if old not in table else new!r}: "
                              f"one of {', '.join(table)}")
    if new not in table[old]:
        raise TransitionError(f"a {kind} cannot go from {old} to {new}")


def sources(kind: str, new: str) -> tuple[str, ...]:
    """The states of `kind` that may move to `new` (in table order)."""
    table = TRANSITIONS[kind]
    if new not in table:
        raise TransitionError(f"unknown {kind} state {new!r}: one of {', '.join(table)}")
    return tuple(old for old, to in table.items() if new in to)
