"""`cfdash.simulate` and the flat table (SPEC section 9): columns, metrics recomputed from the columns,
the same table through every writer, the scenario given every way, and the documented column list."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import cfdash
from cfdash.core.metrics import TRANSIENT
from cfdash.core.scenario import ScenarioError
from cfdash.tables import read_table

DOCS = Path(__file__).resolve().parents[2] / "docs"


@pytest.fixture(scope="module")
def run():
    return cfdash.simulate("abrupt", controller="cf", seed=0)


def test_the_table_has_900_rows_and_the_post_rmse_follows_from_its_columns(run):
    pd = pytest.importorskip("pandas")
    df = run.to_pandas()
    assert isinstance(df, pd.DataFrame) and len(df) == 900 == run.steps
    assert {"x1", "x2", "u", "r", "surprise_norm", "cfi", "hypothesis"} <= set(df.columns)
    assert list(df.t) == list(range(900))
    post = df[df.t >= 300 + TRANSIENT]
    assert np.sqrt(np.mean((post.x1 - post.r) ** 2)) == pytest.approx(run.metrics["rmse_x1_post"], rel=1e-12)
    cost = 8 * (post.x1 - post.r) ** 2 + 3 * post.x2 ** 2 + 0.05 * post.u ** 2
    assert cost.mean() == pytest.approx(run.metrics["cost_post"], rel=1e-12)
    assert int(df.violation.sum()) == run.metrics["violations"]
    assert df.cfi.max() == pytest.approx(run.metrics["cfi_max"])
    # the abrupt shift is listed at t = 300, and cf's hypothesis bank decides for A after it
    assert json.loads(df.shifts[300])[0]["target"] == "A" and df.shifts.drop(index=300).isna().all()
    assert set(df.hypothesis[:300]) == {"none"} and df.hypothesis.iloc[-1] == "A"
    scores = df[[c for c in df.columns if c.startswith("hypothesis_score_")]]
    assert {"hypothesis_score_none", "hypothesis_score_A", "hypothesis_score_C"} <= set(scores.columns)
    assert scores.columns[0] == "hypothesis_score_none"
    assert np.allclose(scores.sum(axis=1), 1.0)


def test_arrays_keep_the_shapes_of_the_record(run):
    a = run.arrays()
    assert a["x"].shape == (900, 2) and a["z_cov"].shape == (900, 2, 2) and a["u"].shape == (900,)
    assert a["plan_x"].shape == (900, 10, 2) and a["plan_u"].shape == (900, 10)
    assert np.array_equal(a["x"][:, 0], np.array([r.x[0] for r in run.records]))
    assert np.array_equal(a["total_us"], np.array([r.timing.total_us for r in run.records]))
    t = run.to_arrow(plan=True)
    assert "plan_x1_1" in t.column_names and "plan_beta2_10" in t.column_names
    assert np.array_equal(t.column("plan_u_3").to_numpy(), a["plan_u"][:, 2])


def test_parquet_csv_and_jsonl_give_the_same_table(run, tmp_path):
    ref = run.to_arrow()
    run.to_parquet(tmp_path / "r.parquet")
    run.to_csv(tmp_path / "r.csv")
    run.to_jsonl(tmp_path / "r.jsonl")
    assert pq.read_table(tmp_path / "r.parquet").equals(ref)
    assert read_table(str(tmp_path / "r.jsonl")).equals(ref)
    csv = read_table(str(tmp_path / "r.csv"))
    assert csv.column_names == ref.column_names and csv.num_rows == 900
    for name in ("x1", "u", "surprise_norm", "cfi", "total_us"):
        assert np.array_equal(csv.column(name).to_numpy(), ref.column(name).to_numpy()), name   # exact decimals
    assert csv.column("hypothesis").to_pylist() == ref.column("hypothesis").to_pylist()
    with pytest.raises(ValueError, match="must end in .parquet"):
        run.to_parquet(tmp_path / "r.csv")


def test_the_scenario_may_be_a_name_a_dict_a_path_or_a_scenario(tmp_path):
    from cfdash.core.registry import get_scenario

    sc = get_scenario("gradual")
    f = tmp_path / "case.json"
    f.write_text(json.dumps(sc.to_dict()))
    runs = [cfdash.simulate(s, controller="nominal", seed=1, steps=60)
            for s in ("gradual", sc, sc.to_dict(), str(f), f)]
    xs = [r.arrays()["x"] for r in runs]
    assert all(np.array_equal(xs[0], x) for x in xs[1:])
    with pytest.raises(ValueError, match="steps"):
        cfdash.simulate("abrupt", steps=0)
    with pytest.raises(ValueError, match="controller"):
        cfdash.simulate("abrupt", controller="bogus", steps=5)
    with pytest.raises(ScenarioError, match="plant"):
        cfdash.simulate({"name": "x"}, steps=5)


def test_a_run_without_records_says_so():
    r = cfdash.simulate("nominal", controller="nominal", steps=20, keep_records=False)
    assert r.steps == 20 and r.records == [] and r.metrics["rmse_x1_pre"] > 0
    with pytest.raises(ValueError, match="kept no records"):
        r.to_arrow()


def test_every_column_is_in_the_docs(run):
    text = (DOCS / "tables.md").read_text()
    documented = set(re.findall(r"`([a-z_0-9<>]+)`", text))
    for col in run.to_arrow(plan=True).column_names:
        m = re.match(r"^plan_(x1|x2|u|beta1|beta2)_\d+$", col)
        generic = (f"plan_{m[1]}_<k>" if m else "hypothesis_score_<name>" if col.startswith("hypothesis_score_")
                   else re.sub(r"\d+$", "<i>", col))
        assert col in documented or generic in documented, col
