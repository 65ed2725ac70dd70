"""methods/flow_jacobian.py without Blender: a fake setup whose pixels are a known smooth function of u.
Off (tol 0), every call differentiates afresh; on, rows measured within tol are reused, the pixels are the
caller's, a pose farther than tol (or too many unmeasured points) measures afresh; the stable subsample keeps
its picks when the valid set changes a little."""
import numpy as np

from rigfit_trainer.methods.flow_jacobian import JacobianCache, bit_reversed_rank, stable_subsample


class FakeSpace:
    def __init__(self):
        self.free = np.zeros((2, 6), bool)
        self.free[0, :3] = True
        self.free[1, 3] = True


class FakeSetup:
    """pixels of vertex v: (sum_j a_vj x_j + 0.5 (x . x) v, sum_j b_vj x_j) over the 4 free values x."""

    def __init__(self, n=50):
        rng = np.random.default_rng(0)
        self.space, self.a, self.b = FakeSpace(), rng.normal(size=(n, 4)), rng.normal(size=(n, 4))
        self.calls = 0

    def solve_rows(self, tol):
        return np.arange(len(self.a))

    def pixels(self, us, rows):
        self.calls += 1
        x = np.stack([u[self.space.free] for u in us])  # (B, 4)
        px = np.stack([x @ self.a[rows].T + 0.5 * (x * x).sum(1)[:, None] * rows[None], x @ self.b[rows].T], -1)
        return px  # (B, n, 2)

    def exact_jac(self, u, rows):
        x = u[self.space.free]
        return np.stack([self.a[rows] + x[None] * rows[:, None], self.b[rows]], 1)  # (n, 2, 4)


def u_of(x):
    u = np.zeros((2, 6))
    u[FakeSpace().free] = x
    return u


def test_off_measures_every_new_point_and_matches_the_derivative():
    s, cache = FakeSetup(), JacobianCache()
    idx = np.arange(0, 50, 2)
    u = u_of([0.2, 0.4, 0.6, 0.8])
    for v in (u, u, u_of([0.2, 0.4, 0.6, 0.81])):
        keep, q, jq = cache.get(s, v, idx, None, 1e-4, 1e-6, 0.0)
        assert keep.all() and np.allclose(jq, s.exact_jac(v, idx), atol=1e-3)
        assert np.allclose(q, s.pixels(v[None], idx)[0])
    # one batch per new (u, rows) (+ the check's own evaluations): the second call at u (a solve made again
    # at the same point) reuses the first's
    assert s.calls == 2 + 3


def test_on_reuses_rows_within_tol_and_measures_afresh_beyond():
    s, cache = FakeSetup(), JacobianCache()
    idx = np.arange(40)
    u = u_of([0.2, 0.4, 0.6, 0.8])
    cache.get(s, u, idx, None, 1e-4, 1e-6, 0.05)
    calls = s.calls
    near = u_of([0.22, 0.4, 0.6, 0.8])
    q_caller = s.pixels(near[None], idx)[0]
    idx2 = np.arange(2, 42)  # two points never measured: left out, the rest reused
    keep, q, jq = cache.get(s, near, idx2, s.pixels(near[None], idx2)[0], 1e-4, 1e-6, 0.05)
    assert s.calls == calls + 2  # the test's own two evaluations, none by the cache
    assert keep.sum() == 38 and not keep[-2:].any()
    assert np.allclose(q, q_caller[2:40]) and np.allclose(jq, s.exact_jac(u, idx2[keep]), atol=1e-3)
    far = u_of([0.4, 0.4, 0.6, 0.8])
    keep, q, jq = cache.get(s, far, idx2, None, 1e-4, 1e-6, 0.05)
    assert keep.all() and np.allclose(jq, s.exact_jac(far, idx2), atol=1e-3)  # measured afresh at `far`
    few = np.arange(10, 50)  # 8 of 40 unmeasured (20%): still reused; 9 would measure afresh
    assert cache.get(s, far, few, s.pixels(far[None], few)[0], 1e-4, 1e-6, 0.05)[0].sum() == 32


def test_stable_subsample_keeps_its_picks():
    rank = bit_reversed_rank(1000)
    assert sorted(rank.tolist()) == list(range(1000))
    valid = np.arange(1000)
    a = stable_subsample(valid, 100, rank)
    assert len(a) == 100 and np.all(np.diff(a) > 0) and np.ptp(a) > 900  # spread over the rows
    b = stable_subsample(np.delete(valid, [5, 500, 777]), 100, rank)
    assert len(np.intersect1d(a, b)) >= 97
    assert np.array_equal(stable_subsample(valid[:50], 100, rank), valid[:50])
