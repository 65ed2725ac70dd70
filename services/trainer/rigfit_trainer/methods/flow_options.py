"""Method flow's options: one frozen model with the defaults and bounds of docs/contract.md ("Job options"),
parsed once when the method is built (MethodOptions.parse: unknown names and bad values are one-line
ValueErrors). What each option does: rigfit_trainer.methods.flow's docstring; the measurements behind the
defaults: docs/fitting.md ("flow").

Lengths in pixels (PIXEL_OPTIONS) are pixels of a REFERENCE_PX-pixel frame, the default registration's; a fit
at another resolution uses `at_resolution`'s copy, so one option means the same share of the frame at any
resolution (`prior`, per px^2 of residual, by the square).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from rigfit_trainer.methods.base import MethodOptions, WholeInt

PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}  # cv2.DISOPTICAL_FLOW_PRESET_*
REFERENCE_PX = 256  # the frame size (larger side) that the pixel options are given in
PIXEL_OPTIONS = ("huber", "blur", "fb_tol", "vis_cell", "tensor_sigma", "stab_min_px", "frame_tol", "control_min_px")


class FlowOptions(MethodOptions):
    """Flow's tuning (module docstring)."""

    passes: WholeInt = Field(8, ge=1)  # flow + solve + render rounds at most
    lm_iters: WholeInt = Field(30, ge=1)  # Levenberg-Marquardt iterations per solve on the rig model (no renders)
    huber: float = Field(1.0, gt=0)  # px: robust loss threshold on the 2D reprojection residual
    prior: float = Field(3e-2, ge=0)  # px^2 per unit u^2: pull of each free parameter toward the start point
    blur: float = Field(1.5, ge=0)  # Gaussian sigma (px) before flow; 0: none
    dis_preset: Literal["ultrafast", "fast", "medium"] = "medium"  # OpenCV DIS preset (PRESETS)
    full_flow: Literal["never", "cold", "always"] = "never"  # DIS to full resolution: never, from a cold start, always
    fb_tol: float | None = Field(1.5, ge=0)  # px: forward-backward flow consistency tolerance (0 or None: no check)
    vis_cell: float = Field(3, gt=0)  # px: z-buffer cell size for vertex visibility
    vis_depth: float = Field(0.02, gt=0)  # face heights: depth tolerance behind the frontmost vertex of a cell block
    face_tol: float = Field(1e-4, ge=0)  # face heights: a vertex that a free axis moves by more is a face vertex
    min_gain: float = Field(0.0, ge=0)  # an accepted pass lowering the pixel loss by less (a fraction) ends the fit
    warm_min_gain: float = Field(0.02, ge=0)  # the same for a fit that starts away from neutral
    min_step: float = Field(1e-3, ge=0)  # a solve moving no parameter by more than this ends the fit ("converged")
    fd_step: float = Field(1e-4, gt=0)  # finite-difference step in u
    jac_reuse: float = Field(0.15, ge=0)  # warm starts: reuse the Jacobian within this max |du| (0: fresh each pass)
    max_points: WholeInt = Field(1500, ge=3)  # correspondences per solve at most (an even subsample of the valid ones)
    aperture: float = Field(1.0, ge=0)  # structure-tensor weighting of the residual (x its median trace); 0: plain
    tensor_sigma: float = Field(2.0, ge=0)  # px: structure tensor window
    stab_min_px: float = 0.5  # px: a stabilisation that moves the face by less is noise (kept as it was)
    control_min_px: float = Field(0.5, ge=0)  # px: from a cold start, a row moving no solve vertex by more is held
    similarity: float = 1  # > 0: solve a 2D similarity of the whole image beside the controls; 0: none
    head_sim_prior: float = Field(3e-3, ge=0)  # per px^2: the similarity's pull to 0, solved jointly with a head row
    frame_agree: float = Field(0.6, ge=0)  # share of points agreeing on one shift for it to be the frame's (0: off)
    frame_tol: float = Field(0.75, ge=0)  # px: a point agrees with a shift when its flow is this close to it
    keep_start: float = Field(0.0, ge=0)  # from neutral: a fit explaining less than this share more: the start
    prealign: float = Field(0.5, ge=0)  # below this share of visible solve points with a usable flow: align first

    def at_resolution(self, size: float) -> FlowOptions:
        """These options for a frame whose larger side is `size` pixels (module docstring); self at REFERENCE_PX."""
        k = float(size) / REFERENCE_PX
        if k == 1.0:
            return self
        scaled = {n: getattr(self, n) * k for n in PIXEL_OPTIONS if getattr(self, n) is not None}
        return self.model_copy(update={**scaled, "prior": self.prior * k * k})

    def full(self, warm: bool) -> bool:
        """Whether DIS runs to full resolution for a fit from a warm start (`warm`) or a cold one (`full_flow`)."""
        return self.full_flow == "always" or (self.full_flow == "cold" and not warm)

    @property
    def preset(self) -> int:
        """The cv2 DIS preset number of `dis_preset`."""
        return PRESETS[self.dis_preset]
