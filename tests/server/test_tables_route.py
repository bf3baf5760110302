"""`GET /runs/{id}/telemetry.parquet` and `.csv`: the run's per-step table, the same columns as
`cfdash run --out` (SPEC section 9)."""

from __future__ import annotations

import io
import json

import pyarrow.csv as pcsv
import pyarrow.parquet as pq
from srv_helpers import wait_for

import cfdash
from cfdash.core.records import StepRecord
from cfdash.tables import to_arrow


def _finished_run(client, steps=120, **over):
    body = {"scenario": "abrupt", "controller": "cf", "seed": 0, "steps": steps, "rate_hz": None, **over}
    r = client.post("/runs", json=body)
    assert r.status_code == 201, r.text
    rid = r.json()["id"]
    wait_for(lambda: client.get(f"/runs/{rid}").json()["state"] == "finished")
    return rid


def test_parquet_and_csv_tables_of_a_run(client):
    rid = _finished_run(client)
    r = client.get(f"/runs/{rid}/telemetry.parquet")
    assert r.status_code == 200 and r.headers["x-next-since"] == "120"
    assert r.headers["content-type"].startswith("application/vnd.apache.parquet")
    t = pq.read_table(io.BytesIO(r.content))
    recs = client.get(f"/runs/{rid}/telemetry", params={"limit": 1000}).json()
    assert t.num_rows == 120 and t.equals(to_arrow([StepRecord.from_dict(d) for d in recs]))
    # the same columns as the Python API's table of the same run
    local = cfdash.simulate("abrupt", controller="cf", seed=0, steps=120).to_arrow()
    assert t.column_names == local.column_names
    assert t.column("x1").equals(local.column("x1")) and t.column("hypothesis").equals(local.column("hypothesis"))
    c = client.get(f"/runs/{rid}/telemetry.csv", params={"since": 100, "limit": 7})
    assert c.status_code == 200 and c.headers["content-type"].startswith("text/csv")
    assert c.headers["x-next-since"] == "107"
    ct = pcsv.read_csv(io.BytesIO(c.content))
    assert ct.column("t").to_pylist() == list(range(100, 107)) and ct.column_names == t.column_names


def test_a_live_shift_is_in_the_table_and_bad_requests_are_refused(client):
    r = client.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": None, "rate_hz": 200})
    rid = r.json()["id"]
    wait_for(lambda: client.get(f"/runs/{rid}").json()["t"] > 5)
    at = client.post(f"/runs/{rid}/shifts", json={"target": "A", "to": [[0.9, 0.24], [-0.18, 0.91]]}).json()["applies_at"]
    wait_for(lambda: client.get(f"/runs/{rid}").json()["t"] > at + 1)
    t = pq.read_table(io.BytesIO(client.get(f"/runs/{rid}/telemetry.parquet").content))
    shifts = dict(zip(t.column("t").to_pylist(), t.column("shifts").to_pylist()))
    assert json.loads(shifts[at])[0]["target"] == "A" and shifts[at - 1] is None
    assert client.post(f"/runs/{rid}/stop").status_code == 200
    assert client.get("/runs/nope/telemetry.parquet").status_code == 404
    assert client.get("/runs/nope/telemetry.csv").status_code == 404
    assert client.get(f"/runs/{rid}/telemetry.csv", params={"limit": 0}).status_code == 422
    empty = client.get(f"/runs/{rid}/telemetry.parquet", params={"since": 10**9})
    assert empty.status_code == 200 and pq.read_table(io.BytesIO(empty.content)).num_rows == 0
