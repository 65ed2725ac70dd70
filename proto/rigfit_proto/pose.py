"""The public pose format (docs/contract.md, "Pose and animation JSON"): one frame of absolute channels.

    {"bones": {"Chin": {"location": [x, y, z], "rotation_quaternion": [w, x, y, z], "scale": [x, y, z]}},
     "shape_keys": {"Face/A": 0.4}}

Values are absolute pose-bone channels as Blender stores them; a channel that is None (or left out), or a
bone that is left out, keeps its neutral value. Every number must be finite (JSON NaN / Infinity are
refused), vectors have exactly 3 values and quaternions exactly 4 (w first, not all zero). Unknown keys are
refused (a misspelt channel must not silently mean "neutral"). Bone and shape-key names are checked
against the rig by the renderer, not here.
"""
from __future__ import annotations

import math
from os import PathLike
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, field_validator

# A JSON number: ints are accepted, bools and strings are not. Finiteness is checked by the validators
# below so that their messages can say which value is wrong.
Number = Annotated[float, Strict()]
Name = Annotated[str, Field(min_length=1)]

_LENGTHS = {"location": 3, "rotation_quaternion": 4, "scale": 3}
_LABELS = {"location": "(x, y, z)", "rotation_quaternion": "(w, x, y, z)", "scale": "(x, y, z)"}


def _check_finite(values: tuple[float, ...] | list[float], what: str) -> None:
    for i, x in enumerate(values):
        if not math.isfinite(x):
            raise ValueError(f"{what}[{i}] is {x}: values must be finite numbers")


class BoneChannels(BaseModel):
    """One bone's absolute pose-bone channels; None keeps the neutral value of that channel."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    location: tuple[Number, Number, Number] | None = None                      # (3,)
    rotation_quaternion: tuple[Number, Number, Number, Number] | None = None   # (4,) w, x, y, z
    scale: tuple[Number, Number, Number] | None = None                         # (3,)

    @field_validator("location", "rotation_quaternion", "scale", mode="before")
    @classmethod
    def _length(cls, value: Any, info) -> Any:
        n = _LENGTHS[info.field_name]
        if isinstance(value, (list, tuple)) and len(value) != n:
            raise ValueError(f"{info.field_name} must have {n} values {_LABELS[info.field_name]}, "
                             f"got {len(value)}")
        return value

    @field_validator("location", "rotation_quaternion", "scale")
    @classmethod
    def _finite(cls, value: tuple[float, ...] | None, info) -> tuple[float, ...] | None:
        if value is not None:
            _check_finite(value, info.field_name)
            if info.field_name == "rotation_quaternion" and not any(value):
                raise ValueError("rotation_quaternion is (0, 0, 0, 0): a rotation needs a non-zero quaternion")
        return value


class Pose(BaseModel):
    """One frame: bone name -> channels, and "Mesh/Key" shape-key name -> value."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    bones: dict[Name, BoneChannels] = Field(default_factory=dict)
    shape_keys: dict[Name, Number] = Field(default_factory=dict)

    @field_validator("shape_keys")
    @classmethod
    def _finite_keys(cls, value: dict[str, float]) -> dict[str, float]:
        for name, x in value.items():
            if not math.isfinite(x):
                raise ValueError(f"shape key {name!r} is {x}: values must be finite numbers")
        return value

    @classmethod
    def from_json_file(cls, path: str | PathLike[str]) -> Pose:
        """Load a pose file `{"bones": {...}, "shape_keys": {...}}`.

        Raises OSError if the file cannot be read and pydantic.ValidationError if it is not valid JSON or
        not a valid pose (see validation_summary for a one-line message).
        """
        return cls.model_validate_json(Path(path).read_bytes())


def validation_summary(exc: ValidationError, limit: int = 3) -> str:
    """One line naming each wrong field: 'bones.Chin.rotation_quaternion: must have 4 values ..., got 3'."""
    parts = []
    for err in exc.errors()[:limit]:
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        parts.append(f"{where}: {msg}")
    more = len(exc.errors()) - limit
    if more > 0:
        parts.append(f"and {more} more")
    return "; ".join(parts)
