"""The animation document (docs/contract.md, "Pose and animation JSON", format `rigfit.animation/1`).

    {"format": "rigfit.animation/1", "rig_sha256": "...", "armature": "Armature", "fps": 24, "start_frame": 0,
     "frames": [{"frame": 0, "source": "clip.mp4#0", "loss": 0.0123, "confidence": 0.97, "flags": [],
                 "bones": {"Chin": {"location": [0, 0, 0], "rotation_quaternion": [1, 0, 0, 0],
                                    "scale": [1, 1, 1]}},
                 "shape_keys": {"Face/A": 0.4}}]}

Contract of the models (pure pydantic, never imports bpy):

- Every frame is one pose (rigfit_proto.pose): ABSOLUTE pose-bone channels as Blender stores them on the
  rig as imported (quaternions w first); a bone, channel or shape key that a frame leaves out keeps its
  neutral value. Bone channels reuse `BoneChannels` (unknown channel names and non-finite numbers are
  refused); shape keys are named "Mesh/Key".
- `frame` is the scene frame the pose is keyed at. Frame n of the input is `start_frame + n`; a frame the
  fitter could not fit is absent, so numbers may skip but must strictly increase and be >= start_frame.
  A frame without `frame` means `start_frame + n` (its index in the list): see `Animation.frame_numbers`.
- `fps` > 0 (may be fractional, e.g. 29.97); `loss` and `confidence` are finite or null.
- Unknown top-level and per-frame fields are kept (newer writers stay readable, and `save` writes them
  back): the trainer adds e.g. "method" and "registration_bundle". Names are checked against the rig by the
  renderer (rigfit_renderer.export), not here.
"""
from __future__ import annotations

import json
import math
from os import PathLike
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, field_validator, model_validator

from .pose import BoneChannels, Name, Number, Pose

FORMAT = "rigfit.animation/1"
Int = Annotated[int, Strict()]

# What every export format holds (FBX, BVH, glTF and .blend all go through a Blender scene): scene frames run
# 0..MAX_FRAME (Blender clamps frame_end there silently) and the scene rate is an integer 1..32767 with a
# fractional base, so fps stays in MIN_FPS..MAX_FPS. Bounded where jobs come in (CLI and HTTP).
MIN_FPS, MAX_FPS = 0.01, 1000.0
MAX_FRAME = 1_048_574


def timing_problem(fps: float | None, start_frame: int | None, frames: int = 1) -> str | None:
    """Why `fps` / `start_frame` (for a take of `frames` frames) cannot be exported, or None. Either value may
    be None (not given: not checked)."""
    if fps is not None and not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        return f"fps {fps:g} is out of range: give {MIN_FPS:g} to {MAX_FPS:g} frames per second"
    if start_frame is not None:
        last = MAX_FRAME - max(frames, 1) + 1
        if not 0 <= start_frame <= last:
            shown = str(start_frame) if len(str(start_frame)) <= 24 else f"{str(start_frame)[:20]}..."
            return (f"start frame {shown} is out of range: with {max(frames, 1)} frame(s) it must be 0 to {last} "
                    f"(animations end by frame {MAX_FRAME}, Blender's last)")
    return None


def _finite_or_none(value: float | None, what: str) -> float | None:
    if value is not None and not math.isfinite(value):
        raise ValueError(f"{what} is {value}: values must be finite numbers")
    return value


class Frame(BaseModel):
    """One keyed pose, with what the fitter knows about it."""

    model_config = ConfigDict(extra="allow")

    frame: Int | None = None                 # scene frame; None = start_frame + index
    source: str | None = None                # e.g. "clip.mp4#12" or an image file name
    loss: Number | None = None
    confidence: Number | None = None         # 0..1 when known
    flags: list[str] = Field(default_factory=list)   # doubts: "low_confidence", "no_face", ...
    bones: dict[Name, BoneChannels] = Field(default_factory=dict)
    shape_keys: dict[Name, Number] = Field(default_factory=dict)   # "Mesh/Key" -> value

    @field_validator("loss", "confidence")
    @classmethod
    def _finite(cls, value: float | None, info) -> float | None:
        return _finite_or_none(value, info.field_name)

    @field_validator("shape_keys")
    @classmethod
    def _finite_keys(cls, value: dict[str, float]) -> dict[str, float]:
        for name, x in value.items():
            _finite_or_none(x, f"shape key {name!r}")
        return value

    def pose(self) -> Pose:
        """This frame as a render pose (bones and shape keys only)."""
        return Pose(bones=self.bones, shape_keys=self.shape_keys)


class Animation(BaseModel):
    """A whole fitted take: frames in order, keyed at `frame_numbers()` at `fps`."""

    model_config = ConfigDict(extra="allow")

    format: Literal["rigfit.animation/1"] = FORMAT
    rig_sha256: str                          # registration.json rig.sha256 of the rig it was fitted on
    armature: Name                           # the armature object name (registration rig.armature)
    fps: Number = 24.0
    start_frame: Int = 0
    frames: list[Frame] = Field(default_factory=list)

    @field_validator("fps")
    @classmethod
    def _fps(cls, value: float) -> float:
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"fps is {value}: it must be a positive number")
        return value

    @model_validator(mode="after")
    def _order(self) -> Animation:
        prev = None
        for n, f in enumerate(self.frames):
            k = self.start_frame + n if f.frame is None else f.frame
            if k < self.start_frame:
                raise ValueError(f"frames[{n}].frame is {k}, before start_frame {self.start_frame}")
            if prev is not None and k <= prev:
                raise ValueError(f"frames[{n}].frame is {k}, not after the previous frame {prev}: "
                                 "frames must be in strictly increasing order")
            prev = k
        return self

    # -- derived ----------------------------------------------------------------------------------
    def frame_numbers(self) -> list[int]:
        """The scene frame of every frame, in order (`frame`, else start_frame + index)."""
        return [self.start_frame + n if f.frame is None else f.frame for n, f in enumerate(self.frames)]

    def bone_names(self) -> list[str]:
        """Every bone named by some frame, in first-seen order."""
        return list(dict.fromkeys(b for f in self.frames for b in f.bones))

    def shape_key_names(self) -> list[str]:
        """Every "Mesh/Key" named by some frame, in first-seen order."""
        return list(dict.fromkeys(k for f in self.frames for k in f.shape_keys))

    # -- files ------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | PathLike[str]) -> Animation:
        """Read an animation JSON file.

        Raises OSError if it cannot be read, pydantic.ValidationError if it is not JSON or not a valid
        animation (rigfit_proto.pose.validation_summary gives a one-line message).
        """
        return cls.model_validate_json(Path(path).read_bytes())

    def save(self, path: str | PathLike[str], indent: int | None = 1) -> Path:
        """Write the document (unknown fields included; channels left out stay out) and return the path."""
        path = Path(path)
        data = self.model_dump(mode="json", exclude_none=False)
        for f, frame in zip(data["frames"], self.frames):   # a None channel means "neutral": leave it out
            f["bones"] = {b: ch.model_dump(mode="json", exclude_none=True) for b, ch in frame.bones.items()}
        path.write_text(json.dumps(data, indent=indent, allow_nan=False) + "\n", encoding="utf-8")
        return path
