"""Unit tests of the deep SSSM: training, checkpoints, exact linearisations and gradients, and the
predictive density against independent references (finite differences, quadrature, Monte Carlo)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cfdash.core.models import deep
from cfdash.core.models.base import Belief, gauss_logpdf, predict
from cfdash.core.models.deep_checkpoint import ASSET, load_checkpoint, model_from_checkpoint, plant_key, save_checkpoint
from cfdash.core.registry import get_scenario
from cfdash.core.scenario import parse_scenario
from cfdash.training import cache
from cfdash.training.calibration import one_step_calibration
from cfdash.training.svi import TrainConfig, simulate_exciting, train_deep

TINY = TrainConfig(epochs=4, n_traj=1, traj_steps=800, window=16, stride=8, batch=16, hidden=16,
                   noise_iters=50, encoder_epochs=2)


@pytest.fixture(scope="module")
def shipped() -> deep.DeepModel:
    return model_from_checkpoint(ASSET)


@pytest.fixture(scope="module")
def tiny_trained():
    hist: list = []
    params, meta = train_deep(get_scenario("nominal"), TINY, progress=False, history=hist)
    return params, meta, hist


def _belief() -> Belief:
    return Belief(np.array([0.4, -0.25]), np.array([[0.02, 0.004], [0.004, 0.012]]))


# ------------------------------------------------------------------------------------- training
@pytest.mark.slow
def test_elbo_improves_on_a_short_training_run(tiny_trained):
    _, meta, hist = tiny_trained
    assert hist[0]["epoch"] == 0 and len(hist) == TINY.epochs + 2 + TINY.encoder_epochs
    assert meta["elbo_heldout_svi"] > meta["elbo_heldout_initial"] + 0.5
    assert np.isfinite([h["elbo_heldout"] for h in hist]).all()
    # the encoder-only stage never lowers the bound below where the noise stage left it
    noise_at = next(h["elbo_heldout"] for h in hist if h.get("stage") == "noise")
    assert meta["elbo_heldout_final"] >= noise_at - 0.05


def test_noise_stage_moves_the_split_towards_the_plant(tiny_trained):
    _, meta, _ = tiny_trained
    n = meta["noise_calibration"]
    r_true = 0.02 ** 2
    assert abs(np.mean(n["after"]["R"]) - r_true) < abs(np.mean(n["before"]["R"]) - r_true)
    assert np.mean(n["after"]["Q"]) < np.mean(n["before"]["Q"])


def test_training_is_deterministic_for_a_seed(tiny_trained):
    params, _, _ = tiny_trained
    again, _ = train_deep(get_scenario("nominal"), TINY, progress=False)
    for k in params:
        np.testing.assert_array_equal(params[k], again[k])


def test_train_config_refuses_bad_values():
    with pytest.raises(ValueError, match="window"):
        TrainConfig(window=1)
    with pytest.raises(ValueError, match="u_frac"):
        TrainConfig(u_frac=0.0)


# ---------------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trips(tmp_path, tiny_trained):
    params, meta, _ = tiny_trained
    path = tmp_path / "ck.npz"
    save_checkpoint(path, params, meta)
    p2, m2 = load_checkpoint(path)
    assert set(p2) == set(params)
    for k in params:
        np.testing.assert_array_equal(p2[k], params[k])
    assert m2["plant_key"] == meta["plant_key"] and m2["nz"] == meta["nz"]
    a, b = deep.DeepModel(params, meta), deep.DeepModel(p2, m2)
    z, u = np.array([0.3, -0.2]), 0.4
    for x, y in zip(a.transition(z, u, 0), b.transition(z, u, 0), strict=True):
        np.testing.assert_array_equal(x, y)


def test_load_refuses_foreign_files(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, __meta__=np.array(json.dumps({"format": "other"})))
    with pytest.raises(ValueError, match="not a"):
        load_checkpoint(bad)


def test_shipped_checkpoint_is_small_and_for_the_default_plant(shipped):
    assert ASSET.stat().st_size < 1_000_000
    assert np.allclose(shipped.meta["plant_key"], plant_key(get_scenario("abrupt")))


def test_pretrained_deep_gives_independent_copies():
    a = cache.pretrained_deep(get_scenario("abrupt"))
    b = cache.pretrained_deep(get_scenario("obs-drift"))
    th = a.get_params()
    a.set_params(th + 0.1)
    np.testing.assert_array_equal(b.get_params(), th)


def test_other_base_plant_is_trained_once_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("CFDASH_CACHE", str(tmp_path))
    monkeypatch.setattr(cache, "DEFAULT_TRAIN", TINY)
    cache._load_for.cache_clear()
    d = get_scenario("nominal").to_dict()
    d["plant"]["A"] = [[0.95, 0.1], [-0.1, 0.95]]
    sc = parse_scenario(d)
    m = cache.pretrained_deep(sc)
    files = list(tmp_path.glob("deep-*.npz"))
    assert len(files) == 1
    assert np.allclose(m.meta["plant_key"], plant_key(sc))
    # a second process-level load reads the cache instead of training
    cache._load_for.cache_clear()
    monkeypatch.setattr(cache, "train_deep", lambda *a, **k: (_ for _ in ()).throw(AssertionError("retrained")))
    m2 = cache.pretrained_deep(sc)
    np.testing.assert_array_equal(m2.get_params(), m.get_params())
    cache._load_for.cache_clear()


# ------------------------------------------------------------------------ exact local models
def _fd_jac(fun, x, h=1e-6):
    cols = []
    for k in range(len(x)):
        e = np.zeros(len(x))
        e[k] = h
        cols.append((fun(x + e) - fun(x - e)) / (2 * h))
    return np.array(cols).T


def test_transition_linearisation_is_exact_at_the_point_and_matches_fd(shipped):
    m = shipped
    z, u = np.array([0.35, -0.6]), 0.8
    A, B, c = m.transition(z, u, 0)
    fz = lambda v: sum(x for x in (m.transition(v[:2], v[2], 0)[0] @ v[:2],
                                   m.transition(v[:2], v[2], 0)[1][:, 0] * v[2],
                                   m.transition(v[:2], v[2], 0)[2]))
    v = np.array([*z, u])
    np.testing.assert_allclose(A @ z + B[:, 0] * u + c, fz(v), atol=1e-14)
    J = _fd_jac(fz, v)
    np.testing.assert_allclose(np.hstack([A, B]), J, atol=1e-6)
    C, d = m.observation(z, 0)
    hz = lambda v: (lambda Cd: Cd[0] @ v + Cd[1])(m.observation(v, 0))
    np.testing.assert_allclose(C, _fd_jac(hz, z), atol=1e-6)


def test_batched_horizon_matches_pointwise(shipped):
    m = shipped
    rng = np.random.default_rng(1)
    zs, us = rng.normal(0, 0.8, (10, 2)), rng.uniform(-2, 2, 10)
    for (A, B, c), k in zip(m.transitions_along(zs, us, 0), range(10), strict=True):
        A1, B1, c1 = m.transition(zs[k], float(us[k]), k)
        np.testing.assert_allclose(A, A1, atol=1e-12)
        np.testing.assert_allclose(B, B1, atol=1e-12)
        np.testing.assert_allclose(c, c1, atol=1e-12)
        np.testing.assert_allclose(m.process_cov(zs[k], float(us[k])),
                                   deep.DeepModel(m.params, m.meta).process_cov(zs[k], float(us[k])), atol=1e-15)
    for (D, e, Rx), z in zip(m.decoders_along(zs), zs, strict=True):
        D1, e1, R1 = m.decoder(z)
        np.testing.assert_allclose(D, D1, atol=1e-12)
        np.testing.assert_allclose(e, e1, atol=1e-12)
        np.testing.assert_allclose(Rx, R1, atol=1e-15)


@pytest.mark.parametrize("adapt", ["skip", "head"])
def test_online_gradient_matches_finite_differences(adapt):
    m = model_from_checkpoint(ASSET, adapt=adapt)
    b, u, y = _belief(), 0.6, np.array([0.55, -0.05])
    gi = m.pred_loglik_grad(b, u, y, 0)
    th = m.get_params()

    def logp_and_mean(theta):
        m.set_params(theta)
        pr = predict(m, b, u, 0)
        return gauss_logpdf(y - pr.o_mean, pr.o_cov)[0], pr.o_mean

    assert gi.logp == pytest.approx(logp_and_mean(th)[0], abs=1e-12)
    h = 1e-6
    g_fd = np.zeros(len(th))
    j_fd = np.zeros((2, len(th)))
    for k in range(len(th)):
        e = np.zeros(len(th))
        e[k] = h
        (lp, op), (lm, om) = logp_and_mean(th + e), logp_and_mean(th - e)
        g_fd[k] = (lp - lm) / (2 * h)
        j_fd[:, k] = (op - om) / (2 * h)
    m.set_params(th)
    np.testing.assert_allclose(gi.grad, g_fd, atol=1e-6 * max(1.0, np.abs(g_fd).max()))
    np.testing.assert_allclose(gi.jac, j_fd, atol=1e-7)
    np.testing.assert_allclose(gi.innov, y - logp_and_mean(th)[1], atol=1e-12)
    m.set_params(th)
    assert set(m.param_blocks()) >= {"A", "C"}


def test_set_params_round_trips_and_moves_the_model(shipped):
    m = shipped.clone()
    th = m.get_params()
    z, u = np.array([0.2, 0.1]), 0.3
    A0 = m.transition(z, u, 0)[0].copy()
    m.set_params(th + 0.01)
    np.testing.assert_allclose(m.get_params(), th + 0.01)
    assert not np.allclose(m.transition(z, u, 0)[0], A0)
    with pytest.raises(ValueError, match="shape"):
        m.set_params(th[:-1])


# --------------------------------------------------------------------------- predictive density
def test_predictive_density_integrates_to_one(shipped):
    m = shipped
    pr = predict(m, _belief(), 0.5, 0)
    sd = np.sqrt(np.diag(pr.o_cov))
    n = 241
    g0 = np.linspace(-8, 8, n) * sd[0] + pr.o_mean[0]
    g1 = np.linspace(-8, 8, n) * sd[1] + pr.o_mean[1]
    lp = np.array([[deep._logpdf2(np.array([a, b]) - pr.o_mean, pr.o_cov)[0] for b in g1] for a in g0])
    mass = np.exp(lp).sum() * (g0[1] - g0[0]) * (g1[1] - g1[0])
    assert mass == pytest.approx(1.0, abs=1e-4)
    # the closed-form 2x2 density equals the Cholesky one
    e = np.array([0.01, -0.02])
    assert deep._logpdf2(e, pr.o_cov)[0] == pytest.approx(gauss_logpdf(e, pr.o_cov)[0], abs=1e-12)


def test_predictive_moments_match_monte_carlo_of_the_generative_model(shipped):
    """The EKF predictive N(o_mean, o_cov) against sampling z ~ N(mu, P), z' ~ p(z'|z,u), o ~ p(o|z')
    through the nonlinear MLPs themselves."""
    m = shipped
    b, u = _belief(), 0.5
    pr = predict(m, b, u, 0)
    rng = np.random.default_rng(3)
    n = 20000
    Z = rng.multivariate_normal(b.mean, b.cov, n)
    a = np.hstack([Z, np.full((n, 1), u)])
    mf, vf, _ = m.f.batch(a)
    Z1 = mf + np.sqrt(vf) * rng.standard_normal((n, 2))
    mo, vo, _ = m.o.batch(Z1)
    Os = mo + np.sqrt(vo) * rng.standard_normal((n, 2))
    np.testing.assert_allclose(Os.mean(0), pr.o_mean, atol=float(4 * np.sqrt(np.diag(pr.o_cov).max() / n)) + 2e-3)
    np.testing.assert_allclose(np.cov(Os.T), pr.o_cov, rtol=0.1, atol=2e-4)


def test_one_step_calibration_on_held_out_nominal_data(shipped):
    sc = get_scenario("nominal")
    held = simulate_exciting(sc, 1500, seed=424242, u_frac=0.9)
    cal = one_step_calibration(shipped, held.x, held.y, held.u)
    assert 0.90 <= cal["coverage_95"] <= 0.99
    assert 0.90 <= cal["coverage_95_joint"] <= 0.99
    assert cal["rmse"] < 0.04 and cal["x_rmse"] < 0.03


def test_sensitivities_carried_through_the_filter_track_its_derivative():
    """The partials of `sensitivities`, composed by the recursive-prediction-error recursion the core
    Adapter runs (AdaptConfig.recursive: psi' = (I - K C)(dzp + A psi) - K dCz), give d o_mean / d theta
    through the whole filter, far better than the fixed-belief partials alone. Reference: finite
    differences of a whole EKF run at theta +- h."""
    from cfdash.core.models.base import update

    sc = get_scenario("nominal")
    data = simulate_exciting(sc, 40, seed=99, u_frac=0.9)
    m = model_from_checkpoint(ASSET)
    th = m.get_params()

    def run(theta, record=False):
        m.set_params(theta)
        b = Belief(np.array([0.0, 0.0]), 1e-4 * np.eye(2))
        psi = np.zeros((2, len(theta)))
        jac = jac_fixed = None
        for t in range(40):
            u = float(data.u[t])
            pr = predict(m, b, u, t)
            if record:
                _, dzp, dCz, A, C = m.sensitivities(b, u)
                np.testing.assert_allclose(C, pr.C, atol=1e-12)
                dzp_tot = dzp + A @ psi
                jac, jac_fixed = dCz + C @ dzp_tot, dCz + C @ dzp
                K = pr.z_cov @ C.T @ np.linalg.inv(pr.o_cov)
                psi = (np.eye(2) - K @ C) @ dzp_tot - K @ dCz
            if t < 39:
                b = update(m, pr, data.y[t + 1])
        return pr.o_mean, jac, jac_fixed

    h = 1e-6
    fd = np.zeros((2, len(th)))
    for k in range(len(th)):
        e = np.zeros(len(th))
        e[k] = h
        fd[:, k] = (run(th + e)[0] - run(th - e)[0]) / (2 * h)
    _, j_sens, j_fixed = run(th, record=True)
    err_s = np.linalg.norm(j_sens - fd) / np.linalg.norm(fd)
    err_f = np.linalg.norm(j_fixed - fd) / np.linalg.norm(fd)
    assert err_s < 0.1 and err_s < 0.5 * err_f


@pytest.mark.parametrize("adapt", ["skip", "head"])
def test_sensitivities_match_finite_differences(adapt):
    m = model_from_checkpoint(ASSET, adapt=adapt)
    b, u = _belief(), 0.6
    zp, dzp, dod, A, C = m.sensitivities(b, u)
    th = m.get_params()
    h = 1e-6
    for k in range(0, len(th), max(1, len(th) // 12)):
        e = np.zeros(len(th))
        e[k] = h
        m.set_params(th + e)
        Ap, Bp, cp = m.transition(b.mean, u, 0)
        fp = Ap @ b.mean + Bp[:, 0] * u + cp
        Cp, dp = m.observation(zp, 0)
        op = Cp @ zp + dp
        m.set_params(th - e)
        Am, Bm, cm = m.transition(b.mean, u, 0)
        fm = Am @ b.mean + Bm[:, 0] * u + cm
        Cm, dm = m.observation(zp, 0)
        om = Cm @ zp + dm
        np.testing.assert_allclose(dzp[:, k], (fp - fm) / (2 * h), atol=1e-7)
        np.testing.assert_allclose(dod[:, k], (op - om) / (2 * h), atol=1e-7)
    m.set_params(th)
    A0, _, _ = m.transition(b.mean, u, 0)
    np.testing.assert_allclose(A, A0)
    Sa, Sb, Sc = m.structural_matrices()
    assert Sa.shape == (2, 2) and Sb.shape == (2, 1) and Sc.shape == (2, 2)
    assert np.all(np.abs(np.linalg.eigvals(Sa)) < 1.1)


@pytest.mark.parametrize("adapt", ["skip", "head"])
def test_mean_only_gradient_is_the_fisher_score(adapt):
    m = model_from_checkpoint(ASSET, adapt=adapt)
    b, u, y = _belief(), 0.6, np.array([0.55, -0.05])
    full = m.pred_loglik_grad(b, u, y, 0)
    part = m.pred_loglik_grad(b, u, y, 0, full=False)
    np.testing.assert_allclose(part.jac, full.jac)
    np.testing.assert_allclose(part.grad, full.jac.T @ np.linalg.solve(full.o_cov, full.innov), atol=1e-9)
    assert part.logp == full.logp


def test_structural_matrices_are_a_least_squares_stand_in(shipped):
    m = shipped
    A, B, C = m.structural_matrices()
    Ao, Bo, Co = m.structural_matrices("origin")
    # the plant's tanh bend (slope 1 at 0, ~0.4 at |x1| = 1.2) is averaged: A11 below its value at 0
    assert A[0, 0] < Ao[0, 0] - 0.01
    np.testing.assert_allclose(B, Bo, atol=0.01)
    np.testing.assert_allclose(C, Co, atol=0.01)
    z = np.array([0.3, -0.4])
    f = (lambda t: t[0] @ z + t[1][:, 0] * 0.5 + t[2])(m.transition(z, 0.5, 0))
    assert np.abs(A @ z + B[:, 0] * 0.5 - f).max() < 0.02
