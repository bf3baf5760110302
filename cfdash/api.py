"""The Python API: `cfdash.simulate(...)` runs one closed loop and returns a `Run` (docs/python.md).

    import cfdash
    run = cfdash.simulate("abrupt", controller="cf", model="linear", seed=0)
    run.metrics            # the SPEC section-4 metrics (the same dict as `cfdash run --json`)
    run.records            # the step records (cfdash.core.records.StepRecord), one per step
    run.arrays()           # one numpy array per field, leading axis = step
    run.to_pandas()        # the flat table (cfdash.tables), one row per step
    run.to_parquet("run.parquet"); run.to_csv("run.csv"); run.to_jsonl("run.jsonl")

The scenario is a registered name, a `Scenario`, a scenario dict (the scenario-file format) or the
path of a scenario file. A scenario's own shifts are listed on the records at the step they apply
(`record.shifts`, the `shift` column), as a server run lists the shifts injected into it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .core.loop import Sink
from .core.records import StepRecord
from .core.registry import get_scenario, make_loop, scenario_names
from .core.scenario import Scenario, ScenarioError, load_scenario_file, parse_scenario

if TYPE_CHECKING:
    import pandas
    import pyarrow

ScenarioLike = str | os.PathLike | Scenario | Mapping[str, Any]


def resolve_scenario(scenario: ScenarioLike) -> Scenario:
    """A `Scenario` from a registered name, a scenario dict, a scenario file's path or a `Scenario`."""
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, Mapping):
        return parse_scenario(dict(scenario))
    if isinstance(scenario, os.PathLike) or (isinstance(scenario, str) and (
            scenario not in scenario_names() and (scenario.endswith(".json") or os.sep in scenario))):
        return load_scenario_file(os.fspath(scenario))
    if isinstance(scenario, str):
        return get_scenario(scenario)
    raise ScenarioError("scenario", f"must be a registered name, a Scenario, a dict or a path, "
                                    f"got {type(scenario).__name__}")


@dataclass(frozen=True)
class Run:
    """One finished closed loop: its labels, SPEC section-4 metrics and step records."""

    scenario: Scenario
    controller: str
    model: str
    seed: int
    metrics: dict[str, Any]
    records: list[StepRecord] = field(repr=False)

    steps: int = 0

    def _need_records(self) -> None:
        if len(self.records) != self.steps:
            raise ValueError("records: this run kept no records (simulate(..., keep_records=False))")

    def to_dict(self) -> dict[str, Any]:
        """What `cfdash run --json` prints."""
        return {"scenario": self.scenario.name, "controller": self.controller, "model": self.model,
                "seed": self.seed, "steps": self.steps, "metrics": self.metrics}

    def arrays(self) -> dict[str, np.ndarray]:
        """One numpy array per record field, leading axis = step (`x`: (T, 2), `z_cov`: (T, nz, nz),
        `plan_x`: (T, N, 2), ...; see `cfdash.tables.record_arrays`)."""
        from .tables import record_arrays

        self._need_records()
        return record_arrays(self.records)

    def to_arrow(self, plan: bool = False) -> pyarrow.Table:
        """The flat table (columns in docs/tables.md); `plan=True` adds the plan columns."""
        from .tables import to_arrow

        self._need_records()
        return to_arrow(self.records, plan=plan)

    def to_pandas(self, plan: bool = False) -> pandas.DataFrame:
        """The flat table as a pandas DataFrame (needs pandas: `pip install cfdash[pandas]`)."""
        try:
            import pandas  # noqa: F401
        except ImportError:
            raise ImportError("to_pandas needs pandas: pip install 'cfdash[pandas]' "
                              "(to_arrow() gives the same table without it)") from None
        return self.to_arrow(plan=plan).to_pandas()

    def to_parquet(self, path: str | os.PathLike, plan: bool = False) -> None:
        from .tables import write_table

        write_table(self.to_arrow(plan=plan), _suffixed(path, ".parquet"))

    def to_csv(self, path: str | os.PathLike, plan: bool = False) -> None:
        from .tables import write_table

        write_table(self.to_arrow(plan=plan), _suffixed(path, ".csv"))

    def to_jsonl(self, path: str | os.PathLike) -> None:
        """The records as JSON lines, the format of a server run's telemetry file."""
        from .tables import write_records

        self._need_records()
        write_records(self.records, _suffixed(path, ".jsonl"))


def _suffixed(path: str | os.PathLike, ext: str) -> str:
    p = os.fspath(path)
    if Path(p).suffix.lower() != ext:
        raise ValueError(f"path: must end in {ext}, got {p!r}")
    return p


class _Collector:
    """Keeps every record, tagged with the scenario's shifts at the step they apply, and passes the
    tagged record on to the downstream sinks."""

    def __init__(self, scenario: Scenario, sinks: Iterable[Sink], keep: bool = True):
        self.records: list[StepRecord] = []
        self.keep = keep
        self.sinks = list(sinks)
        self._due: dict[int, list[dict[str, Any]]] = {}
        for s in scenario.shifts:
            self._due.setdefault(s.at, []).append(s.to_dict())

    def __call__(self, rec: StepRecord) -> None:
        if rec.t in self._due:
            rec = rec.with_shifts(self._due[rec.t])
        if self.keep:
            self.records.append(rec)
        for s in self.sinks:
            s(rec)


def recording_id(scenario: str, controller: str, model: str, seed: int) -> str:
    """The Rerun recording id of a CLI or Python run: unique per scenario, controller, model and seed."""
    from .telemetry.rerun_sink import recording_id as rid

    return rid(scenario, controller, model, seed)


def simulate(scenario: ScenarioLike = "abrupt", controller: str = "cf", model: str = "linear", seed: int = 0,
             steps: int | None = None, *, rrd: str | os.PathLike | None = None, plan: bool = True,
             sinks: Iterable[Sink] = (), keep_records: bool = True) -> Run:
    """Run one closed loop and keep its step records.

    Args:
        scenario: a registered name ("abrupt", ...), a `Scenario`, a scenario dict or a scenario file path.
        controller: a registered controller ("cf", "nominal", "oracle", ...).
        model: the latent model family ("linear" or "deep").
        seed: the plant's noise seed (the same seed gives every controller the same noise).
        steps: override the scenario's length (its shifts stay where they are).
        rrd: also write a Rerun recording here.
        plan: keep the predicted plan on each record (`plan_*` columns with `to_pandas(plan=True)`).
        sinks: more callables handed each record (after the scenario's shifts are attached).
        keep_records: False keeps no records (a very long run whose table is not needed: `records` is empty).
    """
    sc = resolve_scenario(scenario)
    if steps is not None:
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps: must be an integer >= 1, got {steps!r}")
        sc = sc.with_steps(steps)
    down: list[Sink] = list(sinks)
    rec_sink = None
    if rrd is not None:
        from .telemetry.rerun_sink import RerunSink

        rec_sink = RerunSink(os.fspath(rrd), run_id=recording_id(sc.name, controller, model, seed),
                             scenario=sc, controller=controller)
        for sh in sc.shifts:    # the scenario's own shifts as text-log events, like injected ones
            rec_sink.on_shift({"t": 0, **sh.to_dict()})
        down.append(rec_sink)
    col = _Collector(sc, down, keep_records)
    try:
        loop = make_loop(sc, controller, model, seed, [col], plan_in_record=plan)
        res = loop.run()
    finally:
        if rec_sink is not None:
            rec_sink.close()
    return Run(sc, controller, model, seed, res.metrics, col.records, res.steps)
