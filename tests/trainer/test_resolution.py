"""A registration at another resolution fits like the default one (methods/flow_options.py `at_resolution`).

rocketbox_f01 (bundled; a small face in its frame, a skin pattern) registered at 256 and the same registration
at 512 pixels (registration.json's camera with resolution 512 x 512: what `rigfit register --resolution 512`
makes, the framing being resolution-free; the image path stays the one chosen at 256). The target: the jaw
turned 9.5 degrees with the head moved, as the zoo's `jaw-medium` GT. Flow's pixel options were fixed pixels:
at 512 the fit returned the start with a wrong head (ratio2d 0.39 against 0.015 at 256); now both are below
0.05.
"""

from __future__ import annotations

import importlib.util
import json
import shutil

import pytest

from conftest import run_python
from rigfit_proto.pose import BoneChannels, Pose
from rigfit_proto.registration import Registration
from rigfit_trainer.methods import flow
from rigfit_trainer.methods.base import Budget, RegContext
from rigfit_trainer.params import ControlSpace, head_row

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")

JAW, HEAD = "Bip01 MJaw", "Bip01 Head"
GT = Pose(bones={JAW: BoneChannels(rotation_quaternion=(0.99660, 0.0, 0.0, 0.08243)),
                 HEAD: BoneChannels(location=(-3.27, 0.0, -1.46), rotation_quaternion=(0.99843, 0.00209, 0.04900,
                                                                                      -0.02691))})


def at_resolution(folder, out, size: int):
    """A copy of a registration folder whose camera renders size x size pixels."""
    shutil.copytree(folder, out)
    doc = json.loads((out / "registration.json").read_text())
    doc["camera"]["resolution"] = [size, size]
    (out / "registration.json").write_text(json.dumps(doc))
    return out


def fit_ratio(folder, tmp) -> float:
    from rigfit_renderer.metric import ratios_from_npz
    from rigfit_trainer.local_pool import LocalPool

    reg = Registration.load(folder)
    space = ControlSpace(reg, head=head_row(reg, folder))
    with LocalPool(workers=2) as local, local.client(timeout_s=120) as pool:
        rig = pool.add_rig(folder)
        (target,) = pool.render(rig, [GT])
        res = flow.Method(RegContext.load(folder)).fit(target, space, lambda us: pool.render(rig, space.to_poses(us)),
                                                       Budget(renders=60))
    poses = tmp / "poses.json"
    poses.write_text(json.dumps([p.model_dump(mode="json", exclude_none=True)
                                 for p in (Pose(), GT, space.to_pose(res.u))]))
    run_python(["-m", "rigfit_renderer.metric", folder, poses, tmp / "faces.npz"], timeout=300)
    return float(ratios_from_npz(tmp / "faces.npz", fit=2, gt=1, neutral=0)["ratio2d"])


@needs_bpy
def test_a_512_pixel_registration_fits_as_the_256_one(registered, tmp_path):
    folder = registered("rocketbox_f01")
    assert Registration.load(folder).camera.resolution == (256, 256)
    ratios = {}
    for size in (256, 512):
        work = tmp_path / str(size)
        work.mkdir()
        ratios[size] = fit_ratio(folder if size == 256 else at_resolution(folder, work / "reg", size), work)
    print(f"ratio2d by resolution: {ratios}")
    assert ratios[256] < 0.05 and ratios[512] < 0.05, ratios
