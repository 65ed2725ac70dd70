"""RigPipeline's warm start: a stored result keeps its parameters, so the next frame starts from exactly that u
on every path (the CLI's loop and the daemon's claims), also where the exported pose has lost information
(a shape key saturated by expressiveness > 1); a result without them, or of another space, is read from its
pose. (The same frames through `rigfit fit` and a `rigfit up` job: tests/api/test_up_e2e.py.)"""

import numpy as np

from rigfit_proto.job import parse_options
from rigfit_trainer.fit import FrameFit
from rigfit_trainer.params import ControlSpace
from rigfit_trainer.pipeline import RigPipeline
from test_params import hybrid_registration


def _pipe(expressiveness: float) -> RigPipeline:
    pipe = object.__new__(RigPipeline)  # the warm-start logic needs only the space and the options
    pipe.space = ControlSpace(hybrid_registration())
    pipe.options = parse_options({"expressiveness": expressiveness})
    return pipe


def _fit(u: np.ndarray) -> FrameFit:
    return FrameFit(u, 0.01, 3, "converged", 0.9, [], np.zeros((4, 4, 3), np.uint8))


def test_the_next_frame_starts_from_the_stored_parameters_exactly():
    pipe = _pipe(1.5)
    u = pipe.space.neutral()
    u[2, 0] = 0.9  # Face/A at 0.9: x 1.5 expressiveness saturates the exported key at its slider end
    u[0, 3] = 0.7
    fields = pipe.fields(_fit(u))
    assert fields["shape_keys"]["Face/A"] == 1.0  # the pose lost where the key was
    np.testing.assert_array_equal(pipe.prev_from(fields), u)
    from_pose = pipe.prev_from({k: v for k, v in fields.items() if k != "params"})
    assert abs(from_pose[2, 0] - 0.9) > 0.1  # what the daemon warm-started from before results kept params


def test_params_of_another_space_fall_back_to_the_pose():
    pipe = _pipe(1.0)
    u = pipe.space.neutral()
    u[0, 3] = 0.7
    fields = pipe.fields(_fit(u))
    fields["params"] = [[0.5] * 6]  # a result of a job that fitted one control only
    np.testing.assert_allclose(pipe.prev_from(fields), u, atol=1e-6)
    assert pipe.prev_from(None) is None and pipe.prev_from({"bones": {}}) is None
