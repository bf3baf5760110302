"""The speed paths of the core give the numbers of the plain formulations, bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cfdash.core import get_scenario
from cfdash.core.adaptation import AdaptState
from cfdash.core.bmpc import BMPC, MPCConfig
from cfdash.core.models.base import Along, Belief, Predictive, gauss_logpdf, inv_sym, predict, update
from cfdash.core.models.linear import pretrained_linear
from cfdash.core.plant import ShiftSchedule
from cfdash.core.registry import make_loop
from cfdash.core.scenario import Shift
from cfdash.core.tightening import _ti_variances, plan_variances, propagate_cov

RNG = np.random.default_rng(7)


def _spd(n=2):
    M = RNG.standard_normal((n, n))
    return M @ M.T + 0.1 * np.eye(n)


def test_closed_form_2x2_inverse_and_logpdf_match_the_numpy_arithmetic():
    for _ in range(500):
        S, e = _spd(), RNG.standard_normal(2)
        a, b, d = S[0, 0], S[0, 1], S[1, 1]
        det = a * d - b * b
        assert np.array_equal(inv_sym(S), np.array([[d, -b], [-b, a]]) / det)
        g = np.array([d * e[0] - b * e[1], a * e[1] - b * e[0]]) / det
        logp, g2, maha = gauss_logpdf(e, S)
        assert np.array_equal(g2, g) and maha == float(e[0] * g[0] + e[1] * g[1])


def test_fast_init_dataclasses_keep_their_dataclass_behaviour():
    x = np.zeros(2)
    p = Predictive(x, x, x, x, C=x)
    assert p.C is x and dataclasses.fields(p)[0].name == "z_mean"
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.C = x  # type: ignore[misc]
    assert AdaptState() == AdaptState(None, None) and AdaptState(F=x).psi is None
    assert repr(Belief(x, x)).startswith("Belief(mean=")


def _plain_predict(model, b, u, t):
    A, B, c = model.transition(b.mean, u, t)
    zm = A @ b.mean + B[:, 0] * u + c
    P = A @ b.cov @ A.T + model.process_cov(b.mean, u)
    P = 0.5 * (P + P.T)
    C, d = model.observation(zm, t + 1)
    S = C @ P @ C.T + model.obs_cov()
    return zm, P, C @ zm + d, 0.5 * (S + S.T)


def _plain_update(model, pred, y):
    K = (inv_sym(pred.o_cov) @ (pred.C @ pred.z_cov)).T
    m = pred.z_mean + K @ (y - pred.o_mean)
    IKC = np.eye(len(m)) - K @ pred.C
    Pn = IKC @ pred.z_cov @ IKC.T + K @ model.obs_cov() @ K.T
    return m, 0.5 * (Pn + Pn.T)


def test_memoised_linear_filter_is_the_plain_filter():
    model = pretrained_linear(get_scenario("abrupt"))
    plain = model.clone()
    plain.memo_covariances = False             # the same filter without its memo
    b = Belief(np.zeros(2), 0.01 * np.eye(2))
    for t in range(120):                       # through the covariance's fixed point (memo hits)
        u, y = float(RNG.uniform(-1, 1)), RNG.standard_normal(2) * 0.1
        pred = predict(model, b, u, t)
        want = predict(plain, b, u, t)
        for got, w, m in zip((pred.z_mean, pred.z_cov, pred.o_mean, pred.o_cov),
                             (want.z_mean, want.z_cov, want.o_mean, want.o_cov), _plain_predict(model, b, u, t)):
            assert np.array_equal(got, w)
            # the 2 x 2 closed form (Python floats) against numpy's BLAS products: rounding only
            np.testing.assert_allclose(got, m, rtol=1e-13, atol=1e-16)
        assert pred.z_cov[0, 1] == pred.z_cov[1, 0] and pred.o_cov[0, 1] == pred.o_cov[1, 0]
        b2 = update(model, pred, y)
        b3 = update(plain, want, y)
        m, P = _plain_update(model, pred, y)
        assert np.array_equal(b2.mean, b3.mean) and np.array_equal(b2.cov, b3.cov)
        np.testing.assert_allclose(b2.mean, m, rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(b2.cov, P, rtol=1e-13, atol=1e-16)
        b = b2
    assert not b.cov.flags.writeable          # memoised results are shared: read-only


def test_plan_variances_memo_and_stacked_propagation_match_the_list_form():
    model = pretrained_linear(get_scenario("abrupt"))
    N = 10
    zs, us = np.zeros((N, 2)), np.zeros(N)
    trans = model.transitions_along(zs, us, 0)
    decs = [model.decoder(zs[0])] * N
    for _ in range(3):
        cov0 = _spd()
        P = np.array(propagate_cov(cov0, [model.A] * N, [model.Q] * N))
        want = np.einsum("ij,kjl,il->ki", np.eye(2), P, np.eye(2)) + np.diag(np.zeros((2, 2)))
        first = plan_variances(model, cov0, trans, decs, zs, us)
        # the closed-form 2 x 2 recursion (Python floats) against numpy's BLAS products: rounding only
        np.testing.assert_allclose(first, want, rtol=1e-13, atol=0)
        assert np.array_equal(plan_variances(model, cov0, trans, decs, zs, us), first)   # from the memo
    # a decoder other than the identity, and a time-varying stacked plan with a diagonal Q
    D, Rx = np.array([[1.0, 0.2], [-0.1, 0.8]]), np.diag([0.01, 0.02])
    got = _ti_variances(D, cov0, model.A, model.Q, Rx, N)
    want = np.einsum("ij,kjl,il->ki", D, P, D) + np.diag(Rx)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=0)
    As = np.array([model.A + 0.01 * k * np.eye(2) for k in range(N)])
    qv = 0.001 * (1.0 + RNG.random((N, 2)))
    Ds = np.array([D + 0.05 * k for k in range(N)])
    rxv = 0.001 * RNG.random((N, 2))
    tv = Along(list(zip(As, As, As)), A=As, qvar=qv, at=(zs, us))
    dv = Along(list(zip(Ds, Ds, Ds)), D=Ds, rxvar=rxv)
    P = np.array(propagate_cov(cov0, list(As), [np.diag(q) for q in qv]))
    want = np.einsum("kij,kjl,kil->ki", Ds, P, Ds) + rxv

    class _TV:   # the deep family's declarations, with the linear family's numbers
        time_invariant = constant_decoder = memo_covariances = False

    np.testing.assert_allclose(plan_variances(_TV(), cov0, tv, dv, zs, us), want, rtol=1e-13, atol=0)  # type: ignore[arg-type]


def _bmpc_problem():
    N = MPCConfig().horizon
    A = np.array([[0.97, 0.08], [-0.12, 0.96]])
    B = np.array([[0.05], [0.10]])
    trans = [(A + 0.01 * k * np.eye(2), B, 0.001 * RNG.standard_normal(2)) for k in range(N)]
    Ds = [np.array([[1.0, 0.1 * k], [0.0, 0.9]]) for k in range(N)]
    es = [np.array([0.01, -0.02 * k]) for k in range(N)]
    decs = [(D, e, np.zeros((2, 2))) for D, e in zip(Ds, es)]
    r = np.zeros((N, 2))
    r[:, 0] = np.sin(0.2 * np.arange(1, N + 1))
    return trans, decs, r, np.full((N, 2), 0.1), np.array([0.2, -0.1])


def test_bmpc_direct_solver_calls_and_stacked_inputs_give_the_public_api_solution():
    trans, decs, r, beta, z0 = _bmpc_problem()
    fast = BMPC(MPCConfig(), 2, 2, np.array([3.0, 3.0]), 2.0)
    plain = BMPC(MPCConfig(), 2, 2, np.array([3.0, 3.0]), 2.0)
    plain._solver = None                       # the osqp wrapper's update()/solve()
    st_trans = Along(trans, A=np.array([t[0] for t in trans]), B=np.array([t[1] for t in trans]),
                     c=np.array([t[2] for t in trans]))
    st_decs = Along(decs, D=np.array([d[0] for d in decs]), e=np.array([d[1] for d in decs]))
    for _ in range(4):
        a = fast.solve(z0, st_trans, st_decs, r, beta)
        b = plain.solve(z0, trans, decs, r, beta)
        assert a.u == b.u and np.array_equal(a.z_plan, b.z_plan) and a.iters == b.iters
        for x, y in zip(fast.dense_problem(), plain.dense_problem()):
            assert np.array_equal(x, y)
        z0 = a.z_plan[0]


def test_held_plant_matrices_equal_the_schedule_everywhere():
    base = {"A": np.array([[0.97, 0.08], [-0.12, 0.96]]), "B": np.array([[0.05], [0.1]]), "C": np.eye(2)}
    shifts = (Shift(at=30, target="A", to=2 * base["A"]), Shift(at=60, target="C", add=0.1 * np.ones((2, 2)),
                                                                 profile="exp", tau=10.0),
              Shift(at=90, target="A", add=0.05 * np.eye(2)))
    held, plain = ShiftSchedule(base, shifts), ShiftSchedule(base, shifts)
    for t in range(200):
        if t == 120:
            for s in (held, plain):
                s.add(Shift(at=125, target="B", to=2 * base["B"]))
        for k in "ABC":
            assert np.array_equal(held.at(k, t), plain._value(k, t, len(plain.shifts))), (k, t)


def test_loop_reference_blocks_equal_the_scenario_reference():
    sc = get_scenario("abrupt")
    loop = make_loop(sc.with_steps(40), "nominal", "linear", 0)
    for t in (0, 1, 500, 1023, 1024, 5000, 3):
        r_now, ref = loop._reference(t)
        assert r_now == float(sc.reference(t))
        assert np.array_equal(ref[:, 0], sc.reference(np.arange(t + 1, t + loop.N + 1))) and not ref[:, 1].any()



def test_shadow_filter_fixed_point_path_is_its_plain_step():
    from cfdash.core.controllers import _Shadow

    model = pretrained_linear(get_scenario("abrupt"))
    fast, plain = _Shadow(model), _Shadow(model)
    plain._fixed_point = lambda *a: None       # type: ignore[method-assign]   # never takes the short path
    steady = 0
    for t in range(200):
        u, y = float(RNG.uniform(-1, 1)), RNG.standard_normal(2) * 0.1
        steady += fast._fixed is not None and fast.belief is not None and fast.belief.cov is fast._fixed[-1]
        assert fast.step(y, u, t) == plain.step(y, u, t)
        assert fast.belief is not None and plain.belief is not None
        assert np.array_equal(fast.belief.mean, plain.belief.mean) and np.array_equal(fast.belief.cov, plain.belief.cov)
    assert steady > 100                        # the fixed point was reached and used
