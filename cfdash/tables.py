"""Per-step tables: one flat column naming for every export (docs/tables.md lists the columns).

A run's step records (`cfdash.core.records.StepRecord`) become a table with one row per step. Vector
fields get 1-based suffixes (`x` -> x1, x2), dict fields are flattened by key, and the naming is the
same for `cfdash.simulate(...).to_pandas()`, `cfdash run --out`, `cfdash export`, and the server's
`GET /runs/{id}/telemetry.parquet` / `.csv`:

    t, x1, x2, y1, y2, r, u, z_mean1..z_mean<nz>, z_var1..z_var<nz> (diagonal of z_cov),
    x_hat1, x_hat2, surprise, surprise_norm, surprise_smoothed, alpha, eta, cfi, drift, delta_norm,
    hypothesis, hypothesis_score_<name> (one per hypothesis, "none" first, then sorted),
    beta1, beta2, x_max1, x_max2, u_max, x_tight1, x_tight2, violation, qp_status, qp_iters, fallback,
    filter_us, adapt_us, qp_build_us, qp_solve_us, total_us, shifts
    [plan columns, only on request: plan_x1_<k>, plan_x2_<k>, plan_u_<k>, plan_beta1_<k>, plan_beta2_<k>, k = 1..N]

`shifts` is the JSON list of the shifts that apply at that step (null elsewhere): a scenario's own
shifts in `cfdash.simulate` / `cfdash run` tables, the shifts injected live in a server run's. A hypothesis absent
from a step's scores reads 0 there (the scores are posterior probabilities that sum to 1 over the
hypotheses listed). Controllers without a hypothesis bank have no score columns and a null
`hypothesis`.

Readers: `read_table(path)` takes a table (.parquet, .csv), a server run's telemetry (.jsonl) or a
recording written by cfdash (.rrd, read with rerun's own reader, pyarrow only: no extra needed).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import pyarrow as pa

from .core.records import TIMING_FIELDS, StepRecord, decode_records, encode_record

# The .rrd entity whose rows are the step records (JSON, without the plan): what `read_table` reads back.
RRD_RECORDS_ENTITY = "/records"
RRD_RECORDS_FIELD = "record"

TABLE_SUFFIXES = (".parquet", ".csv", ".jsonl")
INPUT_SUFFIXES = (".parquet", ".csv", ".jsonl", ".rrd")


def score_column(name: str) -> str:
    return f"hypothesis_score_{name}"


def _hyp_order(names: Iterable[str]) -> list[str]:
    names = set(names)
    return (["none"] if "none" in names else []) + sorted(names - {"none"})


def record_arrays(records: Sequence[StepRecord]) -> dict[str, np.ndarray]:
    """One numpy array per field, leading axis = step (what `Run.arrays()` returns).

    Vectors keep their shape (`x`: (T, 2), `z_cov`: (T, nz, nz), `plan_x`: (T, N, 2) when the records
    carry plans); `bounds` and `timing` are flattened to `x_max`, `u_max`, `x_tight`, `filter_us`, ...;
    `hypothesis_scores` to `hypothesis_score_<name>`; strings (`hypothesis`, `qp_status`, `shifts`) are
    object arrays (`shifts`: the JSON of the record's `shifts`, None where it has none).
    """
    T = len(records)
    f64 = lambda v: np.asarray(v, dtype=np.float64)

    def mat(v: list, width: int = 2) -> np.ndarray:   # (T, k); an empty run keeps the documented widths
        return f64(v).reshape(T, -1) if T else np.zeros((0, width))

    out: dict[str, np.ndarray] = {
        "t": np.fromiter((r.t for r in records), dtype=np.int64, count=T),
        "x": mat([r.x for r in records]),
        "y": mat([r.y for r in records]),
        "r": f64([r.r for r in records]),
        "u": f64([r.u for r in records]),
        "z_mean": mat([r.z_mean for r in records], 0),
    }
    nz = out["z_mean"].shape[1]
    out["z_cov"] = f64([r.z_cov for r in records]).reshape(T, nz, nz)
    out["x_hat"] = mat([r.x_hat for r in records])
    for k in ("surprise", "surprise_norm", "surprise_smoothed", "alpha", "eta", "cfi", "drift", "delta_norm"):
        out[k] = f64([getattr(r, k) for r in records])
    out["hypothesis"] = np.array([r.hypothesis for r in records], dtype=object)
    names = _hyp_order({k for r in records if r.hypothesis_scores for k in r.hypothesis_scores})
    for n in names:
        out[score_column(n)] = f64([(r.hypothesis_scores or {}).get(n, 0.0) if r.hypothesis_scores is not None
                                    else math.nan for r in records])
    out["beta"] = mat([r.beta for r in records])
    out["x_max"] = mat([r.bounds.x_max for r in records])
    out["u_max"] = f64([r.bounds.u_max for r in records])
    out["x_tight"] = mat([r.bounds.x_tight for r in records])
    out["violation"] = np.array([r.violation for r in records], dtype=bool)
    out["qp_status"] = np.array([r.qp_status for r in records], dtype=object)
    out["qp_iters"] = np.fromiter((r.qp_iters for r in records), dtype=np.int64, count=T)
    out["fallback"] = np.array([r.fallback for r in records], dtype=bool)
    for k in TIMING_FIELDS:
        out[k] = f64([getattr(r.timing, k) for r in records])
    out["shifts"] = np.array([json.dumps(r.shifts) if r.shifts else None for r in records], dtype=object)
    if T and all(r.plan is not None for r in records):
        plans = [r.plan for r in records]
        out["plan_x"] = f64([p.x for p in plans if p is not None])
        out["plan_u"] = f64([p.u for p in plans if p is not None])
        out["plan_beta"] = f64([p.beta for p in plans if p is not None])
    return out


def _vec(name: str, a: np.ndarray) -> list[tuple[str, np.ndarray]]:
    return [(f"{name}{i + 1}", a[:, i]) for i in range(a.shape[1])]


def flat_columns(arrays: Mapping[str, np.ndarray], plan: bool = False) -> dict[str, np.ndarray]:
    """The flat table's columns, in their documented order, from `record_arrays`."""
    a = arrays
    cols: list[tuple[str, np.ndarray]] = [("t", a["t"])]
    cols += _vec("x", a["x"]) + _vec("y", a["y"]) + [("r", a["r"]), ("u", a["u"])]
    cols += _vec("z_mean", a["z_mean"])
    cols += _vec("z_var", np.diagonal(a["z_cov"], axis1=1, axis2=2))
    cols += _vec("x_hat", a["x_hat"])
    cols += [(k, a[k]) for k in ("surprise", "surprise_norm", "surprise_smoothed", "alpha", "eta", "cfi", "drift",
                                 "delta_norm", "hypothesis")]
    cols += [(k, v) for k, v in a.items() if k.startswith("hypothesis_score_")]
    cols += _vec("beta", a["beta"]) + _vec("x_max", a["x_max"]) + [("u_max", a["u_max"])]
    cols += _vec("x_tight", a["x_tight"])
    cols += [(k, a[k]) for k in ("violation", "qp_status", "qp_iters", "fallback", *TIMING_FIELDS, "shifts")]
    if plan and "plan_x" in a:
        N = a["plan_x"].shape[1]
        for k in range(N):
            cols += [(f"plan_x1_{k + 1}", a["plan_x"][:, k, 0]), (f"plan_x2_{k + 1}", a["plan_x"][:, k, 1]),
                     (f"plan_u_{k + 1}", a["plan_u"][:, k]), (f"plan_beta1_{k + 1}", a["plan_beta"][:, k, 0]),
                     (f"plan_beta2_{k + 1}", a["plan_beta"][:, k, 1])]
    return dict(cols)


def _pa_array(v: np.ndarray) -> pa.Array:
    if v.dtype == object:
        return pa.array(list(v), type=pa.string())
    return pa.array(v)


def to_arrow(records: Sequence[StepRecord], plan: bool = False) -> pa.Table:
    """The flat table of step records (see the module docstring for the columns)."""
    cols = flat_columns(record_arrays(records), plan=plan)
    return pa.table({k: _pa_array(v) for k, v in cols.items()})


def check_suffix(path: str, allowed: Sequence[str] = TABLE_SUFFIXES, what: str = "--out") -> str:
    """The path's suffix if it is one of `allowed`; a ValueError naming `what` otherwise."""
    ext = os.path.splitext(str(path))[1].lower()
    if ext not in allowed:
        raise ValueError(f"{what}: the format follows the suffix, one of {', '.join(allowed)}; got {str(path)!r}")
    return ext


def write_table(table: pa.Table, path: str) -> None:
    """Write a flat table as .parquet or .csv (by suffix)."""
    ext = check_suffix(path, (".parquet", ".csv"))
    if ext == ".parquet":
        import pyarrow.parquet as pq

        pq.write_table(table, path)
    else:
        import pyarrow.csv as pcsv

        pcsv.write_csv(table, path)


def write_records(records: Sequence[StepRecord], path: str, plan: bool = False) -> None:
    """Write step records by suffix: .jsonl (the records themselves, one JSON object per line, as the
    server's telemetry files), .parquet or .csv (the flat table)."""
    ext = check_suffix(path)
    if ext == ".jsonl":
        with open(path, "wb") as f:
            for r in records:
                f.write(encode_record(r) + b"\n")
        return
    write_table(to_arrow(records, plan=plan), path)


def read_records(path: str) -> list[StepRecord]:
    """Step records from a server run's telemetry (.jsonl) or a recording written by cfdash (.rrd)."""
    ext = check_suffix(path, (".jsonl", ".rrd"), what="input")
    if ext == ".jsonl":
        with open(path, "rb") as f:
            data = f.read()
        # a run killed mid-write leaves at most a partial last line
        if data and not data.endswith(b"\n"):
            data = data[:data.rfind(b"\n") + 1]
        return decode_records(data)
    return _read_rrd_records(path)


def _read_rrd_records(path: str) -> list[StepRecord]:
    from rerun.chunk import RrdReader

    by_t: dict[int, str] = {}
    for ch in RrdReader(path).stream().to_chunks():
        if ch.entity_path != RRD_RECORDS_ENTITY or ch.is_static:
            continue
        b = ch.to_record_batch()
        col = next((n for n in b.schema.names if n.endswith(RRD_RECORDS_FIELD)), None)
        if col is None or "step" not in b.schema.names:
            continue
        for s, v in zip(b.column("step").to_pylist(), b.column(col).to_pylist()):
            if v:
                by_t[int(s)] = v[0] if isinstance(v, list) else v
    if not by_t:
        raise ValueError(f"input: {path} has no step records at {RRD_RECORDS_ENTITY} "
                         "(not written by cfdash, or by a version before 0.1 exports)")
    return decode_records("\n".join(by_t[t] for t in sorted(by_t)))


def read_table(path: str, plan: bool = False) -> pa.Table:
    """The flat table of a recorded run: .parquet or .csv as written, .jsonl or .rrd converted."""
    ext = check_suffix(path, INPUT_SUFFIXES, what="input")
    if not os.path.isfile(path):
        raise ValueError(f"input: no such file {path!r}")
    if ext == ".parquet":
        import pyarrow.parquet as pq

        return pq.read_table(path)
    if ext == ".csv":
        import pyarrow.csv as pcsv

        # an empty field is a null string (`hypothesis`, `shifts`), as the writer wrote it
        return pcsv.read_csv(path, convert_options=pcsv.ConvertOptions(strings_can_be_null=True))
    return to_arrow(read_records(path), plan=plan)
