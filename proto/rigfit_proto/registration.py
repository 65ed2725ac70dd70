"""The `registration.json` document (format `rigfit.registration/1`, see docs/contract.md).

Written by the renderer's registration, read by every service (and editable by users: search spaces,
excluded bones). Unknown fields are kept, so newer writers stay readable by older readers.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_serializer

FORMAT = "rigfit.registration/1"
FILENAME = "registration.json"

Range = tuple[float, float]


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


class RigInfo(_Open):
    file: str
    sha256: str
    armature: str


class SearchSpace(_Open):
    """Per-axis ranges relative to the bone's neutral channels, in pose-bone local space.

    rotation = q_neutral * q(Euler XYZ of the deltas in degrees); location = neutral + delta.
    A locked (or ineffective) channel has the range (0, 0).
    """

    location: tuple[Range, Range, Range]
    rotation_euler_deg: tuple[Range, Range, Range]

    @field_validator("location", "rotation_euler_deg")
    @classmethod
    def _ordered(cls, value: tuple[Range, Range, Range]) -> tuple[Range, Range, Range]:
        for lo, hi in value:
            if not lo <= hi:
                raise ValueError(f"range [{lo}, {hi}] is reversed: write [min, max]")
        return value


class Channels(_Open):
    """A pose bone's channels as Blender stores them (location, rotation_quaternion w-first, scale)."""

    location: tuple[float, float, float]
    rotation_quaternion: tuple[float, float, float, float]
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


class FacialControl(_Open):
    name: str
    parent: str | None
    weighted: bool
    vertices: int
    impact_map: str  # own normalised weights (0 everywhere for an unweighted control)
    influence_map: str | None = None  # what moving the control moves (via children, constraints), max = 1
    search_space: SearchSpace
    kind: Literal["bone", "eye"] = "bone"
    moves_vertices: int = 0
    neutral: Channels | None = None  # the neutral pose's channels: search-space deltas apply to these


class ExcludedBone(_Open):
    name: str
    reason: str


class ShapeKey(_Open):
    mesh: str
    name: str
    range: Range


class Camera(_Open):
    type: Literal["ORTHO", "PERSP"]
    matrix_world: list[list[float]]
    ortho_scale: float | None = None
    lens_mm: float | None = None
    sensor_width_mm: float | None = None
    clip: Range
    resolution: tuple[int, int]


class SkinPattern(_Open):
    """The faint colour pattern registration bakes into an untextured rig (color_type "VERTEX") so that
    optical flow sees its skin move; the formula is in rigfit_renderer/skin_pattern.py."""

    attribute: str
    amplitude: float
    wavelength: float  # face heights
    seed: int


WORKBENCH = "BLENDER_WORKBENCH"  # Blender's Workbench render engine: the reference image path
OFFSCREEN = "RIGFIT_OFFSCREEN"  # the GPU module's offscreen draw of the same shading (renderer offscreen.py)


class ImageCheck(_Open):
    """How far the offscreen path's neutral frame is from Workbench's (8-bit levels, per channel)."""

    mad: float  # mean absolute difference over every pixel and channel
    max: int
    share_over_16: float  # share of pixels with some channel more than 16 levels off


class RenderSettings(_Open):
    engine: str = WORKBENCH  # WORKBENCH or OFFSCREEN: the image path of neutral.png, `rigfit render`, the fitter
    light: str
    color_type: str
    aa: str = "OFF"
    background: tuple[float, float, float]
    view_transform: str = "Standard"
    cavity: bool = False
    specular: bool = True
    skin_pattern: SkinPattern | None = None  # untextured rigs: the pattern baked into scene.blend
    offscreen_check: ImageCheck | None = None  # set when registration compared the two paths


class ImpactNode(_Open):
    name: str
    children: list["ImpactNode"] = Field(default_factory=list)


class RigModelCheck(_Open):
    """How well `rig_model.npz` (linear blend skinning + shape keys) reproduces Blender's evaluated mesh.

    exact: no unsupported feature was found and max_error <= tolerance on random poses (the renderer's
    rig_model_export: tolerance = max(1e-6 m, 1e-5 face heights)); reason: what the model cannot reproduce.
    """

    exact: bool
    max_error: float  # metres, max over checked poses and vertices of |blender - model|
    tolerance: float | None = None
    reason: str | None = None
    # a rig whose LBS model is not exact: the model fitting uses instead, and its error on held-out random
    # poses: "lbs" (rig_model.npz as an approximation, a plain rig) or the channel model
    # (rigfit_proto.channel_model, "linear" or "quadratic") fitted from Blender's mesh. Absent (never written
    # as null): the exact LBS model, or none (render-only methods).
    kind: Literal["lbs", "linear", "quadratic"] | None = None
    heldout_error: "HeldOutError | None" = None

    @model_serializer(mode="wrap")
    def _omit_absent(self, handler):
        out = handler(self)
        for name in ("kind", "heldout_error"):
            if out.get(name) is None:
                out.pop(name, None)
        return out

    @property
    def fit_model(self) -> str | None:
        """What a model-based fitter may use: "lbs" (rig_model.npz: exact, or an approximation with kind "lbs"),
        "linear"/"quadratic" (channel_model.npz), or None (render-only methods)."""
        if self.exact:
            return "lbs"
        return self.kind


class HeldOutError(_Open):
    """A rig model's error against Blender's evaluated mesh on held-out seeded random poses (face vertices:
    those some channel moves), in metres and in face heights."""

    poses: int
    max_m: float
    mean_m: float
    max_face: float
    mean_face: float


RigModelCheck.model_rebuild()


class Registration(_Open):
    format: Literal["rigfit.registration/1"] = FORMAT
    rig: RigInfo
    head_bone: str
    forward_axis: Literal["+X", "-X", "+Y", "-Y"]
    facial_controls: list[FacialControl]
    excluded_bones: list[ExcludedBone]
    shape_keys: list[ShapeKey]
    camera: Camera
    render: RenderSettings
    rig_model: RigModelCheck | None = None
    warnings: list[str] = Field(default_factory=list)
    impact_tree: ImpactNode | None = None

    def control(self, name: str) -> FacialControl:
        for c in self.facial_controls:
            if c.name == name:
                return c
        raise KeyError(name)

    @classmethod
    def load(cls, folder: str | Path) -> "Registration":
        """Read `folder/registration.json`; raises FileNotFoundError or pydantic.ValidationError."""
        path = Path(folder) / FILENAME
        return cls.model_validate(json.loads(path.read_text(encoding="utf-8")))

    def save(self, folder: str | Path) -> Path:
        path = Path(folder) / FILENAME
        path.write_text(self.model_dump_json(indent=2, exclude_none=False) + "\n", encoding="utf-8")
        return path
