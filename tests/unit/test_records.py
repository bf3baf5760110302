"""The typed step record: its JSON form round-trips, and programs that read records as mappings of
that JSON form (SPEC section 9's `run.records`) can index them by field name."""

import json

import pytest

from cfdash.core.records import StepRecord
from cfdash.core.registry import get_scenario, make_loop


@pytest.fixture(scope="module")
def rec() -> StepRecord:
    loop = make_loop(get_scenario("abrupt").with_steps(20), "cf")
    return [loop.step() for _ in range(20)][-1]


def test_json_round_trip(rec: StepRecord) -> None:
    d = json.loads(rec.to_json())
    assert StepRecord.from_json(rec.to_json()) == rec and StepRecord.from_dict(d) == rec
    assert d["timing"]["total_us"] == rec.timing.total_us and d["bounds"]["x_tight"] == rec.bounds.x_tight


def test_records_read_like_their_json_mapping(rec: StepRecord) -> None:
    d = rec.to_dict()
    assert rec["timing"]["total_us"] == d["timing"]["total_us"]
    assert rec["bounds"]["u_max"] == d["bounds"]["u_max"] and rec["plan"]["u"] == d["plan"]["u"]
    assert set(rec.keys()) == set(d) and "shifts" not in rec and rec.get("shifts") is None
    with pytest.raises(KeyError):
        rec["no-such-field"]
