"""`rigfit prepare REG_DIR [--renders N] [--seconds S] [--workers N | --broker ADDR]`: the per-rig preparation
of the fast fit. Trains the start encoder (rigfit_trainer.start_encoder) on renders of random
poses through the embedded pool or an existing one and writes REG_DIR/start_encoder.pt; `rigfit fit` and the
gateway's trainers then use it by themselves (its prediction for each frame is a candidate start). Prints a
JSON summary (renders, seconds of rendering and training, held-out loss). Needs a registration folder: the
encoder belongs to it (a re-registered rig makes it stale, and it is ignored). It is trained for the space
of a default fit (all facial controls, shape keys, the head row of head_motion): a job fitting another
space (the `bones` option, head_motion false) finds it stale and starts without it.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

from rigfit_proto.errors import RigfitError
from rigfit_proto.job import parse_options
from rigfit_proto.registration import FILENAME

from .cli_fit import open_pool
from .fit import pool_render
from .pipeline import rig_space


def run_prepare(reg_dir: str, *, renders: int = 2000, seconds: float = 60.0, workers: int = 2,
                broker: str | None = None, curve_dir: str | None = None, seed: int = 0) -> int:
    folder = Path(reg_dir)
    if not (folder / FILENAME).is_file():
        raise RigfitError(f"{folder} is not a registration folder (no {FILENAME}): run `rigfit register` first")
    if renders < 1 or seconds <= 0:
        raise RigfitError("--renders must be at least 1 and --seconds above 0")
    _, space = rig_space(folder, parse_options(None))  # the space a default fit's RigPipeline uses
    if space.dim == 0:
        raise RigfitError("the registration has no free facial control or shape key to prepare for")
    from .start_encoder import prepare

    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        pool = open_pool(stack, workers=workers, broker=broker, curve_dir=curve_dir)
        render = pool_render(pool, pool.add_rig(folder), space, spread=workers)  # long lists over all workers
        enc = prepare(folder, space, render, renders=renders, seconds=seconds, seed=seed)
    print(json.dumps({"start_encoder": str(folder / "start_encoder.pt"), "seconds": round(time.monotonic() - t0, 1),
                      **{k: v for k, v in enc.meta.items() if isinstance(v, (int, float, str))}}, indent=1))
    return 0
