"""Method `autoencoder` (thesis 3.5.3-3.5.5): an encoder learns the pose of ONE target frame, a decoder
learns to imitate Blender so that the image loss has a gradient.

    result = Method(seed=0).fit(target, space, render, Budget(renders=300))      # the thesis's loop
    result = Method(**EXTENDED).fit(target, space, render, Budget(iterations=250))  # what works here

Per iteration (one Blender render each):

    T  = prepare(target)                       (1, 1, 256, 256)  fixed for the whole fit
    z2 = Enc.logits(T); t2 = sigmoid(z2)       (1, C*6)          locked axes replaced by u_neutral
    R  = prepare(render(t2))                   (1, 1, 256, 256)  through Blender: NO gradient
    F  = Dec(t2)                               (1, 1, 256, 256)  differentiable stand-in for R
    encoder loss  (sum |T - (F + R)/2|)^2 + sum |t1 - t2| + Upsilon(z2)   (eq. 24-25; t1 = last t2, detached)
    decoder loss  sum (2 (F - R))^2                                        (eq. 22-23)

The encoder loss reaches the encoder only through F (R is a constant), so the encoder moves t2 where the
decoder says the image would get closer to the target; the decoder loss (on the decoder's parameters
only) keeps F close to what Blender really renders for the t2 it has seen. Encoder: Adamax (3.5.5),
with the encoder's gradient norm clipped (the thesis tuned a "maximum gradient norm" but gives no value).
Decoder: Adam (the thesis does not say; Adam is what it started from for the encoder). The thesis gives
no learning rates or norms: lr 2e-3 is Adamax's default, 1e-3 Adam's, max norm 1 a guess (Adamax is
nearly scale-free, so the clip matters little).

Contract (methods/base.py): the input is the (H, W, 3) uint8 target, a ControlSpace, a render function
and a Budget; it returns the BEST parameters seen (lowest pixel_loss of a Blender render against the
target, at the registration's resolution), never the last. One render per iteration (plus the warm-up
renders, if any). Stops on the budget ("budget"; Budget.iterations counts loop iterations, not warm-up),
the stop event ("stopped"), or when the best loss has not improved for `patience` iterations
("converged", off by default). Locked axes (space.free False) are always u_neutral. `init` (C, 6) is the
start pose (default: neutral): the untrained head is biased to it. Deterministic for a given seed
(torch.manual_seed, numpy's default_rng), thread count and render function. torch's thread count is
set to `threads` during fit and restored after. A budget of zero renders returns init with loss inf.

Options: lr (encoder Adamax, 2e-3), decoder_lr (Adam, 1e-3), width (network channel scale, 1.0 =
faithful), preview_every (progress with the current render as preview every N iterations, 10), seed
(0), threads (2), max_grad_norm (encoder, 1.0; None = off), patience (None), z_max (Upsilon's logit
bound, 5.0).

Extensions, NOT in the thesis and off by default. Alone, the decoder only ever sees the encoder's own
slowly moving trajectory, so its slope dF/dt2 (all the encoder learns from) is mostly made up, and the
encoder can lower its loss by moving to where F errs towards 2T - R instead of where R nears T:
  warmup (0): renders of init plus warmup-1 random poses (uniform within +-warmup_spread, 0.5, of init on
    the free axes; render calls of 64, counted in the budget), on which the decoder first takes
    warmup_steps (100) Adam steps of 16 pairs;
  replay (0): that many earlier (t, R) pairs decoded in the same batch as t2 every iteration, so the
    decoder keeps fitting everything it has seen (batch norm normalises over the batch, which is why t2
    is decoded inside it rather than alone);
  residual (False): F = R0 + 2 (Dec(t) - 1/2) with Dec's last layer zeroed, R0 the render of init: the
    decoder starts out exact at init and learns changes (a plain decoder starts at grey 0.5 everywhere
    and needs hundreds of steps to beat a constant image). Without warm-up or exploration it is stuck
    (dF/dt = 0 at the start), so use it with warmup.
EXTENDED is the set that reached ratio2d 0.57 on the sample rig (jaw target, 17 controls free, 506
renders, 68 s on 1 thread); the thesis's loop alone reached 1.02 in 300 renders.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as Fn

from rigfit_trainer.imaging import pixel_loss, prepare
from rigfit_trainer.methods.autoencoder_model import IMAGE, Decoder, Encoder, decoder_loss, encoder_loss
from pydantic import Field

from rigfit_trainer.methods.base import (Budget, FitResult, MethodOptions, Progress, RegContext, RenderFn, Tracker,
                                         WholeInt)
from rigfit_trainer.params import ControlSpace


class Options(MethodOptions):
    """The autoencoder's options (module docstring; docs/contract.md "Job options")."""

    lr: float = Field(2e-3, gt=0)
    decoder_lr: float = Field(1e-3, gt=0)
    width: float = Field(1.0, gt=0)
    preview_every: WholeInt = Field(10, ge=1)
    seed: WholeInt = 0
    threads: WholeInt = Field(2, ge=1)
    max_grad_norm: float | None = 1.0
    patience: WholeInt | None = Field(None, ge=1)
    z_max: float = Field(5.0, gt=0)
    residual: bool = False
    warmup: WholeInt = Field(0, ge=0)
    warmup_spread: float = 0.5
    warmup_steps: WholeInt = Field(100, ge=0)
    replay: WholeInt = Field(0, ge=0)


EXTENDED = {"width": 0.5, "residual": True, "warmup": 256, "warmup_spread": 0.5, "warmup_steps": 100,
            "replay": 7, "lr": 1e-3}  # see the module docstring
WARMUP_BATCH = 16  # decoder pairs per warm-up step
WARMUP_CHUNK = 64  # warm-up poses per render call


def to_net(img: np.ndarray) -> torch.Tensor:
    """(H, W) prepared float32 image -> (1, 1, 256, 256) tensor (area-resized when H, W != 256)."""
    x = torch.from_numpy(np.ascontiguousarray(img, np.float32))[None, None]  # (1, 1, H, W)
    if x.shape[-2:] != (IMAGE, IMAGE):
        x = Fn.interpolate(x, size=(IMAGE, IMAGE), mode="area")
    return x


class Method:
    name = "autoencoder"

    def __init__(self, ctx: RegContext | None = None, **options):
        self.options = Options.parse(options)
        self.history: list[dict] = []  # per iteration: pixel, encoder, decoder, image, step, penalty

    def fit(self, target: np.ndarray, space: ControlSpace, render: RenderFn, budget: Budget,
            init: np.ndarray | None = None, progress: Callable[[Progress], None] | None = None,
            stop: threading.Event | None = None) -> FitResult:
        """Fit one frame; see the module docstring. Raises ValueError for an unbounded budget (no renders,
        seconds or iterations limit, no stop event and no patience: it would never return)."""
        o = self.options
        if (budget.renders is None and budget.seconds is None and budget.iterations is None and stop is None
                and o.patience is None):
            raise ValueError("autoencoder needs a bounded budget, a stop event or patience")
        threads_before = torch.get_num_threads()
        torch.set_num_threads(int(o.threads))
        try:
            return self._fit(target, space, render, budget, init, progress, stop)
        finally:
            torch.set_num_threads(threads_before)

    def _fit(self, target, space, render, budget, init, progress, stop) -> FitResult:
        o = self.options
        tracker = Tracker(render, budget, stop, progress)
        torch.manual_seed(int(o.seed))
        self._rng = np.random.default_rng(int(o.seed))
        C = space.shape[0]
        free = torch.from_numpy(space.free.reshape(1, -1))  # (1, C*6) bool
        u_neutral = torch.from_numpy(space.u_neutral.reshape(1, -1).astype(np.float32))  # (1, C*6)
        u0 = space.neutral() if init is None else np.clip(np.asarray(init, np.float64).reshape(space.shape), 0, 1)
        u0 = np.where(space.free, u0, space.u_neutral)  # (C, 6)

        T_native = prepare(target)  # (H, W) in [0, 1]
        T = to_net(T_native)  # (1, 1, 256, 256)
        enc, dec = Encoder(C, width=o.width), Decoder(C, width=o.width)
        enc.start_at(torch.from_numpy(u0.reshape(-1).astype(np.float32)))
        opt_e = torch.optim.Adamax(enc.parameters(), lr=o.lr)
        opt_d = torch.optim.Adam(dec.parameters(), lr=o.decoder_lr)
        enc_params, dec_params = list(enc.parameters()), list(dec.parameters())
        if o.residual:
            dec.make_residual()
        base = None  # (1, 1, 256, 256) the first render (init's), for the residual decoder
        seen_t: list[torch.Tensor] = []  # (C*6,) each: every rendered encoding
        seen_R: list[torch.Tensor] = []  # (1, 256, 256) each: its prepared render

        def observe(us: list[np.ndarray]) -> tuple[list[np.ndarray], list[float]]:
            """Render us (counted), offer each to the tracker, remember the pairs for the decoder."""
            imgs, losses = tracker.render(us), []
            for u, img in zip(us, imgs):
                R_native = prepare(img)
                losses.append(pixel_loss(R_native, T_native))
                tracker.offer(u, losses[-1])
                seen_t.append(torch.from_numpy(u.reshape(-1).astype(np.float32)))
                seen_R.append(to_net(R_native)[0])
            return imgs, losses

        n_warm = int(o.warmup) if tracker.left() is None else min(int(o.warmup), tracker.left() - 1)
        if n_warm > 0 and tracker.exhausted() is None:
            spread = float(o.warmup_spread)
            us = [u0] + [np.where(space.free, np.clip(u0 + self._rng.uniform(-spread, spread, u0.shape), 0, 1),
                                  space.u_neutral) for _ in range(n_warm - 1)]
            for i in range(0, len(us), WARMUP_CHUNK):  # the pool takes <= 256 poses a batch
                if tracker.exhausted() is not None:
                    break
                observe(us[i:i + WARMUP_CHUNK])
            base = seen_R[0][None] if o.residual else None
            ts, Rs = torch.stack(seen_t), torch.stack(seen_R)  # (N, C*6), (N, 1, 256, 256)
            for _ in range(int(o.warmup_steps)):
                if tracker.exhausted() is not None:
                    break
                idx = torch.from_numpy(self._rng.choice(len(ts), size=min(WARMUP_BATCH, len(ts)), replace=False))
                opt_d.zero_grad(set_to_none=True)
                ld = decoder_loss(dec(ts[idx], base), Rs[idx])
                ld.backward()
                opt_d.step()

        if not seen_t and tracker.exhausted() is None and (tracker.left() is None or tracker.left() > 1):
            observe([u0])  # the start is a candidate too: the fit is never worse than its start
        t1 = None  # (1, C*6) last iteration's encoding, detached
        since_best, stopped = 0, None
        while True:
            stopped = tracker.exhausted()
            if stopped is None and o.patience is not None and since_best >= int(o.patience):
                stopped = "converged"
            if stopped is not None:
                break
            z2 = enc.logits(T)  # (1, C*6)
            t2 = torch.where(free, torch.sigmoid(z2), u_neutral)  # (1, C*6), locked axes neutral
            u = t2.detach().double().numpy().reshape(space.shape)  # (C, 6)
            before = tracker.best_loss
            (img,), (pixel,) = observe([u])  # (H, W, 3) uint8 Blender render, its pixel loss
            since_best = 0 if tracker.best_loss < before else since_best + 1
            R = seen_R[-1][None]  # (1, 1, 256, 256), a constant: no gradient through Blender
            if o.residual and base is None:
                base = R

            k = min(int(o.replay), len(seen_t) - 1)
            if k > 0:  # extension: k earlier pairs decoded in the same batch
                idx = self._rng.choice(len(seen_t) - 1, size=k, replace=False)
                t_all = torch.cat([t2, torch.stack([seen_t[i] for i in idx])])  # (1 + k, C*6)
                R_all = torch.cat([R, torch.stack([seen_R[i] for i in idx])])  # (1 + k, 1, 256, 256)
            else:
                t_all, R_all = t2, R
            F_all = dec(t_all, base)  # (1 + k, 1, 256, 256)
            z_free = torch.where(free, z2, torch.zeros_like(z2))  # Upsilon only on free axes
            le, parts = encoder_loss(T, F_all[:1], R, t2.detach() if t1 is None else t1, t2, z_free, o.z_max)
            ld = decoder_loss(F_all, R_all)
            opt_e.zero_grad(set_to_none=True)
            opt_d.zero_grad(set_to_none=True)
            torch.autograd.backward(le, inputs=enc_params, retain_graph=True)  # reaches the encoder through F
            torch.autograd.backward(ld, inputs=dec_params)  # the decoder learns only from its own loss
            if o.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(enc_params, float(o.max_grad_norm))
            opt_e.step()
            opt_d.step()
            t1 = t2.detach()
            tracker.iterations += 1

            losses = {"pixel": pixel, "encoder": float(le.detach()), "decoder": float(ld.detach()) / len(R_all),
                      **parts}
            self.history.append(losses)
            if tracker.progress is not None and tracker.iterations % int(o.preview_every) == 0:
                tracker.progress(Progress(tracker.iterations, tracker.renders, tracker.best_loss, losses, img))

        result = tracker.result(stopped)
        if result.u is None:  # the budget allowed no render at all
            result.u, result.loss = u0, float("inf")
        return result
