"""benchmarks/suite_table.py: the README's suite rows from a suite output, on a small one written by hand."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "suite_table.py"


def _case(harm, closure, safe, viol, orc=(1.0, 1.0)):
    nominal = {"rmse_x1_post": 0.1, "cost_post": 1.0}
    oracle = {"rmse_x1_post": 0.1 * orc[0], "cost_post": orc[1]}
    return {"harm": harm, "closure": closure, "safe": safe, "violations": {"cf": viol, "nominal": 0, "oracle": 0},
            "metrics": {"cf": {}, "nominal": nominal, "oracle": oracle}}


def _suite(cases):
    parts = {"tuning": {"cases": 3, "unsafe": 1, "identifiable_rate": 0.5, "no_shift_stay_none_rate": None}}
    return {"cases": cases, "parts": parts}


def test_rows_count_harm_oracle_relative_and_closure(tmp_path):
    new = {"tuning/a": _case(1.02, 0.9, True, 0),
           "tuning/b": _case(1.20, None, True, 0, orc=(1.0, 1.25)),    # harmful, but no more than the oracle
           "tuning/c": _case(1.30, 0.5, False, 7)}
    base = dict(new, **{"tuning/c": _case(1.30, 0.5, True, 0)})
    (tmp_path / "new.json").write_text(json.dumps(_suite(new)))
    (tmp_path / "base.json").write_text(json.dumps(_suite(base)))
    out = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "new.json"), "--base", str(tmp_path / "base.json")],
                         capture_output=True, text=True, check=True).stdout
    row = [ln for ln in out.splitlines() if ln.startswith("| tuning")][0]
    assert row == "| tuning | 3 | 1.30 (c) | 1 / 3 | 2 / 3 | 1 / 2 | 1 | 0.50 | - |", row
    changed = out.split("changed against", 1)[1]
    assert "tuning/c: harm 1.30 -> 1.30, closure 0.50 -> 0.50, violations 0 -> 7, safe True -> False" in changed
    assert "tuning/a" not in changed and "tuning/b" not in changed
