"""`cfdash plot RUN --out fig.png|svg` from every input format."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import cfdash
from cfdash.experiments.plot import plot_table, shift_times

CFDASH = shutil.which("cfdash") or str(Path(sys.executable).with_name("cfdash"))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("plot")
    run = cfdash.simulate("abrupt-tight", controller="cf", seed=0, steps=420, rrd=d / "run.rrd")
    run.to_parquet(d / "run.parquet")
    run.to_csv(d / "run.csv")
    run.to_jsonl(d / "run.jsonl")
    return d, run


def _check(data: bytes, fig: str) -> None:
    if fig.endswith(".png"):
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 50_000
    else:
        assert b"<svg" in data[:2000] and b"adapts A" in data      # the hypothesis is annotated


@pytest.mark.parametrize("src, fig", [("run.parquet", "a.png"), ("run.rrd", "b.svg")])
def test_cfdash_plot_writes_png_and_svg(files, src, fig):
    d, _ = files
    p = subprocess.run([CFDASH, "plot", str(d / src), "--out", str(d / fig)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-500:]
    _check((d / fig).read_bytes(), fig)


@pytest.mark.parametrize("src, fig", [("run.jsonl", "c.png"), ("run.csv", "d.svg")])
def test_every_input_format_plots(files, src, fig):
    from cfdash.tables import read_table

    d, _ = files
    plot_table(read_table(str(d / src)), str(d / fig))
    _check((d / fig).read_bytes(), fig)


def test_the_shift_is_found_and_bad_outputs_are_refused(files, tmp_path):
    d, run = files
    assert shift_times(run.to_arrow()) == [300]
    with pytest.raises(ValueError, match="--out"):
        plot_table(run.to_arrow(), str(tmp_path / "x.jpg"))
    p = subprocess.run([CFDASH, "plot", str(d / "run.parquet"), "--out", str(tmp_path / "x.gif")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--out" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([CFDASH, "plot", str(tmp_path / "nope.parquet"), "--out", str(tmp_path / "x.png")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "RUN" in p.stderr and "Traceback" not in p.stderr
