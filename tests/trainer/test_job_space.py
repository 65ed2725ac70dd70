"""fit.job_space: the control space of a job (rigfit fit, the trainer daemon, rigfit prepare) takes the rig's
own shape-key neutral values from rig_model.npz, so "neutral" renders the rig as its file left it."""
import numpy as np

from rigfit_trainer.fit import job_space
from rigfit_trainer.options import parse_options
from test_params import hybrid_registration


def test_key_neutrals_come_from_the_rig_model(tmp_path):
    reg = hybrid_registration()
    np.savez(tmp_path / "rig_model.npz", key_names=np.array(["Face/A", "Face/B", "Body/C"]),
             key_neutral=np.array([0.3, -0.25, 0.0]))
    space = job_space(reg, tmp_path, parse_options('{"head_motion": false}'))
    np.testing.assert_allclose(space.key_neutral, [0.3, -0.25, 0.0])
    pose = space.to_pose(space.neutral())
    assert pose.shape_keys["Face/A"] == 0.3 and pose.shape_keys["Face/B"] == -0.25
    # the key rows still span the registered slider ranges
    u = space.neutral()
    u[space.names.index("Face/A"), 0] = 1.0
    assert space.to_pose(u).shape_keys["Face/A"] == 1.0


def test_no_rig_model_means_zero_and_no_head(tmp_path):
    reg = hybrid_registration()
    space = job_space(reg, tmp_path, parse_options(None))  # head_motion on, but no rig model: no head row
    np.testing.assert_array_equal(space.key_neutral, [0.0, 0.0, 0.0])
    assert getattr(space, "head_row", None) is None and space.names[-1] == "Body/C"
