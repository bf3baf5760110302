"""The deep model's and the tightening's speed paths (issue 14) give the plain formulations' numbers, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from cfdash.core import get_scenario
from cfdash.core.models.deep import LV_MAX, LV_MIN
from cfdash.core.registry import make_loop
from cfdash.core.tightening import plan_variances, propagate_cov

RNG = np.random.default_rng(14)


@pytest.fixture(scope="module")
def deep():
    from cfdash.training.cache import pretrained_deep

    return pretrained_deep(get_scenario("abrupt"))


def _plain_point(h, a):
    """The head at a as first written: masks as booleans, `@`, minimum(maximum()), K[None] + J."""
    a1 = h.W1 @ a + h.b1
    m1 = a1 > 0.0
    a2 = h.W2 @ (a1 * m1) + h.b2
    m2 = a2 > 0.0
    X = np.zeros((h.din + h.H, 1 + h.din))
    X[:h.din, 1:] = np.eye(h.din)
    X[:h.din, 0] = a
    X[h.din:, 0] = a2 * m2
    X[h.din:, 1:] = m2[:, None] * (h.W2 @ (m1[:, None] * h.W1))
    R = h._Wa @ X
    out = R[:, 0] + h.b3
    lv = out[h.dm:]
    return out[:h.dm], np.exp(np.minimum(np.maximum(lv, LV_MIN), LV_MAX)), R[:h.dm, 1:], (lv > LV_MIN) & (lv < LV_MAX)


def _plain_batch(h, a):
    dm = h.dm
    a1 = a @ h.W1.T + h.b1
    m1 = a1 > 0.0
    a2 = (a1 * m1) @ h.W2.T + h.b2
    m2 = a2 > 0.0
    out = (a2 * m2) @ h.W3.T + h.b3
    J = ((h.W3[:dm][None] * m2[:, None, :]) @ h.W2 * m1[:, None, :]) @ h.W1
    var = np.exp(np.minimum(np.maximum(out[:, dm:], LV_MIN), LV_MAX))
    return a @ h.K.T + out[:, :dm], var, h.K[None] + J


def _same(x, y):
    return all(np.asarray(a).tobytes() == np.asarray(b).tobytes() for a, b in zip(x, y, strict=True))


def test_points_and_batches_equal_the_plain_mlp(deep):
    for _ in range(300):
        s = RNG.choice([0.01, 1.0, 10.0])
        a = RNG.standard_normal((10, 3)) * s
        for h, x in ((deep.f, a), (deep.o, a[:, :2]), (deep.d, a[:, :2])):
            assert _same(h.batch(x), _plain_batch(h, x))
            p = h.point(np.ascontiguousarray(x[0]))
            assert _same((p.mean, p.var, p.Jm, p.live), _plain_point(h, np.ascontiguousarray(x[0])))


def test_along_items_are_the_stacked_numbers(deep):
    zs, us = RNG.standard_normal((10, 2)), RNG.standard_normal(10)
    tr, de = deep.transitions_along(zs, us, 0), deep.decoders_along(zs)
    assert len(tr) == len(de) == 10
    for k, ((A, B, c), (D, e, Rx)) in enumerate(zip(tr, de, strict=True)):
        assert _same((A, B, c, D, e, Rx), (tr.A[k], tr.B[k], tr.c[k], de.D[k], de.e[k], np.diag(de.rxvar[k])))


def test_stacked_plan_variances_equal_the_list_form(deep):
    for _ in range(200):
        zs, us = RNG.standard_normal((10, 2)), RNG.standard_normal(10)
        M = RNG.standard_normal((2, 2))
        cov0 = M @ M.T
        tr, de = deep.transitions_along(zs, us, 0), deep.decoders_along(zs)
        got = plan_variances(deep, cov0, tr, de, zs, us)
        P = np.array(propagate_cov(cov0, [t[0] for t in tr], [np.diag(q) for q in tr.qvar]))
        want = np.einsum("kij,kjl,kil->ki", np.array([d[0] for d in de]), P,
                         np.array([d[0] for d in de])) + np.array([np.diag(d[2]) for d in de])
        # the 2 x 2 closed form (Python floats) against the list form's BLAS products: rounding only
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14 * np.abs(want).max())


def test_bmpc_cost_mirror_follows_the_slots():
    loop = make_loop(get_scenario("abrupt").with_steps(60), "cf", "deep", 1)
    for _ in range(60):
        loop.step()
        mpc = loop.ctrl.mpc
        assert np.array_equal(mpc._pz_now, mpc.slotvalP[mpc._slots["Pz"]])


def test_skip_sensitivities_equal_the_general_partials(deep):
    from cfdash.core.models.base import Belief

    for _ in range(50):
        b = Belief(RNG.standard_normal(2), 0.01 * np.eye(2))
        u = float(RNG.standard_normal())
        zp, dzp, dod, A, C = deep.sensitivities(b, u)
        rf = deep.f.point(deep._za(b.mean, u))
        want = deep._dtheta(b.mean, u, rf.mean, rf, deep.o.point(rf.mean))
        assert _same((dzp, dod), (want[0], want[2])) and zp is rf.mean


def test_linear_fit_is_shared_by_the_same_base_plant():
    from cfdash.core.models.linear import fit_linear, pretrained_linear, simulate_nominal

    sc = get_scenario("abrupt")
    want = fit_linear(simulate_nominal(sc))
    for other in (sc, sc.with_steps(77), get_scenario("obs-drift")):
        got = pretrained_linear(other)
        assert all(getattr(got, k).tobytes() == getattr(want, k).tobytes() for k in "ABCQR")


def test_fused_predict_equals_the_general_path(deep):
    """`predict` through `DeepModel.predict_point` against the general path (transition_mean, process_cov,
    observation, obs_cov), bit for bit, on a model with its own memos."""
    from cfdash.core.models.base import Belief, predict

    m = deep.clone()
    for _ in range(200):
        M = RNG.standard_normal((2, 2))
        b = Belief(RNG.standard_normal(2), M @ M.T + 0.01 * np.eye(2))
        u = float(RNG.standard_normal())
        got = predict(m, b, u, 0)
        R_got = m.obs_cov()
        m.fused_predict = False   # the instance attribute shadows the class's
        try:
            want = predict(m, b, u, 0)
        finally:
            del m.fused_predict
        assert _same((got.z_mean, got.z_cov, got.o_mean, got.o_cov, got.C, R_got),
                     (want.z_mean, want.z_cov, want.o_mean, want.o_cov, want.C, m.obs_cov()))


def test_clones_share_memos_without_changing_numbers(deep):
    """A clone meets its original's memoised points only under the same output weights: after either moves
    theta, each model's points are those of a model built afresh at its theta."""
    from cfdash.core.models.deep import DeepModel

    orig = deep.clone()
    twin = orig.clone()
    assert twin.f._memo is orig.f._memo
    a = np.array([0.2, -0.1, 0.4])
    assert twin.f.point(a) is orig.f.point(a)           # the same weights: one point
    theta = orig.get_params()
    theta[:4] += 0.01 * RNG.standard_normal(4)
    orig.set_params(theta)
    fresh = DeepModel(orig.params, orig.meta, orig.adapt)
    for m, ref in ((orig, fresh), (twin, DeepModel(twin.params, twin.meta, twin.adapt))):
        for h, hr in ((m.f, ref.f), (m.o, ref.o)):
            x = a if h.din == 3 else a[:2]
            p, q = h.point(x), hr.point(x)
            assert _same((p.mean, p.var, p.Jm, p.J), (q.mean, q.var, q.Jm, q.J))
    assert orig.get_params().tobytes() == theta.tobytes()
    assert orig.get_params() is not orig.get_params()   # a fresh, writable array each call
    assert orig.get_params().flags.writeable


def test_prefix_suffix_sums_equal_the_concatenated_cumsums():
    from cfdash.core.bank import _prefix_suffix

    rng = np.random.default_rng(3)
    for H, n in [(1, 1), (6, 9), (30, 9), (66, 10)]:
        a, b = rng.standard_normal((H, n)), rng.standard_normal((H, n))
        P, S = _prefix_suffix(a, b)
        assert np.array_equal(P, np.concatenate([np.zeros((H, 1)), np.cumsum(a, axis=1)], axis=1))
        assert np.array_equal(S, np.concatenate([np.cumsum(b[:, ::-1], axis=1)[:, ::-1], np.zeros((H, 1))], axis=1))


def test_the_onset_memo_gives_the_numbers_of_a_fresh_computation():
    # `_ell` takes the event model's residuals from `HypothesisBank._old_residuals` (once a window, while X and
    # W0 are the same arrays); with them, without them (computed inside) and from copies (a miss) it must give
    # the same densities bit for bit
    from cfdash.core.bank import HypothesisBank, HypothesisConfig

    rng = np.random.default_rng(4)
    X = rng.standard_normal((9, 5))
    W0 = rng.standard_normal((2, 3))
    Ws = rng.standard_normal((6, 2, 3))
    S = np.tile(np.eye(2) * 0.01, (6, 1, 1))
    bank = HypothesisBank(HypothesisConfig())
    assert bank._old_residuals(X, W0) is bank._old_residuals(X, W0)            # a hit
    for diag in (None, 3):
        inside = HypothesisBank._ell(X, W0, Ws, Ws, S, diag=diag)
        given = HypothesisBank._ell(X, W0, Ws, Ws, S, diag=diag, r_old=bank._old_residuals(X, W0))
        fresh = HypothesisBank._ell(X.copy(), W0.copy(), Ws, Ws, S, diag=diag,
                                    r_old=bank._old_residuals(X.copy(), W0.copy()))   # a miss
        assert np.array_equal(inside, given) and np.array_equal(inside, fresh)


def test_structural_matrices_fits_again_only_what_theta_moved(deep):
    # the deep model memoises its two least-squares fits by the part of theta each reads; after a move of the
    # A block or of the C block it must give what a model that never fitted gives, bit for bit
    m = deep.clone()
    theta0 = m.get_params()
    blocks = m.param_blocks()
    for block in ("A", "C"):
        m.structural_matrices()
        th = theta0.copy()
        th[blocks[block]] += 0.01
        m.set_params(th)
        got = m.structural_matrices()
        fresh = deep.clone()
        fresh.set_params(th)
        want = fresh.structural_matrices()
        assert all(np.array_equal(g, w) for g, w in zip(got, want)), block
        assert np.array_equal(m.structural_sensor(), want[2]) and np.array_equal(fresh.structural_sensor(), want[2])
        got[2][0, 0] = 99.0          # a copy: the memo is not the caller's to write
        assert np.array_equal(m.structural_matrices()[2], want[2])
    m.set_params(theta0)
