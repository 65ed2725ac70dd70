"""Helper for test_channel_model_blender.py (runs in its own process): load a registration folder through the
render engine and compare its channel_model.npz with Blender's evaluated mesh, printing RESULT {json}:
  sampled: max |model - Blender| (metres) over the sample deltas of the first N_CHANNELS channels (where the
           quadratic kind interpolates Blender exactly),
  heldout: max and mean |model - Blender| over the model's rows on a few random poses of another seed,
  neutral: max |model - Blender| at the neutral pose.

Usage: python channel_model_script.py REG_DIR
"""

import json
import sys

import numpy as np

from rigfit_proto.channel_model import ChannelModel, sample_points
from rigfit_renderer import channel_model_fit as cmf
from rigfit_renderer.engine import BlenderEngine
from rigfit_renderer.rigdata import evaluated_positions

N_CHANNELS = 12


def main(reg_dir: str) -> None:
    reg = BlenderEngine().load(reg_dir)
    model = ChannelModel.load(reg_dir)
    meshes = list(reg.skinned_meshes)
    poser = cmf._Poser(reg)
    ranges = {(r, a): (lo, hi) for r, a, lo, hi in cmf.channels(reg, poser)}
    poser.set({})
    neutral = float(np.abs(evaluated_positions(meshes) - model.evaluate()).max())
    sampled = 0.0
    for c in model.channels[:N_CHANNELS]:
        for d in sample_points(*ranges[c]):
            poser.set({c: d})
            err = np.linalg.norm(evaluated_positions(meshes) - model.evaluate({c: d}), axis=1)
            sampled = max(sampled, float(err.max()))
    cmf.HELDOUT_SEED, cmf.HELDOUT_POSES = 7, 3
    errs = []
    for d in cmf._heldout_deltas(reg, poser):
        poser.set(d)
        errs.append(np.linalg.norm(evaluated_positions(meshes) - model.evaluate(d), axis=1)[model.rows])
    poser.restore()
    errs = np.stack(errs)
    print("RESULT " + json.dumps({"kind": model.kind, "channels": len(model.channels), "rows": len(model.rows),
                                  "neutral": neutral, "sampled": sampled, "heldout_max": float(errs.max()),
                                  "heldout_mean": float(errs.mean())}))


if __name__ == "__main__":
    main(sys.argv[1])
