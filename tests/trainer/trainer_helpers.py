"""Helpers shared by the fitting tests (tests/trainer is on sys.path when its test modules run)."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from rigfit_proto.registration import Registration
from rigfit_trainer.params import ControlSpace


def jaw_open_gt(reg: Registration, space: ControlSpace, frac: float = 0.8) -> np.ndarray:
    """u of the neutral pose with the jaw opened: rotation about its local X at `frac` of the range's top."""
    j = space.names.index("jaw")
    lo, hi = reg.control("jaw").search_space.rotation_euler_deg[0]
    gt = space.neutral()
    gt[j, 3] = (frac * hi - lo) / (hi - lo)
    return gt


def torch_vs_blender(folder: Path, space: ControlSpace, u: np.ndarray, tmp: Path) -> float:
    """Largest distance (m) between the torch rig model's vertices and Blender's evaluated mesh (the metric
    CLI, --all) over the poses u (B, C, 6) of `space`."""
    import json

    import torch

    from conftest import run_python
    from rigfit_proto.rig_model import RigModel
    from rigfit_trainer.rig_model import TorchRigModel

    poses = [space.to_pose(x).model_dump(exclude_none=True) for x in u]
    (tmp / "poses.json").write_text(json.dumps(poses))
    run_python(["-m", "rigfit_renderer.metric", folder, tmp / "poses.json", tmp / "v.npz", "--all"], timeout=300)
    with np.load(tmp / "v.npz") as z:
        blender = z["all_vertices"]
    with torch.no_grad():
        got = TorchRigModel(RigModel.load(folder), space)(torch.as_tensor(u)).numpy()
    return float(np.linalg.norm(got - blender, axis=-1).max())


@contextlib.contextmanager
def jaw_open_scene(folder: Path):
    """(registration, space, render, gt) of a registration folder with the jaw-open ground truth, rendering
    through an embedded pool of 2 workers that lives as long as the context."""
    from rigfit_trainer.local_pool import LocalPool

    reg = Registration.load(folder)
    space = ControlSpace(reg)
    gt = jaw_open_gt(reg, space)
    with LocalPool(workers=2) as local, local.client(timeout_s=60) as pool:
        rig = pool.add_rig(folder)

        def render(us):
            return pool.render(rig, space.to_poses(us))

        yield reg, space, render, gt


@contextlib.contextmanager
def neutral_scene(folder: Path, head: bool = True):
    """(registration, space with the head row (`head`; False: none), render, the neutral render, drift(u) -> (N,) px that u moves the
    face's solve points and the head's rigid points from neutral) through an embedded pool of 2 workers that
    lives as long as the context: what a fit of a damaged neutral frame must leave at rest."""
    from rigfit_trainer.local_pool import LocalPool
    from rigfit_trainer.methods.base import RegContext
    from rigfit_trainer.methods.flow_setup import setup_for
    from rigfit_trainer.params import head_row

    reg = Registration.load(folder)
    space = ControlSpace(reg, head=head_row(reg, folder) if head else None)
    with LocalPool(workers=2) as local, local.client(timeout_s=60) as pool:
        rig = pool.add_rig(folder)

        def render(us):
            return pool.render(rig, space.to_poses(us))

        (neutral,) = render([space.neutral()])
        s = setup_for(RegContext.load(folder, reg), space)
        rows = np.union1d(s.solve_rows(0.0), s.rigid)
        at_rest = s.pixels(space.neutral()[None], rows)[0]

        def drift(u: np.ndarray) -> np.ndarray:
            return np.linalg.norm(s.pixels(u[None], rows)[0] - at_rest, axis=1)

        yield reg, space, render, neutral, drift


def fit_ratio(folder: Path, reg, space: ControlSpace, render, gt: np.ndarray):
    """fit(options, init=None) -> (ratio, u): flow with `options` fitted to the render of the GT u `gt`
    (60 renders), and its ratio on the rig model at the solve rows (sum |fit - GT| / sum |neutral - GT|, px)."""
    from rigfit_trainer.methods.base import Budget, RegContext
    from rigfit_trainer.methods.flow_setup import setup_for
    from rigfit_trainer.pipeline import build_method

    (target,) = render([gt])
    s = setup_for(RegContext.load(folder, reg), space)
    rows = s.solve_rows(1e-4)
    at_gt = s.pixels(gt[None], rows)[0]
    away = np.linalg.norm(s.pixels(space.neutral()[None], rows)[0] - at_gt, axis=1).sum()

    def fit(options: dict, init: np.ndarray | None = None) -> tuple[float, np.ndarray]:
        method = build_method("flow", options, RegContext.load(folder, reg))
        u = method.fit(target, space, render, Budget(renders=60), init=init).u
        return float(np.linalg.norm(s.pixels(u[None], rows)[0] - at_gt, axis=1).sum() / away), u

    return fit

