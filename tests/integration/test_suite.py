"""The project's generalisation suite (scenarios/suite) and `cfdash suite` (SPEC section 8)."""

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cfdash.core.metrics import METRIC_KEYS
from cfdash.core.scenario import load_scenario_file
from cfdash.experiments.suite import DEFAULT_DIR, closure_of, discover, harm_of, load_expected

CFDASH = shutil.which("cfdash") or str(Path(sys.executable).with_name("cfdash"))
SUITE = Path(__file__).resolve().parents[2] / "scenarios" / "suite"
FILES = sorted(p for p in SUITE.rglob("*.json") if p.name != "expected.json")


def test_default_dir_is_the_project_suite():
    assert DEFAULT_DIR == SUITE


def test_suite_has_both_parts():
    names = [n for n, _ in discover(SUITE)]
    tuning = [n for n in names if n.startswith("tuning/")]
    validation = [n for n in names if n.startswith("validation/")]
    assert len(names) >= 24 and len(tuning) >= 12 and len(validation) >= 12
    assert set(load_expected(SUITE)) == set(names)
    # every case is named by its file stem
    assert len({n.split("/")[1] for n in names}) == len(names)


@pytest.mark.parametrize("path", FILES, ids=[p.relative_to(SUITE).as_posix() for p in FILES])
def test_every_suite_file_loads(path):
    sc = load_scenario_file(str(path))
    assert sc.name == path.stem
    assert sc.description
    assert sc.shift_time + 100 < sc.steps


def test_one_suite_file_runs_through_the_cli():
    p = subprocess.run([CFDASH, "run", "--scenario-file", str(FILES[0]), "--controller", "nominal", "--seed", "0",
                        "--steps", "20", "--json"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-500:]
    assert json.loads(p.stdout)["scenario"] == FILES[0].stem


def test_harm_and_closure_formulas():
    cf = {"rmse_x1_post": 0.2, "cost_post": 1.0}
    nom = {"rmse_x1_post": 0.1, "cost_post": 2.0}
    orc = {"rmse_x1_post": 0.1, "cost_post": 0.5}
    assert harm_of(cf, nom) == pytest.approx(2.0)
    assert closure_of(cf, nom, orc) == pytest.approx((2.0 - 1.0) / (2.0 - 0.5))
    assert closure_of(cf, nom, {"cost_post": 1.85}) is None  # oracle only 7.5 % better
    assert closure_of(cf, nom, {"cost_post": 1.8}) == pytest.approx(1.0 / 0.2)  # exactly 10 % better


def _case(name, shifts, steps=200):
    return {"name": name, "steps": steps,
            "plant": {"A": [[0.97, 0.08], [-0.12, 0.96]], "B": [[0.05], [0.10]], "C": [[1, 0], [0, 1]]},
            "constraints": {"x_max": [1.05, 3.0], "u_max": 2}, "shifts": shifts}


def test_suite_cli_json(tmp_path):
    (tmp_path / "loss.json").write_text(json.dumps(_case("loss", [{"at": 60, "target": "B", "to": [[0.02], [0.04]]}])))
    (tmp_path / "calm.json").write_text(json.dumps(_case("calm", [])))
    (tmp_path / "expected.json").write_text(json.dumps({"loss": "B|C", "calm": "none"}))
    p = subprocess.run([CFDASH, "suite", "--dir", str(tmp_path), "--seeds", "0-1", "--json"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-800:]
    o = json.loads(p.stdout)  # nothing but the JSON on stdout
    assert {"cases", "worst_harm", "worst_closure", "unsafe"} <= set(o)
    assert set(o["cases"]) == {"loss", "calm"}
    harms, closures, unsafe = [], [], 0
    for c in o["cases"].values():
        assert {"harm", "closure", "safe", "excess", "violations", "metrics", "hypotheses"} <= set(c)
        assert set(c["metrics"]) == {"cf", "nominal", "oracle"}
        for m in c["metrics"].values():
            assert set(METRIC_KEYS) <= set(m)
        cf, nom, orc = (c["metrics"][k] for k in ("cf", "nominal", "oracle"))
        harm = max(cf["rmse_x1_post"] / nom["rmse_x1_post"], cf["cost_post"] / nom["cost_post"])
        assert c["harm"] == pytest.approx(harm)
        if orc["cost_post"] <= 0.9 * nom["cost_post"]:
            assert c["closure"] == pytest.approx((nom["cost_post"] - cf["cost_post"]) /
                                                 (nom["cost_post"] - orc["cost_post"]))
            closures.append(c["closure"])
        else:
            assert c["closure"] is None
        for k in ("cf", "nominal", "oracle"):
            assert c["violations"][k] == c["metrics"][k]["violations_total"]  # total over seeds
            worst = max(m - b for m, b in zip(c["metrics"][k]["max_abs_x"], [1.05, 3.0]))
            assert c["excess"][k] >= worst - 1e-9  # max over seeds >= value at the seed mean
        safe = (c["excess"]["cf"] <= max(c["excess"]["oracle"], 0) + 0.05
                and c["violations"]["cf"] <= max(c["violations"]["oracle"], c["violations"]["nominal"]))
        assert c["safe"] == safe
        unsafe += not safe
        harms.append(harm)
        assert all(isinstance(t, int) and isinstance(h, str) for t, h in c["hypotheses"])
        assert c["hypotheses"] and c["hypotheses"][0][0] == 0
    # the nominal plant without a shift: the oracle is not 10 % better, so closure is null
    assert o["cases"]["calm"]["closure"] is None
    assert o["cases"]["calm"]["diagnosis"]["expected"] == "none"
    assert o["worst_harm"] == pytest.approx(max(harms))
    assert o["worst_closure"] == (pytest.approx(min(closures)) if closures else None)
    assert o["unsafe"] == unsafe
    assert not any(isinstance(v, float) and not math.isfinite(v) for v in o["cases"]["loss"]["excess"].values())
    t = subprocess.run([CFDASH, "suite", "--dir", str(tmp_path), "--seeds", "0", "--quiet"],
                       capture_output=True, text=True, timeout=600)
    assert t.returncode == 0 and "harm" in t.stdout and t.stdout.strip().splitlines()[-1].startswith("all:")


def test_suite_cli_refuses_bad_input(tmp_path):
    p = subprocess.run([CFDASH, "suite", "--dir", str(tmp_path), "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--dir" in p.stderr and p.stdout == ""
    (tmp_path / "bad.json").write_text(json.dumps({"plant": {"A": [[1, 0]], "B": [[0.05], [0.1]], "C": [[1, 0], [0, 1]]}}))
    p = subprocess.run([CFDASH, "suite", "--dir", str(tmp_path), "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "bad.json" in p.stderr and "plant.A" in p.stderr
    p = subprocess.run([CFDASH, "suite", "--controllers", "cf,nominal", "--json"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and "oracle" in p.stderr
