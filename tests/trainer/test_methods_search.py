"""The search baselines (methods/approximator.py, methods/cmaes.py).

(a) Unit tests against a FAKE render function (no Blender): a small fake registration (3 controls, 9 free
    axes, one asymmetric range) and a synthetic image in which every free axis k scales its own Gaussian blob
    linearly in u_k. The pixel loss is then (nearly) a separable, convex function of u with a KNOWN optimum:
    the target's u*. Checked: the optimum is found, the renders budget holds, the best-so-far comes back on
    stop, seeded determinism, locked axes untouched, impact-tree order, shape-key rows searched after the
    bones, unknown options refused.
(b) One real test per method on the sample rig through LocalPool(workers=2): target = the jaw opened to 80% of
    its rotation range about local X, ALL controls free; the fit must beat neutral's pixel loss clearly and
    reach a ratio2d (rigfit_renderer.metric) below 0.4 (approximator) / 0.8 (cmaes).
(Shape keys on a real rig: tests/trainer/test_fit_shape_keys.py.)
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
import threading
import time

import cv2
import numpy as np
import pytest

from conftest import run_python
from rigfit_proto.registration import ImpactNode, Registration
from rigfit_trainer.imaging import pixel_loss, prepare
from rigfit_trainer.methods import approximator, cmaes
from rigfit_trainer.methods.base import Budget, RegContext
from rigfit_trainer.params import ControlSpace
from trainer_helpers import jaw_open_scene

cv2.setNumThreads(1)  # tiny images; leave the 2 cores to the Blender workers
METHODS = {"approximator": approximator.Method, "cmaes": cmaes.Method}
SIZE = 48


def _control(name, parent, loc, rot):
    return {"name": name, "parent": parent, "weighted": True, "vertices": 10, "impact_map": f"impact/{name}.png",
            "search_space": {"location": loc, "rotation_euler_deg": rot},
            "neutral": {"location": [0, 0, 0], "rotation_quaternion": [1, 0, 0, 0]}}


def fake_registration() -> Registration:
    """'a' (6 free), 'b' child of 'c' (2 free: rot X, Z), 'c' (1 free, asymmetric [-5, 15] deg: u_neutral .25)."""
    free3, locked3 = [[-0.01, 0.01]] * 3, [[0, 0]] * 3
    controls = [_control("b", "c", locked3, [[-25, 25], [0, 0], [-30, 30]]),
                _control("a", "head", free3, [[-20, 20]] * 3),
                _control("c", "head", locked3, [[-5, 15], [0, 0], [0, 0]])]
    tree = {"name": "head", "children": [{"name": "a"}, {"name": "c", "children": [{"name": "b"}]}]}
    return Registration.model_validate({
        "rig": {"file": "fake.blend", "sha256": "0" * 64, "armature": "Armature"}, "head_bone": "head",
        "forward_axis": "-Y", "facial_controls": controls, "excluded_bones": [], "shape_keys": [],
        "camera": {"type": "ORTHO", "matrix_world": np.eye(4).tolist(), "ortho_scale": 1.0, "clip": [0.1, 10],
                   "resolution": [SIZE, SIZE]},
        "render": {"light": "STUDIO", "color_type": "MATERIAL", "background": [0, 0, 0]}, "impact_tree": tree})


class FakeRender:
    """FAKE render function: gray = 0.5 + 0.8 * sum_k (u_k - 0.5) * blob_k over the free axes k (one Gaussian
    blob each, on a grid), as uint8 RGB. Logs every rendered u and every batch size; `stop_after` sets
    `stop` once that many renders are done."""

    def __init__(self, space: ControlSpace, stop_after: int | None = None):
        self.space, self.log, self.batches, self.stop_after = space, [], [], stop_after
        self.stop = threading.Event()
        yy, xx = np.mgrid[0:SIZE, 0:SIZE]
        centres = [(8 + 16 * (k % 3), 8 + 16 * (k // 3)) for k in range(space.dim)]
        self.blobs = np.stack([np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 3.0 ** 2)) for cx, cy in centres])

    def image(self, u: np.ndarray) -> np.ndarray:
        x = np.asarray(u, np.float64)[self.space.free] - 0.5
        gray = np.clip(0.5 + 0.8 * np.tensordot(x, self.blobs, 1), 0, 1)
        return np.repeat(np.round(gray * 255).astype(np.uint8)[:, :, None], 3, axis=2)

    def __call__(self, us):
        self.batches.append(len(us))
        self.log.extend(np.array(u, copy=True) for u in us)
        if self.stop_after is not None and len(self.log) >= self.stop_after:
            self.stop.set()
        return [self.image(u) for u in us]


@pytest.fixture
def fake():
    space = ControlSpace(fake_registration())
    u_star = space.neutral()
    u_star[space.free] = np.random.default_rng(7).uniform(0.1, 0.9, space.dim)
    return space, u_star


def _make(name, **opts):
    ctx = RegContext(fake_registration(), Path("unused")) if name == "approximator" else None  # its impact tree
    return METHODS[name](ctx, **opts)


def _loss(render: FakeRender, u, target) -> float:
    return pixel_loss(prepare(render.image(u)), prepare(target))


@pytest.mark.parametrize("name", METHODS)
def test_unknown_option_is_refused(name):
    with pytest.raises(ValueError, match="unknown option"):
        METHODS[name](bogus=1)


def test_approximator_finds_the_known_optimum(fake):
    space, u_star = fake
    render = FakeRender(space)
    target = render.image(u_star)
    res = _make("approximator").fit(target, space, render, Budget())
    assert res.stopped == "converged"
    assert np.abs(res.u - u_star)[space.free].max() < 0.05
    assert res.loss < 0.1 * _loss(render, space.neutral(), target)
    assert res.renders == len(render.log) and max(render.batches) <= 2  # centre reused: 2 new points a step


def test_approximator_literal_batches_and_progress_once_per_control(fake):
    space, u_star = fake
    render, seen = FakeRender(space), []
    res = _make("approximator", reuse_centre=False, passes=2).fit(render.image(u_star), space, render, Budget(),
                                                                  progress=seen.append)
    assert set(render.batches[1:]) <= {2, 3} and 3 in render.batches  # min, centre, max in one batch
    assert len(seen) == 2 * len(space.names)
    assert [p.renders for p in seen] == sorted(p.renders for p in seen) and seen[-1].loss == res.loss


def test_cmaes_improves_on_the_fake(fake):
    space, u_star = fake
    render = FakeRender(space)
    target = render.image(u_star)
    res = _make("cmaes").fit(target, space, render, Budget(renders=600))
    assert res.loss < 0.3 * _loss(render, space.neutral(), target)
    assert set(render.batches[1:-1]) == {cmaes_popsize(space.dim)}  # one generation = one batch


def cmaes_popsize(dim: int) -> int:
    return 4 + int(3 * np.log(dim))


@pytest.mark.parametrize("name", METHODS)
@pytest.mark.parametrize("renders", [1, 2, 5, 17, 40])
def test_renders_budget_holds(fake, name, renders):
    space, u_star = fake
    render = FakeRender(space)
    res = _make(name).fit(render.image(u_star), space, render, Budget(renders=renders))
    assert res.stopped == "budget"
    assert res.renders == len(render.log) <= renders  # a last batch is cut to what is left
    assert res.u is not None and np.isfinite(res.loss)


@pytest.mark.parametrize("name", METHODS)
def test_iterations_budget_holds(fake, name):
    space, u_star = fake
    render = FakeRender(space)
    res = _make(name).fit(render.image(u_star), space, render, Budget(iterations=4))
    assert res.stopped == "budget" and res.iterations == 4 == len(render.batches)


@pytest.mark.parametrize("name", METHODS)
def test_stop_returns_the_best_so_far(fake, name):
    space, u_star = fake
    render = FakeRender(space, stop_after=30)
    target = render.image(u_star)
    res = _make(name).fit(target, space, render, Budget(renders=1000), stop=render.stop)
    assert res.stopped == "stopped"
    assert len(render.log) < 30 + 20  # at most one batch after the stop
    losses = [_loss(render, u, target) for u in render.log]
    assert res.loss == pytest.approx(min(losses))
    assert _loss(render, res.u, target) == pytest.approx(res.loss)


@pytest.mark.parametrize("name", METHODS)
def test_locked_axes_untouched(fake, name):
    space, u_star = fake
    render = FakeRender(space)
    init = space.neutral()
    init[~space.free] = 0.123  # junk on the locked axes: they must come back (and be rendered) as given
    res = _make(name).fit(render.image(u_star), space, render, Budget(renders=200), init=init)
    assert np.array_equal(res.u[~space.free], init[~space.free])
    assert all(np.array_equal(u[~space.free], init[~space.free]) for u in render.log)
    assert all(((u >= 0) & (u <= 1))[space.free].all() for u in render.log)


def test_cmaes_is_deterministic_with_a_seed_and_leaves_global_random_alone(fake):
    space, u_star = fake

    def run(seed):
        render = FakeRender(space)
        return _make("cmaes", seed=seed).fit(render.image(u_star), space, render, Budget(renders=150)), render.log

    state = np.random.get_state()[1].copy()
    (a, log_a), (b, log_b), (c, _) = run(3), run(3), run(4)
    assert np.array_equal(np.random.get_state()[1], state)
    assert np.array_equal(a.u, b.u) and a.loss == b.loss
    assert all(np.array_equal(x, y) for x, y in zip(log_a, log_b, strict=True))
    assert not np.array_equal(a.u, c.u)
    with pytest.raises(ValueError, match="seed"):
        cmaes.Method(seed=0)  # cma would take 0 as "seed from the clock"


def test_approximator_fits_shape_key_rows_after_the_bones():
    """Key rows (axis 0 free, not in the impact tree) are searched, after every bone row."""
    doc = fake_registration().model_dump(mode="json")
    doc["shape_keys"] = [{"mesh": "Face", "name": "A", "range": [0, 1]}, {"mesh": "Face", "name": "B", "range": [-1, 1]}]
    space = ControlSpace(Registration.model_validate(doc), ["c", "a", "Face/A", "Face/B"])  # <= 9 blobs in view
    assert space.names == ["a", "c", "Face/A", "Face/B"] and space.dim == 7 + 2
    u_star = space.neutral()
    u_star[space.free] = np.random.default_rng(7).uniform(0.1, 0.9, space.dim)
    render = FakeRender(space)
    res = _make("approximator").fit(render.image(u_star), space, render, Budget())
    assert np.abs(res.u - u_star)[space.free].max() < 0.05
    off = np.array([(u != space.neutral()).any(axis=1) for u in render.log])  # (renders, rows) moved
    first = [int(np.argmax(off[:, c])) for c in range(len(space.names))]
    assert first[0] < first[1] < first[2] < first[3]  # a, c (impact-tree order), then Face/A, Face/B


def test_impact_order_puts_parents_first():
    reg = fake_registration()
    names = [c.name for c in reg.facial_controls]  # b, a, c
    assert approximator.impact_order(names, reg) == [1, 2, 0]  # a, c, then c's child b
    assert approximator.impact_order(names, reg.impact_tree) == [1, 2, 0]
    assert approximator.impact_order(names, {"name": "head", "children": [{"name": "c"}]}) == [2, 0, 1]
    assert approximator.impact_order(names, ImpactNode(name="head")) == [0, 1, 2]
    assert approximator.impact_order(names, None) == [0, 1, 2]


# -- (b) real: the sample rig through the embedded pool ------------------------------------------------------
needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")
HAS_METRIC = importlib.util.find_spec("rigfit_renderer.metric") is not None


@pytest.fixture(scope="module")
def sample_fit(registered):
    """(folder, registration, space, render, target, gt u) with the pool running for the whole module."""
    folder = registered("sample")
    with jaw_open_scene(folder) as (reg, space, render, gt):
        (target,) = render([gt])
        yield folder, reg, space, render, target, gt


REAL = {  # options, renders budget, max ratio2d: tuned to 30-45 s each on 2 cores
    "approximator": ({"passes": 2, "min_step": 1 / 8}, 1000, 0.4),
    "cmaes": ({"sigma0": 0.05}, 700, 0.8),
}


@needs_bpy
@pytest.mark.parametrize("name", REAL)
def test_real_fit_of_an_opened_jaw(sample_fit, name, tmp_path):
    folder, reg, space, render, target, gt = sample_fit
    opts, renders, max_ratio = REAL[name]
    neutral_loss = pixel_loss(prepare(render([space.neutral()])[0]), prepare(target))
    t0 = time.monotonic()
    res = METHODS[name](RegContext.load(folder, reg), **opts).fit(target, space, render, Budget(renders=renders))
    seconds = time.monotonic() - t0
    assert res.renders <= renders
    assert res.loss < 0.6 * neutral_loss, (res.loss, neutral_loss)
    j = space.names.index("jaw")
    line = (f"{name}: loss {res.loss:.5f} (neutral {neutral_loss:.5f}), {res.renders} renders, "
            f"{res.iterations} iterations, {seconds:.1f} s, jaw rot X u {res.u[j, 3]:.3f} (GT {gt[j, 3]:.3f})")
    if not HAS_METRIC:
        print(line)
        assert abs(res.u[j, 3] - gt[j, 3]) < 0.75 * abs(space.u_neutral[j, 3] - gt[j, 3])
        pytest.skip("rigfit_renderer.metric is not there yet: ratio2d not checked (the jaw moved toward the GT)")
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps([p.model_dump(mode="json") for p in space.to_poses([space.neutral(), gt, res.u])]))
    run_python(["-m", "rigfit_renderer.metric", folder, poses, tmp_path / "faces.npz"], timeout=120)
    from rigfit_renderer.metric import ratios_from_npz

    m = ratios_from_npz(tmp_path / "faces.npz", fit=2, gt=1, neutral=0)
    print(f"{line}, ratio2d {m['ratio2d']:.3f}, ratio3d {m['ratio3d']:.3f}")
    assert m["ratio2d"] < max_ratio, m

