"""The channel model of a control rig: world vertex positions as a function of the control channels, fitted
at registration from Blender's evaluated mesh (numpy only; no bpy, no torch). Saved as `channel_model.npz`
in the registration folder beside `rig_model.npz`.

For rigs whose linear-blend-skinning model (rig_model.py) is not exact (constraints, drivers, B-bones move
the deform bones), per channel p (a row name of the trainer's ControlSpace: a facial control, or "MESH/KEY"
for a shape key, and an axis 0-5: location x y z in armature units, rotation Euler X Y Z in degrees, the
ControlSpace's delta parameterisation: location = neutral + d, rotation = q_neutral * q(Euler XYZ d)):

    v(d) = neutral + sum_p linear[:, :, p] * d_p + quadratic[:, :, p] * d_p ** 2

on the vertex rows `rows` (the others stay at `neutral`). `kind` "linear" has quadratic all zero. Channels
absent from the model (a channel registration found locked) move nothing. The registration's `rig_model`
(registration.json) records its kind and its error on held-out random poses.

The head control (optional; `head_bone` "" without one): the control an animator turns the head with. Its
rotation R (a world rotation about the control's head `head_matrix[:3, 3]`, the control's world matrix at
neutral) turns the face as a whole: v' = v + head_follow * (R - I) (v - pivot), after the channels, where
`head_follow` (V,) is the share of the rotation each vertex follows (1 on the skull and face, 0 on the body,
between on the neck), measured at registration. `head_basis` is the control's matrix_basis at neutral.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

import numpy as np

FORMAT = "rigfit.channel_model/1"
FILENAME = "channel_model.npz"
KINDS = ("linear", "quadratic")


class ChannelModelError(ValueError):
    """A channel_model.npz that cannot be used (missing, unreadable, wrong format, inconsistent arrays)."""


@dataclass
class ChannelModel:
    kind: str  # "linear" or "quadratic"
    channel_row: np.ndarray  # (P,) str: a facial control's name or "MESH/KEY"
    channel_axis: np.ndarray  # (P,) int64 0-5
    channel_range: np.ndarray  # (P, 2) the delta range it was fitted on (metres / degrees / key value)
    mesh_names: np.ndarray  # (M,) str, the registration's skinned meshes
    mesh_offsets: np.ndarray  # (M + 1,) int64 vertex rows of each mesh
    neutral: np.ndarray  # (V, 3) float64 world positions at the neutral pose
    rows: np.ndarray  # (R,) int64 vertex rows some channel moves
    linear: np.ndarray  # (R, 3, P) float32 metres per channel unit
    quadratic: np.ndarray  # (R, 3, P) float32 metres per channel unit squared
    head_bone: str = ""  # the head control ("": none)
    head_matrix: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) its world matrix at neutral
    head_basis: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) its matrix_basis at neutral
    head_follow: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # (V,) or (0,) without

    @property
    def has_head(self) -> bool:
        return bool(self.head_bone)

    @property
    def channels(self) -> list[tuple[str, int]]:
        return [(str(r), int(a)) for r, a in zip(self.channel_row, self.channel_axis)]

    @property
    def n_vertices(self) -> int:
        return int(self.mesh_offsets[-1])

    def save(self, folder: str | Path) -> Path:
        path = Path(folder) / FILENAME
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        for name in ("channel_row", "mesh_names"):
            arrays[name] = np.asarray([str(s) for s in arrays[name]], dtype=np.str_).reshape(-1)
        arrays["kind"] = np.array(str(self.kind))
        arrays["head_bone"] = np.array(str(self.head_bone))
        np.savez_compressed(path, format=np.array(FORMAT), **arrays)
        return path

    @classmethod
    def load(cls, folder_or_file: str | Path) -> "ChannelModel":
        """Read `folder/channel_model.npz` (or the npz itself). Raises ChannelModelError with a one-line reason."""
        p = Path(folder_or_file)
        path = p / FILENAME if p.is_dir() else p
        if not path.is_file():
            raise ChannelModelError(f"{path.name} does not exist: register the rig again (rigfit register)")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as e:  # noqa: BLE001 - not an npz, or pickled arrays (refused)
            raise ChannelModelError(f"{path.name} is not a readable npz: {type(e).__name__}") from None
        fmt = str(data.pop("format", ""))
        if fmt != FORMAT:
            raise ChannelModelError(f"{path.name} has format {fmt or '(none)'!r}, expected {FORMAT!r}")
        required = [f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING]
        missing = [name for name in required if name not in data]
        if missing:
            raise ChannelModelError(f"{path.name} lacks arrays: {', '.join(missing)}")
        data["kind"] = str(data["kind"])
        if "head_bone" in data:
            data["head_bone"] = str(data["head_bone"])
        model = cls(**{f.name: data[f.name] for f in fields(cls) if f.name in data})
        model.validate()
        return model

    def validate(self) -> None:
        p, r = len(self.channel_row), len(self.rows)
        v = int(self.mesh_offsets[-1]) if len(self.mesh_offsets) else 0
        checks = [
            (self.kind in KINDS, "kind"),
            (self.channel_axis.shape == (p,) and self.channel_range.shape == (p, 2), "channels"),
            (self.mesh_offsets.shape == (len(self.mesh_names) + 1,), "mesh arrays"),
            (self.neutral.shape == (v, 3), "neutral"),
            (r == 0 or (self.rows.min() >= 0 and self.rows.max() < v), "rows"),
            (self.linear.shape == (r, 3, p) and self.quadratic.shape == (r, 3, p), "coefficients"),
            (not self.head_bone or (self.head_follow.shape == (v,) and self.head_matrix.shape == (4, 4)
                                    and self.head_basis.shape == (4, 4)), "head control"),
        ]
        bad = [name for ok, name in checks if not ok]
        if bad:
            raise ChannelModelError(f"channel model arrays are inconsistent: {', '.join(bad)}")

    def evaluate(self, deltas: dict[tuple[str, int], float] | np.ndarray | None = None,
                 head_rotation: np.ndarray | None = None) -> np.ndarray:
        """(V, 3) world positions for channel deltas: {(row, axis): delta} (others 0) or a (P,) array, and the
        head control turned by `head_rotation` ((3, 3) world rotation; None: not turned)."""
        d = np.zeros(len(self.channel_row))
        if isinstance(deltas, dict):
            index = {c: i for i, c in enumerate(self.channels)}
            for c, value in deltas.items():
                if c in index:
                    d[index[c]] = float(value)
        elif deltas is not None:
            d = np.asarray(deltas, np.float64).reshape(-1)
        out = self.neutral.copy()
        out[self.rows] += self.linear.astype(np.float64) @ d + self.quadratic.astype(np.float64) @ (d * d)
        if head_rotation is not None and self.has_head:
            out = turn_about(out, head_rotation, np.asarray(self.head_matrix, np.float64)[:3, 3], self.head_follow)
        return out


def rotation_part(matrix: np.ndarray) -> np.ndarray:
    """(3, 3) the rotation of a (4, 4) or (3, 3) matrix: its columns with their scale removed."""
    r = np.asarray(matrix, np.float64)[:3, :3]
    return r / np.maximum(np.linalg.norm(r, axis=0), 1e-12)


def turn_about(pos: np.ndarray, rotation: np.ndarray, pivot: np.ndarray, follow) -> np.ndarray:
    """pos (V, 3) turned by the world `rotation` (3, 3) about `pivot`, each row by its share `follow` ((V,) or
    one number): pos + follow * (R - I) (pos - pivot), the head control's turn of the module docstring."""
    pos = np.asarray(pos, np.float64)
    share = np.asarray(follow, np.float64).reshape(-1, 1)
    return pos + share * ((pos - pivot) @ (np.asarray(rotation, np.float64) - np.eye(3)).T)


def fit_axis(v0: np.ndarray, samples: list[tuple[float, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex (a, b) of v(d) = v0 + a d + b d^2 through v0 at 0 and two samples (d, v) at distinct non-zero
    d; one sample gives the secant (b = 0). Arrays (V, 3)."""
    if len(samples) == 1:
        (d1, v1), = samples
        return (v1 - v0) / d1, np.zeros_like(v0)
    (d1, v1), (d2, v2) = samples[:2]
    m = np.array([[d1, d1 * d1], [d2, d2 * d2]])
    rhs = np.stack([(v1 - v0).reshape(-1), (v2 - v0).reshape(-1)])
    a, b = np.linalg.solve(m, rhs)
    return a.reshape(v0.shape), b.reshape(v0.shape)


def sample_points(lo: float, hi: float) -> list[float]:
    """The non-zero deltas a channel of range [lo, hi] is sampled at: its ends (0 excluded: the neutral),
    or, for a one-sided range, its end and its middle."""
    pts = [x for x in (lo, hi) if abs(x) > 1e-12]
    if len(pts) == 1:
        pts = [pts[0] / 2, pts[0]]
    return pts
