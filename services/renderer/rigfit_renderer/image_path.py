"""Which image path a registration records: the offscreen draw where it agrees with Workbench, else Workbench.

`choose(engine, reg, renderer)` runs on the loaded registration scene before neutral.png is written.
renderer "workbench" keeps Workbench; "auto" draws the neutral frame both ways and takes the offscreen path
when the frames agree (AGREE: mean and share of clearly different pixels), recording the comparison in
registration.json `render.offscreen_check`. Once recorded, `render` never changes within the registration.
"""

from __future__ import annotations

import logging

from rigfit_proto.registration import OFFSCREEN, WORKBENCH, Registration

from .engine import BlenderEngine
from .errors import RegistrationError

RENDERERS = ("auto", "workbench")
AGREE_MAD = 1.5  # 8-bit levels: mean absolute difference over the frame at most
AGREE_SHARE = 0.01  # share of pixels more than 16 levels off at most

log = logging.getLogger("rigfit.renderer")


def choose(engine: BlenderEngine, reg: Registration, renderer: str = "auto") -> None:
    """Set reg.render.engine (and offscreen_check) and put the engine on that path."""
    if renderer not in RENDERERS:
        raise RegistrationError(f"--renderer must be one of {', '.join(RENDERERS)}, not {renderer!r}")
    reg.render.engine, reg.render.offscreen_check = WORKBENCH, None
    if renderer == "workbench":
        engine.use_workbench()
        return
    check = engine.compare_offscreen()
    if check is None:
        return
    reg.render.offscreen_check = check
    if check.mad <= AGREE_MAD and check.share_over_16 <= AGREE_SHARE:
        reg.render.engine = OFFSCREEN
    else:
        log.warning("offscreen frame differs from Workbench (mean %.2f levels, %.2f%% of pixels over 16): "
                    "rendering with Workbench", check.mad, 100 * check.share_over_16)
        engine.use_workbench()
    engine.registration.render = reg.render
