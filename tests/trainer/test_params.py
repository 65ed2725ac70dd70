"""ControlSpace: unit parameters <-> absolute channels, both ways (the warm start of a trainer reads poses back)."""

import numpy as np

from rigfit_proto.registration import Registration
from rigfit_trainer.params import ControlSpace, euler_xyz_to_quat, quat_to_euler_xyz


def test_euler_quaternion_round_trip():
    rng = np.random.default_rng(3)
    deg = rng.uniform(-80, 80, size=(200, 3))
    np.testing.assert_allclose(quat_to_euler_xyz(euler_xyz_to_quat(deg)), deg, atol=1e-9)


def test_from_pose_inverts_to_pose(registered):
    space = ControlSpace(Registration.load(registered("sample")))
    rng = np.random.default_rng(7)
    for expressiveness in (1.0, 0.5):
        u = np.where(space.free, rng.uniform(0, 1, space.shape), space.neutral())
        pose = space.to_pose(u, expressiveness)
        bones = {b: ch.model_dump(exclude_none=True) for b, ch in pose.bones.items()}
        np.testing.assert_allclose(space.from_pose(bones, expressiveness), u, atol=1e-9)
    assert np.array_equal(space.from_pose({}), space.neutral())  # missing bones stay neutral
