"""`cfdash reproduce`: the paper's Sec. V figures, metrics with 95 % CIs, claims, ablations, recordings.

    cfdash reproduce --out DIR [--seeds 0-19] [--model linear|deep] [--workers N] [--backend local|ray]
                     [--ray-address ADDR] [--ray-runtime-env JSON] [--retries N] [--resume]

Runs every registered controller on the paper's scenarios (abrupt, obs-drift, gradual) and on the
safety-active `abrupt-tight`, each on the same seeds, then writes into DIR:

- `S1a-tracking.png` ... `S3b-cfi.png` (see `figures.FIGURES`), plus `S4a-tight-safety.png`;
- `results.json`: per scenario and controller the mean and 95 % t-interval over seeds of each SPEC
  section-4 metric, the per-seed values, the empirical chance constraints, the ablation table and the
  claims with their verdicts;
- `results.md`: the same as tables; `rrd/<scenario>-cf-seed0.rrd`: seed-0 Rerun recordings of cf.

Every claim's verdict is computed from the measured numbers by the rule printed next to it
(`claims`); nothing is written by hand. Metrics are judged on the TRUE state.

The runs go through the job runner (`jobs`, local pool or Ray); each finished run is appended to
`DIR/journal.jsonl`, and `--resume` skips the runs already there. A run that still fails after its
retries stops the command (exit 1) before anything is written. The recordings always run locally
(they write files into DIR).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np

from ..core.metrics import recovery_threshold
from ..core.records import StepRecord

log = logging.getLogger("cfdash.reproduce")

TABLE_SCENARIOS = ("abrupt", "obs-drift", "gradual", "abrupt-tight")
PAPER = ("abrupt", "obs-drift", "gradual")
ABLATIONS = ("cf-no-ratelimit", "cf-no-tightening")
DELTA = 0.05
TRACE_FIELDS = ("x1", "x2", "r", "u", "s_raw", "s_norm", "alpha", "cfi", "xt1", "xt2")
CONSTRAINTS = ("x1", "x2", "u")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output folder (figures, results.md, results.json, rrd/)")
    p.add_argument("--seeds", default="0-19", help="seeds, e.g. 0-19 (default) or 0,3,5")
    p.add_argument("--model", default="linear", choices=["linear", "deep"], help="latent model family")
    p.add_argument("--workers", type=int, default=2, help="local processes, or CPUs of a local Ray (default 2)")
    from .jobs import add_backend_arguments

    add_backend_arguments(p, resume=True)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--no-rrd", action="store_true", help="skip the seed-0 Rerun recordings")
    p.add_argument("--update-readme", default=None, metavar="README",
                   help="also write the claims table between the claims markers of this README")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="shorter runs (for tests): the shifts move to the same fraction of the run; >= 30")
    p.add_argument("--replot", action="store_true",
                   help="run nothing: redraw the figures, tables and claims from --out's results.json and "
                        "traces.npz of an earlier reproduce")


# ----------------------------------------------------------------------------- runs (in workers)


class TraceSink:
    """Keeps only per-step scalars: the figure fields (if `keep`) and per-constraint violation flags."""

    def __init__(self, keep: bool):
        self.keep = keep
        self.cols: dict[str, list[float]] = {k: [] for k in TRACE_FIELDS} if keep else {}
        self.viol: list[tuple[bool, bool, bool]] = []

    def __call__(self, rec: StepRecord) -> None:
        x, u, b = rec.x, rec.u, rec.bounds
        self.viol.append((abs(x[0]) > b.x_max[0], abs(x[1]) > b.x_max[1], abs(u) > b.u_max + 1e-9))
        if self.keep:
            c = self.cols
            c["x1"].append(x[0]); c["x2"].append(x[1]); c["r"].append(rec.r); c["u"].append(u)
            c["s_raw"].append(rec.surprise); c["s_norm"].append(rec.surprise_norm)
            c["alpha"].append(rec.alpha); c["cfi"].append(rec.cfi)
            c["xt1"].append(b.x_tight[0]); c["xt2"].append(b.x_tight[1])


TRACED_TASK = "cfdash.experiments.reproduce:traced_task"
RECORDING_TASK = "cfdash.experiments.reproduce:recording_task"


def traced_task(job: Any) -> dict:
    """The runner's task: `run_traced` of a `jobs.Job` whose extra is (keep_trace,)."""
    return run_traced((job.scenario, job.controller, job.model, job.seed, bool(job.extra[0])))


def recording_task(job: Any) -> str:
    """The runner's task: `run_recording` of a `jobs.Job` whose extra is (path,)."""
    return run_recording((job.scenario, job.controller, job.model, job.seed, job.extra[0]))


def run_traced(job: tuple) -> dict:
    """(scenario, controller, model, seed, keep_trace) -> metrics, violation flags (3, steps), trace."""
    from ..core.registry import make_loop

    sc, ctrl, model, seed, keep = job
    sink = TraceSink(keep)
    loop = make_loop(sc, ctrl, model, seed, [sink], plan_in_record=False)
    loop.run()
    trace = {k: np.asarray(v, dtype=np.float32) for k, v in sink.cols.items()} if keep else None
    return {"metrics": loop.metrics.compute(), "viol": np.asarray(sink.viol, dtype=bool).T, "trace": trace}


def run_recording(job: tuple) -> str:
    """(scenario, controller, model, seed, path) -> path written."""
    from ..core.registry import make_loop
    from ..telemetry.rerun_sink import RerunSink

    sc, ctrl, model, seed, path = job
    sink = RerunSink(path, f"{sc.name}-{ctrl}-seed{seed}", sc, ctrl)
    try:
        loop = make_loop(sc, ctrl, model, seed, [sink])
        for _ in range(sc.steps):
            loop.step()
    finally:
        sink.close()
    return path


def shorten(sc, steps: int | None):
    """The scenario with `steps` steps and its shifts at the same fraction of the run (tests only)."""
    if steps is None or steps == sc.steps:
        return sc
    f = steps / sc.steps
    return replace(sc, steps=steps, shifts=tuple(replace(s, at=int(round(s.at * f))) for s in sc.shifts))


# ----------------------------------------------------------------------------- aggregation


def aggregate(scenarios: dict, seeds: list[int], raw: dict[tuple[str, str], list[dict]]) -> dict:
    """Per scenario/controller: mean and 95 % CI of every metric column, per-seed rows, chance constraints."""
    from .stats import clopper_pearson, mean_ci
    from .sweep import flatten_metrics, metric_columns

    out: dict[str, Any] = {}
    for scn, sc in scenarios.items():
        entry: dict[str, Any] = {"shift_time": sc.shift_time, "steps": sc.steps, "description": sc.description,
                                 "x_max": sc.x_max.tolist(), "u_max": sc.u_max, "controllers": {}}
        for (s2, ctrl), runs in raw.items():
            if s2 != scn:
                continue
            rows = [flatten_metrics(r["metrics"]) for r in runs]
            met = {}
            for col in metric_columns():
                vals = [row[col] for row in rows]
                ci = mean_ci(vals).to_dict()
                ci["n_null"] = sum(v is None for v in vals)
                met[col] = ci
            viol = np.stack([r["viol"] for r in runs])          # (seeds, 3, steps)
            chance = {}
            for i, name in enumerate(CONSTRAINTS):
                k, n = int(viol[:, i].sum()), int(viol[:, i].size)
                lo, hi = clopper_pearson(k, n)
                per_t = viol[:, i].sum(axis=0)                   # violating seeds at each t
                kt = int(per_t.max())
                tlo, thi = clopper_pearson(kt, viol.shape[0])
                chance[name] = {"k": k, "n": n, "freq": k / n, "lo": lo, "hi": hi,
                                "worst_t": int(per_t.argmax()), "worst_k": kt, "worst_n": int(viol.shape[0]),
                                "worst_freq": kt / viol.shape[0], "worst_lo": tlo, "worst_hi": thi,
                                "verdict": _chance_verdict(lo, hi, DELTA)}
            entry["controllers"][ctrl] = {"metrics": met, "chance": chance,
                                          "per_seed": [{"seed": s, **row} for s, row in zip(seeds, rows, strict=True)]}
        out[scn] = entry
    return out


def _chance_verdict(lo: float, hi: float, delta: float) -> str:
    if hi <= delta:
        return "holds"
    if lo > delta:
        return "does not hold"
    return "inconclusive"


# ----------------------------------------------------------------------------- claims

def _vals(agg: dict, scn: str, ctrl: str, col: str) -> list:
    return [r[col] for r in agg[scn]["controllers"][ctrl]["per_seed"]]


def _m(agg: dict, scn: str, ctrl: str, col: str) -> float | None:
    return agg[scn]["controllers"][ctrl]["metrics"][col]["mean"]


def _has(agg: dict, scn: str, *ctrls: str) -> bool:
    return scn in agg and all(c in agg[scn]["controllers"] for c in ctrls)


def _identical(agg: dict, scn: str, a: str, b: str, cols: tuple[str, ...] = ("rmse_x1_pre", "rmse_x1_transient",
               "rmse_x1_post", "rmse_x2_post", "max_abs_x1", "max_abs_x2")) -> bool:
    """Both controllers produced the same trajectories (to 1e-9 in these metrics) in every seed."""
    for col in cols:
        for x, y in zip(_vals(agg, scn, a, col), _vals(agg, scn, b, col), strict=True):
            if (x is None) != (y is None) or (x is not None and abs(x - y) > 1e-9):
                return False
    return True


def _ci_txt(iv) -> str:
    return f"{_f(iv.mean)} [{_f(iv.lo)}, {_f(iv.hi)}]"


def _claim(cid: str, text: str, scn: str, verdict: str, measured: str, rule: str) -> dict:
    return {"id": cid, "claim": text, "scenario": scn, "verdict": verdict, "measured": measured, "rule": rule}


def claims(agg: dict, traces: dict) -> list[dict]:
    """Every claim of the paper's Sec. V, judged by the explicit rule stated in each row."""
    from .stats import mean_ci, paired_diff_ci

    out: list[dict] = []
    # C1 tracking recovers after each shift
    for scn in PAPER:
        if not _has(agg, scn, "cf"):
            continue
        rec = _vals(agg, scn, "cf", "recovery_steps")
        n_rec = sum(v is not None for v in rec)
        pre, post = _m(agg, scn, "cf", "rmse_x1_pre"), _m(agg, scn, "cf", "rmse_x1_post")
        thr = None if pre is None else recovery_threshold(pre)
        ok = n_rec == len(rec) and post is not None and thr is not None and post <= thr
        rs = [v for v in rec if v is not None]
        med = f"{np.median(rs):.0f}" if rs else "-"
        out.append(_claim("C1", "Tracking recovers after the shift (cf)", scn, "holds" if ok else "does not hold",
                          f"recovered in {n_rec}/{len(rec)} seeds (median {med} steps); RMSE x1 pre {_f(pre)}, "
                          f"post {_f(post)} (level {_f(thr)})",
                          "holds iff every seed has recovery_steps and mean rmse_x1_post <= "
                          "max(1.25 pre, pre + 0.02)"))
    # C2 nominal MPC keeps a tracking bias
    for scn in PAPER:
        if not _has(agg, scn, "cf", "nominal"):
            continue
        d = paired_diff_ci(_vals(agg, scn, "nominal", "rmse_x1_post"), _vals(agg, scn, "cf", "rmse_x1_post"))
        pre, post = _m(agg, scn, "nominal", "rmse_x1_pre"), _m(agg, scn, "nominal", "rmse_x1_post")
        persistent = post is not None and pre is not None and post > recovery_threshold(pre)
        v = "holds" if persistent and d.lo is not None and d.lo > 0 else (
            "inconclusive" if persistent and d.hi is not None and d.hi >= 0 else "does not hold")
        out.append(_claim("C2", "Nominal MPC shows a persistent tracking bias", scn, v,
                          f"nominal RMSE x1 pre {_f(pre)}, post {_f(post)}; nominal - cf post: {_ci_txt(d)}",
                          "holds iff nominal's rmse_x1_post > max(1.25 pre, pre + 0.02) and the paired 95 % CI of "
                          "(nominal - cf) rmse_x1_post is > 0; inconclusive if that CI contains 0"))
    # C3 robust MPC is feasible but conservative
    for scn in PAPER + ("abrupt-tight",):
        if not _has(agg, scn, "cf", "robust", "nominal"):
            continue
        viol = sum(_vals(agg, scn, "robust", "violations"))
        d = paired_diff_ci(_vals(agg, scn, "robust", "rmse_x1_post"), _vals(agg, scn, "cf", "rmse_x1_post"))
        dm = paired_diff_ci(_vals(agg, scn, "robust", "rmse_x1_post"), _vals(agg, scn, "nominal", "rmse_x1_post"))
        v = "holds" if viol == 0 and d.lo is not None and d.lo > 0 else (
            "inconclusive" if viol == 0 and d.hi is not None and d.hi >= 0 else "does not hold")
        margin = ("margin never active: robust = nominal in every seed" if _identical(agg, scn, "robust", "nominal")
                  else f"robust - nominal (cost of the margin) {_ci_txt(dm)}")
        out.append(_claim("C3", "Robust MPC stays feasible but is conservative", scn, v,
                          f"robust violations {viol}; robust - cf post RMSE x1 {_ci_txt(d)}; {margin}",
                          "holds iff robust has 0 violations and the paired CI of (robust - cf) rmse_x1_post is > 0"))
    # C4 / C5 / C6 CFI: bounded, localised, E[CFI] <= 1
    for scn in PAPER:
        if not _has(agg, scn, "cf"):
            continue
        cmax = max(_vals(agg, scn, "cf", "cfi_max"))
        out.append(_claim("C4", "CFI_t <= 1 at every step (bounded drift)", scn,
                          "holds" if cmax <= 1 + 1e-9 else "does not hold",
                          f"max CFI over all seeds and steps {_f(cmax)}; drift_max "
                          f"{_f(max(_vals(agg, scn, 'cf', 'drift_max')))}",
                          "holds iff max over seeds of cfi_max <= 1"))
        tr = traces.get(scn, {}).get("cf")
        if tr is not None:
            ts, n = agg[scn]["shift_time"], agg[scn]["steps"]
            c = tr["cfi"].mean(axis=0)
            w = min(100, n - ts)
            # the burst: the w-step window after t_s with the largest mean CFI (a drift may peak late)
            cs = np.concatenate([[0.0], np.cumsum(c[ts:], dtype=float)])
            means = (cs[w:] - cs[:-w]) / w
            k = int(np.argmax(means))
            m_pre, m_burst, m_late = float(c[:ts].mean()), float(means[k]), float(c[n - w:].mean())
            loc = m_burst >= 4 * m_pre and m_burst >= 4 * m_late
            out.append(_claim("C5", "CFI is a localised burst after the shift that decays", scn,
                              "holds" if loc else "does not hold",
                              f"mean CFI pre-shift {_f(m_pre)}, burst [{ts + k}, {ts + k + w}) {_f(m_burst)}, last {w} "
                              f"steps {_f(m_late)}",
                              f"holds iff the largest {w}-step mean CFI after t_s is >= 4x the pre-shift mean and >= 4x "
                              f"the mean of the last {w} steps (seed-mean curve): a burst that decays to a quarter"))
        iv = mean_ci(_vals(agg, scn, "cf", "cfi_mean"))
        pointwise = float(tr["cfi"].mean(axis=0).max()) if tr is not None else None
        ok = iv.hi is not None and iv.hi <= 1 and (pointwise is None or pointwise <= 1 + 1e-9)
        out.append(_claim("C6", "E[CFI] <= 1", scn, "holds" if ok else "does not hold",
                          f"time-mean CFI {_ci_txt(iv)}; max over t of the seed-mean CFI_t {_f(pointwise)}",
                          "holds iff the 95 % CI upper end of the per-seed mean CFI is <= 1 and the seed-mean "
                          "CFI_t is <= 1 at every t"))
    # C7 no violations; C8 empirical chance constraints
    for scn in TABLE_SCENARIOS:
        if not _has(agg, scn, "cf"):
            continue
        viol = _vals(agg, scn, "cf", "violations")
        out.append(_claim("C7", "No constraint violations (cf)", scn, "holds" if sum(viol) == 0 else "does not hold",
                          f"{sum(viol)} violating steps in {sum(v > 0 for v in viol)}/{len(viol)} seeds; max |u| "
                          f"{_f(max(_vals(agg, scn, 'cf', 'max_abs_u')))}",
                          "holds iff the violation count is 0 in every seed"))
        ch = agg[scn]["controllers"]["cf"]["chance"]
        vs = [ch[k]["verdict"] for k in CONSTRAINTS]
        v = "does not hold" if "does not hold" in vs else ("holds" if all(x == "holds" for x in vs) else "inconclusive")
        out.append(_claim("C8", f"P(violation) <= delta = {DELTA} per constraint (cf)", scn, v,
                          "; ".join(f"{k}: {_f(ch[k]['freq'])} [{_f(ch[k]['lo'])}, {_f(ch[k]['hi'])}]"
                                    for k in CONSTRAINTS),
                          "per constraint, steps pooled over seeds, Clopper-Pearson 95 %: holds iff every upper end "
                          "<= delta; does not hold if any lower end > delta"))
    # C9 surprise rises sharply at the shift
    for scn in PAPER:
        tr = traces.get(scn, {}).get("cf")
        if tr is None:
            continue
        ts = agg[scn]["shift_time"]
        pre = tr["s_raw"][:, :ts].astype(float)
        mu, sd = float(pre.mean()), float(pre.std())
        peak = float(tr["s_raw"].mean(axis=0)[ts:ts + 100].max())
        v = "holds" if peak >= mu + 3 * sd else "does not hold"
        out.append(_claim("C9", "Surprise S_t rises sharply after the shift (cf)", scn, v,
                          f"pre-shift S_t {_f(mu)} +- {_f(sd)}; peak of the seed-mean S_t in [t_s, t_s+100) "
                          f"{_f(peak)}",
                          "holds iff that peak >= pre mean + 3 pre std (pooled over seeds and steps)"))
    # C10 each ablation degrades tracking or safety
    for abl in ABLATIONS:
        hits = []
        for scn in TABLE_SCENARIOS:
            if not _has(agg, scn, "cf", abl):
                continue
            parts, degraded, better = [], False, True
            for col in ("rmse_x1_transient", "rmse_x1_post"):
                d = paired_diff_ci(_vals(agg, scn, abl, col), _vals(agg, scn, "cf", col))
                parts.append(f"{col.replace('rmse_x1_', 'dRMSE ')} {_ci_txt(d)}")
                degraded |= d.lo is not None and d.lo > 0
                better &= d.hi is not None and d.hi < 0
            va, vc = sum(_vals(agg, scn, abl, "violations")), sum(_vals(agg, scn, "cf", "violations"))
            parts.append(f"violations {va} vs cf {vc}")
            if _identical(agg, scn, abl, "cf"):
                parts.insert(0, "identical to cf in every seed (removing it changed nothing here)")
            degraded |= va > vc
            hits.append(degraded)
            v = "holds" if degraded else ("does not hold (better than cf)" if better and va <= vc else "does not hold")
            out.append(_claim("C10", f"Removing {abl.removeprefix('cf-no-')} degrades tracking or safety", scn, v,
                              "; ".join(parts),
                              "holds iff the paired CI of (ablation - cf) rmse_x1_transient or rmse_x1_post is > 0, "
                              "or the ablation has more violations than cf"))
        if hits:
            out.append(_claim("C10", f"Removing {abl.removeprefix('cf-no-')} degrades tracking or safety", "all",
                              "holds" if all(hits) else ("partly" if any(hits) else "does not hold"),
                              f"degraded in {sum(hits)}/{len(hits)} scenarios",
                              "holds iff degraded in every scenario; partly if in some"))
    return out


def ablation_table(agg: dict) -> list[dict]:
    """cf vs fixed and both ablations, per scenario: key metrics and paired differences to cf."""
    from .stats import mean_ci, paired_diff_ci

    rows = []
    for scn in TABLE_SCENARIOS:
        for ctrl in ("cf", "fixed") + ABLATIONS:
            if not _has(agg, scn, "cf", ctrl):
                continue
            row: dict[str, Any] = {"scenario": scn, "controller": ctrl}
            for col in ("rmse_x1_transient", "rmse_x1_post", "cfi_max", "drift_max", "max_abs_x2"):
                row[col] = mean_ci(_vals(agg, scn, ctrl, col)).to_dict()
            for col in ("rmse_x1_transient", "rmse_x1_post"):
                row[f"d_{col}"] = paired_diff_ci(_vals(agg, scn, ctrl, col), _vals(agg, scn, "cf", col)).to_dict()
            row["violations"] = int(sum(_vals(agg, scn, ctrl, "violations")))
            rec = _vals(agg, scn, ctrl, "recovery_steps")
            row["recovered"] = f"{sum(v is not None for v in rec)}/{len(rec)}"
            rows.append(row)
    return rows


# ----------------------------------------------------------------------------- writing


def _f(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    v = float(v)
    if abs(v) < 1e-12:  # display only: floating-point rounding between identical trajectories
        return "0"
    if abs(v) >= 100:
        return f"{v:.0f}"
    if abs(v) >= 1:
        return f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}"
    return f"{v:.3g}"


def _ci_cell(d: dict) -> str:
    if d["mean"] is None:
        return f"- ({d['n_null']} null)" if d.get("n_null") else "-"
    s = f"{_f(d['mean'])} [{_f(d['lo'])}, {_f(d['hi'])}]"
    if d.get("n_null"):
        s += f" ({d['n_null']} null)"
    return s


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|")


def claims_markdown(cl: list[dict]) -> str:
    lines = ["| id | claim (paper Sec. V) | scenario | verdict | measured | rule |",
             "|---|---|---|---|---|---|"]
    for c in cl:
        v = c["verdict"]
        v = f"**{v}**" if v != "holds" else v
        cells = [c["id"], c["claim"], c["scenario"], v, c["measured"], c["rule"]]
        lines.append("| " + " | ".join(_cell(x) for x in cells) + " |")
    return "\n".join(lines)


def write_markdown(path: str, res: dict) -> None:
    from .sweep import metric_columns

    meta = res["meta"]
    L = ["# cfdash reproduction of CF-DeepSSSM (paper Sec. V)", "",
         f"model `{meta['model']}`, seeds {meta['seeds_text']} ({len(meta['seeds'])}), "
         f"{meta['runs']} runs, {meta['wall_s']:.0f} s with {meta['workers']} workers on {meta['machine']}; "
         f"generated {meta['generated']} by `{meta['command']}`.", "",
         "Means over seeds with 95 % Student-t intervals; comparisons between controllers are paired per seed "
         "(every controller meets the same noise for a given seed). Tracking is judged on the true state.", "",
         "## Claims", "", claims_markdown(res["claims"]), "",
         f"## Empirical chance constraints (delta = {DELTA})", "",
         "Per constraint: frequency of violating steps pooled over seeds and steps, with a Clopper-Pearson 95 % "
         "interval (steps of one run are correlated, so read the interval as optimistic); and the worst single "
         "time step (fraction of seeds violating at that t, the chance constraint's own quantity), with its "
         "Clopper-Pearson interval. Verdict on the pooled interval: holds iff its upper end <= delta.", "",
         "| scenario | controller | x1 pooled | x2 pooled | u pooled | worst step (x1; x2; u) | verdict |",
         "|---|---|---|---|---|---|---|"]
    for scn, e in res["scenarios"].items():
        for ctrl, c in e["controllers"].items():
            ch = c["chance"]
            cells = [f"{_f(ch[k]['freq'])} [{_f(ch[k]['lo'])}, {_f(ch[k]['hi'])}]" for k in CONSTRAINTS]
            worst = "; ".join(f"{ch[k]['worst_k']}/{ch[k]['worst_n']} [{_f(ch[k]['worst_lo'])}, "
                              f"{_f(ch[k]['worst_hi'])}]" for k in CONSTRAINTS)
            vs = [ch[k]["verdict"] for k in CONSTRAINTS]
            v = "does not hold" if "does not hold" in vs else ("holds" if all(x == "holds" for x in vs)
                                                                else "inconclusive")
            L.append(f"| {scn} | {ctrl} | " + " | ".join(cells) + f" | {worst} | {v} |")
    L += ["", "## Ablations", "",
          "dRMSE = paired difference to cf (positive: worse than cf).", "",
          "| scenario | controller | RMSE x1 transient | RMSE x1 post | dRMSE transient | dRMSE post | violations "
          "| max abs x2 | CFI max | drift max | recovered |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["ablation"]:
        L.append(f"| {r['scenario']} | {r['controller']} | {_ci_cell(r['rmse_x1_transient'])} | "
                 f"{_ci_cell(r['rmse_x1_post'])} | {_ci_cell(r['d_rmse_x1_transient'])} | "
                 f"{_ci_cell(r['d_rmse_x1_post'])} | {r['violations']} | {_ci_cell(r['max_abs_x2'])} | "
                 f"{_ci_cell(r['cfi_max'])} | {_ci_cell(r['drift_max'])} | {r['recovered']} |")
    L += ["", "## Metrics (SPEC section 4), mean [95 % CI] over seeds", "",
          "`(k null)`: k seeds without a value (recovery_steps: never recovered); the mean is over the others.", ""]
    for scn, e in res["scenarios"].items():
        ctrls = list(e["controllers"])
        L += [f"### {scn} (t_s = {e['shift_time']}, {e['steps']} steps)", "", e["description"], "",
              "| metric | " + " | ".join(ctrls) + " |", "|---|" + "---|" * len(ctrls)]
        for col in metric_columns():
            L.append(f"| {col} | " + " | ".join(_ci_cell(e["controllers"][c]["metrics"][col]) for c in ctrls) + " |")
        L.append("")
    L += ["## Figures", ""] + [f"- [{os.path.basename(p)}]({os.path.basename(p)})" for p in res["figures"]]
    L += ["", "## Recordings (seed 0, cf)", ""]
    for scn, p in res["rrd"].items():
        L.append(f"- {scn}: " + (f"`{os.path.relpath(p, os.path.dirname(path))}`" if p else "not written"))
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")


def update_readme(readme: str, table: str, meta: dict) -> None:
    """Replace the text between `<!-- claims:begin -->` and `<!-- claims:end -->` (inside the reproduce section)."""
    with open(readme) as f:
        text = f.read()
    b, e = "<!-- claims:begin -->", "<!-- claims:end -->"
    if b not in text or e not in text:
        log.warning("%s has no %s ... %s markers; README not updated", readme, b, e)
        return
    head, rest = text.split(b, 1)
    _, tail = rest.split(e, 1)
    body = (f"\nMeasured by `{meta['command']}` ({meta['model']} model, {len(meta['seeds'])} seeds, "
            f"{meta['generated']}):\n\n{table}\n")
    with open(readme, "w") as f:
        f.write(head + b + body + e + tail)


# ----------------------------------------------------------------------------- command


def main(args: argparse.Namespace) -> int:
    from ..core.registry import controller_names, get_scenario
    from . import figures
    from .compare import format_seeds, parse_seeds
    from .jobs import Job, Stats, backend_options, report_failures, run_jobs

    logging.basicConfig(level=logging.INFO, format="reproduce: %(message)s", stream=sys.stderr)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        raise ValueError(str(e) if str(e).startswith("--seeds") else f"--seeds: {e}") from None
    opts = backend_options(args)
    if args.steps is not None and args.steps < 30:
        raise ValueError("--steps: must be >= 30")
    t_start = time.perf_counter()
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    scenarios = {n: shorten(get_scenario(n), args.steps) for n in TABLE_SCENARIOS}
    if args.replot:  # recompute claims, tables and figures from DIR's stored results: no runs
        from ..core.scenario import parse_scenario

        missing = [f for f in ("results.json", "traces.npz") if not os.path.isfile(os.path.join(out, f))]
        if missing:
            raise ValueError(f"--replot: {args.out} has no {' or '.join(missing)}; run `cfdash reproduce "
                             f"--out {args.out}` without --replot first")
        with open(os.path.join(out, "results.json")) as f:
            old = json.load(f)
        scenarios = {n: parse_scenario(d) for n, d in old["scenario_specs"].items()}
        stored = figures.load_traces(os.path.join(out, "traces.npz"))
        write_outputs(out, scenarios, old["scenarios"], stored, old["meta"], old["rrd"], args.update_readme)
        return 0
    need = figures.traced_runs()
    ctrls = controller_names()
    jobs = [Job(TRACED_TASK, scenarios[s], c, args.model, seed, None, (c in need.get(s, ()),))
            for s in TABLE_SCENARIOS for c in ctrls for seed in seeds]
    jobs.sort(key=lambda j: 0 if j.controller.startswith("cf") else 1)  # the slowest first: better balanced
    stats = Stats()
    journal = args.journal or os.path.join(out, "journal.jsonl")
    done = {r.job.key: r for r in run_jobs(jobs, **opts, journal=journal, resume=args.resume,
                                           progress=not args.quiet, desc="reproduce", stats=stats)}
    log.info("%s", stats.summary("runs"))
    failed = [r for r in done.values() if not r.ok]
    if failed:
        report_failures(failed, "reproduce")
        log.error("%d of %d runs failed after retries; nothing written (--resume reruns only those)",
                  len(failed), len(done))
        return 1
    raw: dict[tuple[str, str], list[dict]] = {}
    for s in TABLE_SCENARIOS:
        for c in ctrls:
            raw[(s, c)] = [None] * len(seeds)  # type: ignore[list-item]
    for j in jobs:
        raw[(j.scenario.name, j.controller)][seeds.index(j.seed)] = done[j.key].value
    traces: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for (s, c), runs in raw.items():
        if runs[0]["trace"] is not None:
            traces.setdefault(s, {})[c] = {k: np.stack([r["trace"][k] for r in runs]) for k in TRACE_FIELDS}
    del done
    agg = aggregate(scenarios, seeds, raw)
    figures.save_traces(os.path.join(out, "traces.npz"), traces)
    rrd = _recordings(out, scenarios, args) if not args.no_rrd else {s: None for s in TABLE_SCENARIOS}
    wall = time.perf_counter() - t_start
    cmd = "cfdash reproduce " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 and sys.argv[1] == "reproduce" else \
        f"cfdash reproduce --out {args.out} --seeds {args.seeds} --model {args.model} --workers {args.workers}"
    meta = {"model": args.model, "seeds": seeds, "seeds_text": format_seeds(seeds), "workers": args.workers,
            "backend": args.backend, "resumed": stats.resumed,
            "runs": len(jobs), "wall_s": wall, "steps": args.steps, "delta": DELTA, "command": cmd,
            "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": f"{platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}"}
    write_outputs(out, scenarios, agg, traces, meta, rrd, args.update_readme)
    return 0


def write_outputs(out: str, scenarios: dict, agg: dict, traces: dict, meta: dict, rrd: dict,
                  readme: str | None) -> None:
    """Claims, ablation table, figures, results.json and results.md from aggregated results and traces."""
    from . import figures

    cl = claims(agg, traces)
    fig_paths = figures.make_all(out, scenarios, traces, note=f"model {meta['model']}")
    res = {"meta": meta, "scenario_specs": {n: sc.to_dict() for n, sc in scenarios.items()}, "scenarios": agg,
           "ablation": ablation_table(agg), "claims": cl, "figures": fig_paths, "rrd": rrd}
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(res, f, indent=1, default=_json_default)
    write_markdown(os.path.join(out, "results.md"), res)
    if readme:
        update_readme(readme, claims_markdown(cl), meta)
    bad = [c for c in cl if c["verdict"] != "holds"]
    log.info("%d runs in %.0f s; %d figures; %d/%d claims hold -> %s", meta["runs"], meta["wall_s"],
             len(fig_paths), len(cl) - len(bad), len(cl), out)


def _recordings(out: str, scenarios: dict, args: argparse.Namespace) -> dict[str, str | None]:
    """Seed-0 cf recording per scenario, always on the local backend (the files go into DIR); None for a
    recording that failed (with a warning): a recording is a by-product, never a reason to lose results."""
    from .jobs import Job, run_jobs

    os.makedirs(os.path.join(out, "rrd"), exist_ok=True)
    jobs = {n: Job(RECORDING_TASK, sc, "cf", args.model, 0, None, (os.path.join(out, "rrd", f"{n}-cf-seed0.rrd"),))
            for n, sc in scenarios.items()}
    done = {r.job.key: r for r in run_jobs(jobs.values(), workers=args.workers, retries=1, progress=not args.quiet,
                                           desc="recordings")}
    paths: dict[str, str | None] = {}
    for n, j in jobs.items():
        r = done[j.key]
        if not r.ok:
            log.warning("Rerun recording of %s failed: %s", n, r.error)
        paths[n] = r.value if r.ok else None
    return paths


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON-able: {type(o).__name__}")
