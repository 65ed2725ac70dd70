"""Method `autoencoder` (thesis 3.5.3-3.5.5): the networks' shapes and Table 3.2 arithmetic, the losses,
the base.py contract (budget, stop, progress, best-so-far) against a FAKE renderer, and one real fit of
the sample rig through the embedded render pool."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import subprocess_env

from rigfit_trainer.imaging import pixel_loss, prepare
from rigfit_trainer.methods.autoencoder import EXTENDED, Method
from rigfit_trainer.methods.autoencoder_model import Decoder, Encoder, decoder_loss, encoder_loss
from rigfit_trainer.methods.base import Budget, Progress
from rigfit_trainer.params import ControlSpace

REPO = Path(__file__).resolve().parents[2]
FAST = {"width": 0.25, "threads": 1}  # small networks: the contract tests are about the loop, not quality


def fake_space(controls: int = 3, locked: tuple[tuple[int, int], ...] = ()) -> ControlSpace:
    """A ControlSpace without a registration: symmetric ranges (u_neutral 0.5), `locked` (c, axis) not free."""
    s = ControlSpace.__new__(ControlSpace)
    s.names = [f"bone{i}" for i in range(controls)]
    s.lo, s.hi = np.full((controls, 6), -1.0), np.full((controls, 6), 1.0)
    for c, a in locked:
        s.lo[c, a] = s.hi[c, a] = 0.0
    s.free = s.hi > s.lo
    s.u_neutral = np.where(s.free, -s.lo / np.where(s.free, s.hi - s.lo, 1.0), 0.5)
    return s


class FakeRender:
    """A documented stand-in for Blender: a deterministic, cheap render function of u (C, 6).

    Control c draws a grey disc on a black (size, size) RGB image: centre x from u[c, 3], y from u[c, 4],
    radius from u[c, 0]; other axes have no effect. It records every u it was given, each call's batch size
    and each image's pixel loss against `target` (when set), so tests can check the method's bookkeeping.
    """

    def __init__(self, size: int = 256, delay_s: float = 0.0):
        self.size, self.delay_s = size, delay_s
        self.calls, self.seen, self.losses, self.batches = 0, [], [], []
        self.target: np.ndarray | None = None

    def image(self, u: np.ndarray) -> np.ndarray:
        n = self.size
        yy, xx = np.mgrid[0:n, 0:n] / n
        img = np.zeros((n, n), np.float32)
        for c in range(u.shape[0]):
            cx, cy, r = 0.2 + 0.6 * u[c, 3], 0.2 + 0.6 * u[c, 4], 0.05 + 0.1 * u[c, 0]
            img = np.maximum(img, (((xx - cx) ** 2 + (yy - cy) ** 2) < r * r) * (0.4 + 0.2 * c))
        return np.repeat((img * 255).astype(np.uint8)[:, :, None], 3, axis=2)

    def __call__(self, us: list[np.ndarray]) -> list[np.ndarray]:
        self.calls += 1
        self.batches.append(len(us))
        if self.delay_s:
            time.sleep(self.delay_s)
        imgs = [self.image(np.asarray(u)) for u in us]
        self.seen += [np.array(u) for u in us]
        if self.target is not None:
            self.losses += [pixel_loss(prepare(i), prepare(self.target)) for i in imgs]
        return imgs


def fake_problem(size: int = 256, controls: int = 3):
    space, render = fake_space(controls), FakeRender(size)
    truth = space.neutral()
    truth[:, 3] = 0.8
    render.target = render.image(truth)
    return space, render, render.target


# --- the networks ------------------------------------------------------------------------------------------

def test_encoder_and_decoder_shapes():
    enc, dec = Encoder(controls=3), Decoder(controls=3)
    x = torch.rand(2, 1, 256, 256)
    t = enc(x)
    assert t.shape == (2, 18) and float(t.detach().min()) > 0 and float(t.detach().max()) < 1
    assert enc.logits(x).shape == (2, 18)
    img = dec(t)
    assert img.shape == (2, 1, 256, 256) and float(img.detach().min()) >= 0 and float(img.detach().max()) <= 1


def test_encoder_channel_arithmetic_is_table_3_2():
    enc = Encoder(controls=17)
    assert enc.growth == 4
    assert enc.block_channels == [(64, 80), (40, 72), (36, 100), (50, 98)]  # blocks of 4, 8, 16, 12 layers
    assert [len(b) for b in enc.features if b.__class__.__name__ == "DenseBlock"] == [4, 8, 16, 12]
    assert enc.features_out == 98 and enc.head.in_features == 98 and enc.head.out_features == 17 * 6
    first = enc.stem[0]
    assert (first.kernel_size, first.stride, first.padding) == ((7, 7), (2, 2), (3, 3))
    pool = enc.stem[3]
    assert (pool.kernel_size, pool.stride, pool.padding) == (3, 2, 1)
    sizes = []
    hooks = [m.register_forward_hook(lambda m, i, o: sizes.append(tuple(o.shape[1:])))
             for m in enc.features if m.__class__.__name__ in ("DenseBlock", "Transition")]
    enc(torch.rand(1, 1, 256, 256))
    for h in hooks:
        h.remove()
    assert sizes == [(80, 64, 64), (40, 32, 32), (72, 32, 32), (36, 16, 16), (100, 16, 16), (50, 8, 8), (98, 8, 8)]


def test_decoder_is_seven_transposed_convolutions_up_to_256():
    dec = Decoder(controls=17)
    convs = [m for m in dec.net if isinstance(m, torch.nn.ConvTranspose2d)]
    assert len(convs) == 7
    assert (convs[0].kernel_size, convs[0].stride, convs[0].padding) == ((4, 4), (1, 1), (0, 0))
    assert all((c.kernel_size, c.stride, c.padding) == ((4, 4), (2, 2), (1, 1)) for c in convs[1:])
    sizes = []
    hooks = [c.register_forward_hook(lambda m, i, o: sizes.append(o.shape[-1])) for c in convs]
    dec(torch.rand(1, 102))
    for h in hooks:
        h.remove()
    assert sizes == [4, 8, 16, 32, 64, 128, 256]
    assert convs[0].in_channels == 102 and convs[-1].out_channels == 1


def test_width_shrinks_both_networks():
    small, full = Encoder(3, width=0.5), Encoder(3)
    assert small.growth == 2 and small.block_channels[0] == (32, 40)
    assert sum(p.numel() for p in small.parameters()) < sum(p.numel() for p in full.parameters())
    assert Decoder(3, width=0.5)(torch.rand(1, 18)).shape == (1, 1, 256, 256)


def test_losses_are_the_thesis_equations():
    T, Fi, R = torch.full((1, 1, 4, 4), 0.5), torch.full((1, 1, 4, 4), 0.25), torch.full((1, 1, 4, 4), 0.75)
    R[0, 0, 0, 0] = 0.25
    t1, t2 = torch.tensor([[0.5, 0.5]]), torch.tensor([[0.75, 0.5]])
    z = torch.tensor([[6.0, -7.0]])
    loss, parts = encoder_loss(T, Fi, R, t1, t2, z, z_max=5.0)
    image = 0.25  # only the one pixel where (F + R)/2 = 0.25 differs from T = 0.5
    assert parts == pytest.approx({"image": image, "step": 0.25, "penalty": 1.0 + 2.0})
    assert float(loss) == pytest.approx(image ** 2 + 0.25 + 3.0)
    assert float(decoder_loss(Fi, R)) == pytest.approx(15 * (2 * 0.5) ** 2)


def test_encoder_gradient_reaches_only_through_the_decoder_image():
    """R is Blender's image (a constant): with F detached, the image term gives t2 no gradient."""
    # T above (F + R)/2 everywhere, so the signs of |T - (F + R)/2| agree and cannot cancel in the gradient
    gen = torch.Generator().manual_seed(0)
    R = torch.rand(1, 1, 8, 8, generator=gen)
    T = R / 2 + 0.5 + torch.rand(1, 1, 8, 8, generator=gen)
    t2 = torch.full((1, 4), 0.5, requires_grad=True)
    Fi = t2.sum() * torch.ones(1, 1, 8, 8) / 8
    loss, _ = encoder_loss(T, Fi, R, t2.detach(), t2)
    (g,) = torch.autograd.grad(loss, t2)
    assert float(g.abs().sum()) > 0
    loss, _ = encoder_loss(T, Fi.detach(), R, t2.detach() + 0.1, t2)
    (g,) = torch.autograd.grad(loss, t2)
    assert torch.allclose(g.abs(), torch.ones(1, 4))  # only sum |t1 - t2| is left


def test_one_decoder_step_reduces_the_decoder_loss_on_a_fixed_pair():
    torch.manual_seed(0)
    dec = Decoder(controls=3)
    opt = torch.optim.Adam(dec.parameters(), lr=1e-3)
    t, R = torch.rand(1, 18), torch.rand(1, 1, 256, 256)
    before = decoder_loss(dec(t), R)
    opt.zero_grad()
    before.backward()
    opt.step()
    with torch.no_grad():
        after = decoder_loss(dec(t), R)
    assert float(after) < float(before.detach())


# --- the method against the fake renderer ----------------------------------------------------------------

def test_unknown_or_bad_options_are_refused():
    with pytest.raises(ValueError, match="unknown option"):
        Method(learning_rate=1.0)
    with pytest.raises(ValueError):
        Method(lr=0)
    space, render, target = fake_problem()
    with pytest.raises(ValueError, match="bounded budget"):
        Method(**FAST).fit(target, space, render, Budget())


def test_render_budget_is_exact_and_the_best_render_is_returned():
    space, render, target = fake_problem()
    res = Method(**FAST).fit(target, space, render, Budget(renders=7))
    assert res.stopped == "budget" and res.renders == 7 and res.iterations == 6
    assert render.calls == 7 and len(render.seen) == 7  # the start, then one image per iteration
    assert np.array_equal(render.seen[0], space.neutral())  # the start is a candidate
    assert res.u.shape == (3, 6)
    assert res.loss == pytest.approx(min(render.losses))
    assert res.loss == pytest.approx(pixel_loss(prepare(render.image(res.u)), prepare(target)))
    assert res.seconds > 0


def test_iteration_and_time_budgets_and_the_stop_event():
    space, render, target = fake_problem()
    assert Method(**FAST).fit(target, space, render, Budget(iterations=3)).iterations == 3
    slow = FakeRender(delay_s=0.05)
    t0 = time.monotonic()
    res = Method(**FAST).fit(target, space, slow, Budget(seconds=0.5))
    assert res.stopped == "budget" and res.renders >= 1 and time.monotonic() - t0 < 5

    stop, seen = threading.Event(), []

    def progress(p: Progress) -> None:
        seen.append(p)
        if p.iteration == 3:
            stop.set()

    res = Method(preview_every=1, **FAST).fit(target, space, FakeRender(), Budget(renders=100), progress=progress,
                                              stop=stop)
    assert res.stopped == "stopped" and res.iterations == 3 and [p.iteration for p in seen] == [1, 2, 3]
    assert seen[-1].preview.shape == (256, 256, 3) and seen[-1].renders == 4  # the start + 3 iterations
    assert {"pixel", "encoder", "decoder", "image", "step", "penalty"} <= set(seen[-1].losses)


def test_progress_every_n_iterations():
    space, render, target = fake_problem()
    seen = []
    Method(preview_every=4, **FAST).fit(target, space, render, Budget(iterations=9), progress=seen.append)
    assert [p.iteration for p in seen] == [4, 8]


def test_locked_axes_stay_neutral_and_init_is_the_first_pose():
    space = fake_space(2, locked=((0, 1), (1, 5)))
    render = FakeRender()
    init = np.full((2, 6), 0.3)
    target = render.image(np.full((2, 6), 0.7))
    Method(**FAST).fit(target, space, render, Budget(renders=5), init=init)
    for u in render.seen:
        assert u[0, 1] == 0.5 and u[1, 5] == 0.5
    first = render.seen[0]
    assert np.allclose(first[space.free], 0.3, atol=0.05)  # the untrained head starts at init


def test_deterministic_for_a_seed():
    space, _, target = fake_problem()
    a, b, c = FakeRender(), FakeRender(), FakeRender()
    ra = Method(seed=3, **FAST).fit(target, space, a, Budget(renders=4))
    rb = Method(seed=3, **FAST).fit(target, space, b, Budget(renders=4))
    Method(seed=4, **FAST).fit(target, space, c, Budget(renders=4))
    assert np.array_equal(ra.u, rb.u) and all(np.array_equal(x, y) for x, y in zip(a.seen, b.seen))
    assert not np.array_equal(a.seen[1], c.seen[1])


def test_zero_budget_and_other_resolutions():
    space, render, target = fake_problem()
    res = Method(**FAST).fit(target, space, render, Budget(renders=0))
    assert res.renders == 0 and render.calls == 0 and np.array_equal(res.u, space.neutral())
    space, render, target = fake_problem(size=96)  # resized to the networks' 256 x 256 and back
    res = Method(**FAST).fit(target, space, render, Budget(renders=3))
    assert res.renders == 3 and res.loss == pytest.approx(min(render.losses))


def test_warmup_renders_count_against_the_budget():
    space, render, target = fake_problem()
    res = Method(warmup=6, warmup_steps=2, replay=3, **FAST).fit(target, space, render, Budget(renders=10))
    assert res.renders == 10 and res.iterations == 4 and render.batches == [6, 1, 1, 1, 1]
    assert res.loss == pytest.approx(min(render.losses))  # warm-up renders count as candidates too
    space, render, target = fake_problem()
    res = Method(warmup=70, warmup_steps=0, **FAST).fit(target, space, render, Budget(renders=72))
    assert render.batches == [64, 6, 1, 1]  # the pool takes <= 256 poses a batch: warm-up calls of 64


def test_residual_decoder_starts_at_the_first_render():
    dec = Decoder(controls=3, width=0.25)
    dec.make_residual()
    base = torch.rand(1, 1, 256, 256)
    assert torch.equal(dec(torch.rand(2, 18), base), base.expand(2, 1, 256, 256))
    space, render, target = fake_problem()
    res = Method(residual=True, warmup=4, warmup_steps=3, replay=2, **FAST).fit(target, space, render,
                                                                             Budget(iterations=3))
    assert res.renders == 4 + 3 and res.iterations == 3


def test_threads_are_restored():
    before = torch.get_num_threads()
    space, render, target = fake_problem()
    Method(width=0.25, threads=1).fit(target, space, render, Budget(renders=1))
    assert torch.get_num_threads() == before


# --- a real fit: the sample rig through the embedded render pool ---------------------------------------------
needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")
METRIC = REPO / "services" / "renderer" / "rigfit_renderer" / "metric.py"


@pytest.fixture(scope="module")
def sample(registered):
    """(folder, space, render, target, truth, neutral_loss): the jaw opened near the top of its range
    (rotation X at u = 0.9 of [-20, 20] degrees), all 17 controls free; one pool for the module."""
    from rigfit_proto.registration import Registration
    from rigfit_trainer.local_pool import LocalPool

    folder = registered("sample")
    space = ControlSpace(Registration.load(folder))
    truth = space.neutral()
    truth[space.names.index("jaw"), 3] = 0.9
    with LocalPool(workers=2) as local, local.client(timeout_s=60) as pool:
        rig = pool.add_rig(folder)

        def render(us):
            return pool.render(rig, space.to_poses(us))

        target, neutral = render([truth, space.neutral()])
        yield folder, space, render, target, truth, pixel_loss(prepare(neutral), prepare(target))


def fit_and_check(sample, options: dict, iterations: int, beat_neutral: bool = True):
    folder, space, render, target, truth, neutral_loss = sample
    res = Method(seed=0, threads=1, **options).fit(target, space, render, Budget(renders=2000, iterations=iterations))
    again = pixel_loss(prepare(render([res.u])[0]), prepare(target))
    jaw = space.names.index("jaw")
    line = (f"{res.iterations} iterations, {res.renders} renders, {res.seconds:.1f} s, loss {res.loss:.5f} "
            f"(neutral {neutral_loss:.5f}), jaw rot X u {res.u[jaw, 3]:.3f} (truth 0.9)")
    assert res.renders <= 2000 and res.iterations == iterations and res.stopped == "budget"
    assert again == pytest.approx(res.loss, abs=1e-6)  # the reported loss is that of the returned pose
    assert res.loss < neutral_loss if beat_neutral else res.loss <= neutral_loss, line
    return res, line


@needs_bpy
def test_thesis_loop_on_the_sample_rig_is_never_worse_than_its_start(sample):
    """The faithful loop: its start (neutral) is rendered and offered first, so its best pose is never worse
    than neutral; whether 30 iterations beat it is a coin toss (4% better on Workbench frames, 0.3% worse
    on offscreen ones before the start was offered: docs/fitting.md)."""
    res, line = fit_and_check(sample, {}, iterations=30, beat_neutral=False)
    print(f"autoencoder (thesis loop): {line}")
    assert res.renders == 31  # the start, then one render per iteration


@needs_bpy
def test_extended_fit_of_the_sample_rig_jaw(sample, tmp_path):
    """EXTENDED (warm-up, replay, residual decoder): ratio2d below 0.8 (measured 0.57), about 70 s."""
    folder, space, render, target, truth, neutral_loss = sample
    res, line = fit_and_check(sample, EXTENDED, iterations=250)
    print(f"autoencoder (EXTENDED): {line}")
    assert res.renders == 256 + 250
    if not METRIC.is_file():
        pytest.skip("ratio2d not checked: services/renderer/rigfit_renderer/metric.py does not exist yet")
    from rigfit_renderer.metric import ratios_from_npz

    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps([p.model_dump(mode="json", exclude_none=True)
                                 for p in space.to_poses([space.neutral(), truth, res.u])]))
    out = tmp_path / "metric.npz"
    proc = subprocess.run([sys.executable, "-m", "rigfit_renderer.metric", str(folder), str(poses), str(out)],
                          capture_output=True, text=True, timeout=180, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = ratios_from_npz(out, fit=2, gt=1, neutral=0)
    print(f"ratio2d {m['ratio2d']:.3f}, ratio3d {m['ratio3d']:.3f}")
    assert m["ratio2d"] < 0.8, m
