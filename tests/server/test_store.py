"""TelemetryStore: pages from the ring and from the file agree with what was appended."""

from __future__ import annotations

import json
import math

from cfdash.telemetry.store import TelemetryStore, encode


def test_pages_from_ring_and_file_match_the_appended_records(tmp_path):
    st = TelemetryStore(str(tmp_path / "t.jsonl"), ring=16, index_every=5)
    recs = [{"t": i, "x": [i * 0.5, -i], "tag": "a" * (i % 7)} for i in range(203)]
    for r in recs:
        st.append(r)
    assert len(st) == 203
    for since, limit in [(0, 1), (0, 203), (3, 11), (150, 60), (187, 16), (190, 100), (202, 5), (203, 5), (500, 5)]:
        got = [json.loads(s) for s in st.read(since, limit)]
        assert got == recs[since:since + limit], (since, limit)
    st.close()
    assert [json.loads(s) for s in st.read(0, 1000)] == recs   # after close: from the file only


def test_non_finite_values_become_null_and_the_json_is_strict(tmp_path):
    st = TelemetryStore(str(tmp_path / "t.jsonl"))
    line = st.append({"t": 0, "v": math.nan, "w": [1.0, math.inf], "d": {"z": -math.inf}})
    assert json.loads(line) == {"t": 0, "v": None, "w": [1.0, None], "d": {"z": None}}
    assert "NaN" not in line and "Infinity" not in line
    assert encode({"a": 1}) == '{"a":1}'


def test_memory_is_bounded_the_ring_keeps_only_the_newest(tmp_path):
    st = TelemetryStore(str(tmp_path / "t.jsonl"), ring=8, index_every=64)
    for i in range(10_000):
        st.append({"t": i})
    assert len(st._ring) == 8
    assert len(st._index) == 10_000 // 64 + 1
    assert json.loads(st.read(9_999, 1)[0]) == {"t": 9_999}
    assert json.loads(st.read(4_321, 1)[0]) == {"t": 4_321}


def test_reopen_reads_complete_lines_only(tmp_path):
    p = tmp_path / "t.jsonl"
    st = TelemetryStore(str(p), ring=4, index_every=3)
    for i in range(50):
        st.append({"t": i})
    st.close()
    with open(p, "ab") as f:
        f.write(b'{"t":50,"x":[1.0,')          # what a SIGKILL mid-write leaves
    ro = TelemetryStore.reopen(str(p), index_every=3)
    assert len(ro) == 50
    assert [json.loads(s)["t"] for s in ro.read(44, 100)] == list(range(44, 50))
    assert [json.loads(s)["t"] for s in ro.read(7, 4)] == [7, 8, 9, 10]
