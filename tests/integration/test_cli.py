"""The command-line contract (SPEC section 5) through the installed `cfdash` entry point."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cfdash.core.metrics import METRIC_KEYS

CFDASH = shutil.which("cfdash") or str(Path(sys.executable).with_name("cfdash"))
CONTRACT = Path(__file__).resolve().parents[3] / "shared" / "tools" / "contract_check.py"


def _run(*args, ok=True):
    p = subprocess.run([CFDASH, *args], capture_output=True, text=True, timeout=600)
    if ok:
        assert p.returncode == 0, p.stderr[-500:]
    return p


def test_run_json_is_one_object_with_every_metric():
    p = _run("run", "--scenario", "abrupt", "--controller", "cf", "--seed", "0", "--steps", "360", "--json")
    o = json.loads(p.stdout)
    assert {k: o[k] for k in ("scenario", "controller", "model", "seed", "steps")} == \
        {"scenario": "abrupt", "controller": "cf", "model": "linear", "seed": 0, "steps": 360}
    assert list(o["metrics"]) == METRIC_KEYS


def test_compare_json_and_table():
    p = _run("compare", "--scenario", "gradual", "--controllers", "nominal,oracle", "--seeds", "0-1", "--steps", "330",
             "--json")
    o = json.loads(p.stdout)
    assert o["seeds"] == [0, 1] and set(o["controllers"]) == {"nominal", "oracle"}
    assert len(o["controllers"]["oracle"]["per_seed"]) == 2
    mean = o["controllers"]["oracle"]["mean"]["rmse_x1_pre"]
    per = [s["rmse_x1_pre"] for s in o["controllers"]["oracle"]["per_seed"]]
    assert mean == pytest.approx(sum(per) / 2)
    t = _run("compare", "--scenario", "gradual", "--controllers", "nominal", "--seeds", "3", "--steps", "330",
             "--quiet").stdout
    assert "nominal" in t and "rmse_x1_post" in t and not t.lstrip().startswith("{")


def test_bad_input_exits_2_naming_the_field(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text(json.dumps({"plant": {"A": [[1, 0]], "B": [[0.05], [0.1]], "C": [[1, 0], [0, 1]]}}))
    p = _run("run", "--scenario-file", str(f), "--controller", "nominal", "--json", ok=False)
    assert p.returncode == 2 and "plant.A" in p.stderr and "Traceback" not in p.stderr and p.stdout == ""
    p = _run("compare", "--scenario", "abrupt", "--controllers", "cf,bogus", "--seeds", "0", ok=False)
    assert p.returncode == 2 and "bogus" in p.stderr
    p = _run("run", "--scenario", "nope", "--json", ok=False)
    assert p.returncode == 2 and "scenario" in p.stderr


@pytest.mark.slow  # the external checker runs the CLI many times (about 8 s)
@pytest.mark.skipif(not CONTRACT.exists(), reason=f"external checker not found at {CONTRACT}")
def test_external_contract_check_holds():
    p = subprocess.run([sys.executable, str(CONTRACT), "--cfdash", CFDASH], capture_output=True, text=True, timeout=900)
    assert p.returncode == 0 and p.stdout.strip().endswith("holds"), p.stdout
