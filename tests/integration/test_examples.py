"""The shipped examples run as a user would run them, and every example scenario file is valid."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import cfdash
from cfdash.core.scenario import load_scenario_file

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def test_quickstart_runs_and_writes_its_files(tmp_path):
    p = subprocess.run([sys.executable, str(EXAMPLES / "quickstart.py"), str(tmp_path)], capture_output=True,
                       text=True, timeout=300, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-1000:]
    lines = p.stdout.splitlines()
    assert lines[0].startswith("900 steps, rmse_x1_post = ")
    assert lines[0].split("rmse_x1_post = ")[1][:6] == lines[1].split("= ")[1][:6]   # recomputed = reported
    assert "hypothesis 'A'" in p.stdout
    assert (tmp_path / "abrupt-cf.parquet").stat().st_size > 10_000
    assert (tmp_path / "abrupt-cf.png").read_bytes()[:4] == b"\x89PNG"


def test_gym_example_runs():
    pytest.importorskip("gymnasium")
    p = subprocess.run([sys.executable, str(EXAMPLES / "gym_episode.py")], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-1000:]
    assert "random: 900 steps" in p.stdout and "cf: 900 steps" in p.stdout


@pytest.mark.parametrize("path", sorted((EXAMPLES / "scenarios").glob("*.json")), ids=lambda p: p.stem)
def test_example_scenario_files_load_and_run(path):
    sc = load_scenario_file(str(path))
    assert sc.description and sc.shifts
    run = cfdash.simulate(path, controller="cf", seed=0, steps=40)
    assert run.steps == 40 and run.scenario.name == sc.name
