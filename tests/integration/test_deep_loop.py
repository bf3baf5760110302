"""Golden closed loops with the deep SSSM (fixed seed) and the `train` / `run --model deep` commands."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cfdash.core.models.deep_checkpoint import model_from_checkpoint
from cfdash.core.registry import make_loop, run_closed_loop
from cfdash.core.scenario import parse_scenario
from cfdash.training.cache import pretrained_deep

A1 = [[0.97, 0.08], [-0.12, 0.96]]
A2 = [[0.90, 0.24], [-0.18, 0.91]]
B = [[0.05], [0.10]]
C0 = [[1.0, 0.0], [0.0, 1.0]]

# `fixed --model deep` (no adaptation): depends on the shipped checkpoint, the EKF, the tightening and
# the BMPC only. Regenerate with `python tests/integration/test_deep_loop.py` after a deliberate change.
GOLDEN_FIXED = {"rmse_x1_pre": 0.0609645, "rmse_x1_post": 0.2610069, "max_abs_u": 2.0}


def golden_scenario():
    return parse_scenario({"name": "golden-deep", "steps": 300,
                           "plant": {"A": A1, "B": B, "C": C0},
                           "shifts": [{"at": 60, "target": "A", "to": A2, "profile": "step"}]})


@pytest.fixture(scope="module")
def runs():
    sc = golden_scenario()
    return {c: run_closed_loop(sc, c, "deep", seed=0).metrics for c in ("fixed", "nominal", "cf", "oracle")}


def test_golden_fixed_deep_loop(runs):
    m = runs["fixed"]
    for k, v in GOLDEN_FIXED.items():
        assert m[k] == pytest.approx(v, rel=2e-3), k
    assert m["violations"] == 0 and m["qp_failures"] == 0


def test_cf_deep_adapts_within_the_rate_limit_and_beats_nominal(runs):
    cf, nom, orc = runs["cf"], runs["nominal"], runs["oracle"]
    assert cf["violations"] == 0 and cf["qp_failures"] == 0
    assert cf["cfi_max"] <= 1.0 + 1e-9 and cf["drift_max"] > 0
    assert cf["rmse_x1_post"] <= 0.6 * nom["rmse_x1_post"]
    assert cf["rmse_x1_post"] <= 2.5 * orc["rmse_x1_post"]
    assert cf["rmse_x1_pre"] <= 1.5 * orc["rmse_x1_pre"]


def test_deep_loop_is_deterministic_and_records_are_complete():
    sc = golden_scenario().with_steps(80)
    a, b = make_loop(sc, "cf", "deep", seed=4), make_loop(sc, "cf", "deep", seed=4)
    for _ in range(80):
        ra, rb = a.step(), b.step()
        assert ra.u == rb.u and ra.z_mean == rb.z_mean and ra.cfi == rb.cfi
    assert len(ra.z_mean) == pretrained_deep(sc).nz
    assert ra.plan is not None and np.array(ra.plan.x).shape == (10, 2)
    assert set(ra.to_dict()["timing"]) >= {"filter_us", "adapt_us", "qp_build_us", "qp_solve_us", "total_us"}


def test_cli_run_model_deep_prints_one_json_object():
    out = subprocess.run([sys.executable, "-m", "cfdash.cli", "run", "--scenario", "abrupt", "--controller", "cf",
                          "--model", "deep", "--steps", "120", "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["model"] == "deep" and d["steps"] == 120 and d["metrics"]["violations"] == 0


@pytest.mark.slow
def test_cli_train_writes_a_loadable_checkpoint(tmp_path):
    ck = tmp_path / "ck.npz"
    out = subprocess.run([sys.executable, "-m", "cfdash.cli", "train", "--out", str(ck), "--epochs", "1",
                          "--seed", "3", "--quiet", "--json"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["train"]["seed"] == 3 and d["train"]["epochs"] == 1
    assert 0.0 < d["calibration"]["deep"]["coverage_95"] <= 1.0
    m = model_from_checkpoint(ck)
    assert np.isfinite(m.transition(np.zeros(2), 0.1, 0)[0]).all()
    bad = subprocess.run([sys.executable, "-m", "cfdash.cli", "train", "--out", str(ck), "--epochs", "0"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--epochs" in bad.stderr


if __name__ == "__main__":
    m = run_closed_loop(golden_scenario(), "fixed", "deep", seed=0).metrics
    print({k: round(m[k], 7) for k in GOLDEN_FIXED})
