"""`cfdash suite`: cf against nominal and oracle on every scenario file of a folder (SPEC section 8).

    cfdash suite [--dir DIR] [--model linear|deep] [--seeds 0-4] [--workers N] [--json]
                 [--controllers cf,nominal,oracle] [--steps N] [--quiet]
                 [--backend local|ray] [--ray-address ADDR] [--ray-runtime-env JSON] [--retries N]

DIR defaults to the project's own suite, `scenarios/suite` at the repository root (a tuning part and a
held-out validation part, see scenarios/suite/README.md). Every `*.json` under DIR, subfolders included,
is a case, named by its path relative to DIR without the suffix (`tuning/actuator-loss-60`); a file named
`expected.json` at the top of DIR is not a case but the diagnosis key (below). Every controller runs on
every case on the same seeds (the plant noise depends only on the seed), on the job runner (`jobs`:
a local process pool or Ray); a run that still fails after its retries fails the suite (exit 1).

Per case, computed from the per-seed SPEC section-4 metrics:

- `metrics[controller]`: the mean over seeds exactly as `cfdash compare` takes it
  (`experiments.compare.mean_metrics`: floats averaged, `violations` the worst seed plus `_total`/`_mean`).
- `harm` = max(cf rmse_x1_post / nominal rmse_x1_post, cf cost_post / nominal cost_post), both from the
  seed-mean metrics (a ratio of means, not a mean of ratios).
- `closure` = (nominal cost_post - cf cost_post) / (nominal cost_post - oracle cost_post) from the seed-mean
  cost_post, null unless the oracle's mean cost_post is at least 10 % below the nominal's.
- `excess[controller]` = max over seeds of max_i(max_abs_x_i - x_max_i) (the largest max_i(|x_i| - x_max_i)
  over the run, on the true state; negative: the bound was never reached). A diverged run counts as +inf
  (printed as null in the JSON).
- `violations[controller]` = the total over seeds of the run's `violations` count.
- `safe` = cf excess <= max(oracle excess, 0) + 0.05 and cf violations <= max(oracle's, nominal's).
- `hypotheses`: the structural hypotheses cf chose and when, as [[t, name], ...] from the step records'
  `hypothesis` field on the FIRST seed: the first step's value at its t, then every change.
  `hypotheses_per_seed` {seed: [[t, name], ...]} has every seed.
- `diagnosis` (extra): where DIR/expected.json names the case's true block set, the fraction of seeds
  whose cf hypothesis at t_s + 100 (t_s: SPEC section 4) is that set. The key maps case -> "A" | "B" |
  "C" | "A+B" | ... | "none" | null; "X|Y" lists block sets that are observationally equivalent in
  output space (a uniform sensor gain C = kI and an actuator gain B -> kB predict y identically), so
  either counts as a match but the case is ambiguous and left out of the identifiable rate; null means
  ambiguous and not scored. For "none" cases `stayed_none` is the fraction of seeds whose hypothesis was
  "none" at every step (the false-alarm check).

Top level: `worst_harm` (max over cases), `worst_closure` (min over the cases where it is defined),
`unsafe` (number of unsafe cases), and extra keys `parts` (the same summary per top-level subfolder) and
`diagnosis` (identifiable rate and no-shift stay-none rate over all runs). With --json nothing but the
JSON object goes to stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from .jobs import Job, JobsFailed, Stats, add_backend_arguments, backend_options, report_failures, run_jobs

REQUIRED = ("cf", "nominal", "oracle")
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "scenarios" / "suite"
EXPECTED_FILE = "expected.json"
DIAG_LAG = 100  # the diagnosis is read at t_s + 100
CLOSURE_GAP = 0.10  # closure is defined where the oracle's cost_post is >= 10 % below the nominal's
SAFE_MARGIN = 0.05
TASK = "cfdash.experiments.suite:suite_task"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dir", default=None, help=f"folder of scenario JSON files, searched recursively "
                                               f"(default: the project's suite, {DEFAULT_DIR})")
    p.add_argument("--model", default="linear", choices=["linear", "deep"], help="latent model family (default linear)")
    p.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,3,5")
    p.add_argument("--workers", type=int, default=1, help="local processes, or CPUs of a local Ray (default 1)")
    add_backend_arguments(p)
    p.add_argument("--controllers", default="cf,nominal,oracle",
                   help="comma-separated; must include cf, nominal and oracle (others are run and reported)")
    p.add_argument("--steps", type=int, default=None, help="override every scenario's length")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


# ----------------------------------------------------------------------------- discovery


def discover(root: str | Path) -> list[tuple[str, Path]]:
    """[(case name, path)] for every *.json under root (recursive), sorted; expected.json at the top skipped."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"--dir: {root} is not a folder")
    out = []
    for f in sorted(root.rglob("*.json")):
        rel = f.relative_to(root)
        if rel.as_posix() == EXPECTED_FILE:
            continue
        out.append((rel.with_suffix("").as_posix(), f))
    if not out:
        raise ValueError(f"--dir: no scenario files (*.json) under {root}")
    return out


def load_cases(root: str | Path) -> dict[str, Any]:
    """{case name: Scenario}; a file that does not parse raises ScenarioError naming the file and field."""
    from ..core.scenario import ScenarioError, load_scenario_file

    cases = {}
    for name, path in discover(root):
        try:
            cases[name] = load_scenario_file(str(path))
        except ScenarioError as e:
            raise ScenarioError(f"{path}: {e.field}", e.message) from None
    return cases


def load_expected(root: str | Path) -> dict[str, str | None]:
    f = Path(root) / EXPECTED_FILE
    if not f.exists():
        return {}
    with open(f) as fh:
        d = json.load(fh)
    if not isinstance(d, dict) or not all(v is None or isinstance(v, str) for v in d.values()):
        raise ValueError(f"--dir: {f} must map case names to a block set string or null")
    return d


# ----------------------------------------------------------------------------- one run


class HypothesisSink:
    """Collects [t, hypothesis] at the first step and at every change, and the hypothesis at `t_diag`."""

    def __init__(self, t_diag: int):
        self.t_diag = t_diag
        self.changes: list[list[Any]] = []
        self.at_diag: str | None = None
        self.last: Any = object()

    def __call__(self, rec: Any) -> None:
        h = rec.hypothesis
        if h != self.last:
            self.changes.append([int(rec.t), h])
            self.last = h
        if rec.t == self.t_diag:
            self.at_diag = h


def run_job(job: tuple) -> dict:
    """(scenario, controller, model, seed, steps) -> {"metrics", "hypotheses", "at_diag"}."""
    sc, ctrl, model, seed, steps = job
    from ..core.registry import make_loop

    if steps is not None and steps != sc.steps:
        sc = sc.with_steps(steps)
    sink = HypothesisSink(sc.shift_time + DIAG_LAG)
    res = make_loop(sc, ctrl, model, seed, [sink], plan_in_record=False).run()
    hyps = sink.changes if any(h is not None for _, h in sink.changes) else []
    return {"metrics": res.metrics, "hypotheses": hyps, "at_diag": sink.at_diag}


def suite_task(job: Job) -> dict:
    """The suite's task on the job runner: `run_job` of the job's run."""
    return run_job((job.scenario, job.controller, job.model, job.seed, job.steps))


def run_all(cases: dict[str, Any], controllers: list[str], seeds: list[int], model: str, steps: int | None,
            workers: int, progress: bool, **backend: Any) -> dict[str, dict[str, list[dict]]]:
    """{case: {controller: [run_job result per seed, in seed order]}}; `backend`: `jobs.run_jobs` options.

    Raises `JobsFailed` when a run still fails after its retries (after every other run finished).
    """
    jobs = {(name, c, s): Job(TASK, sc, c, model, s, steps) for name, sc in cases.items() for c in controllers
            for s in seeds}
    st = Stats()
    done = {r.job.key: r for r in run_jobs(jobs.values(), workers=workers, progress=progress, desc="suite",
                                           stats=st, **backend)}
    if progress:
        print(st.summary("suite"), file=sys.stderr)
    failed = [r for r in done.values() if not r.ok]
    if failed:
        raise JobsFailed(failed, len(done))
    return {n: {c: [done[jobs[(n, c, s)].key].value for s in seeds] for c in controllers} for n in cases}


# ----------------------------------------------------------------------------- scoring


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b <= 0:
        return None
    return a / b


def harm_of(cf: dict, nominal: dict) -> float | None:
    """max(cf/nominal rmse_x1_post, cf/nominal cost_post) from seed-mean metrics (None if undefined)."""
    r = [_ratio(cf.get(k), nominal.get(k)) for k in ("rmse_x1_post", "cost_post")]
    if any(cf.get(k) is not None and not math.isfinite(cf[k]) for k in ("rmse_x1_post", "cost_post")):
        return math.inf  # cf diverged
    vals = [v for v in r if v is not None]
    return None if len(vals) < len(r) else max(vals)


def closure_of(cf: dict, nominal: dict, oracle: dict) -> float | None:
    """(nominal - cf) / (nominal - oracle) cost_post, defined where oracle <= 0.9 nominal."""
    n, c, o = nominal.get("cost_post"), cf.get("cost_post"), oracle.get("cost_post")
    if n is None or c is None or o is None or not (math.isfinite(n) and math.isfinite(o)):
        return None
    if not o <= (1.0 - CLOSURE_GAP) * n:
        return None
    return (n - c) / (n - o) if math.isfinite(c) else -math.inf


def excess_of(per_seed: list[dict], x_max: list[float]) -> float:
    """max over seeds of max_i(max_abs_x_i - x_max_i); a non-finite state counts as +inf."""
    worst = -math.inf
    for m in per_seed:
        mx = m.get("max_abs_x")
        if mx is None:
            return math.inf
        for v, b in zip(mx, x_max):
            worst = max(worst, math.inf if v is None or not math.isfinite(v) else v - b)
    return worst


def score_case(scenario: Any, runs: dict[str, list[dict]], seeds: list[int], expected: str | None,
               steps: int | None = None) -> dict:
    """The SPEC section-8 entry of one case from its runs ({controller: [run_job result per seed]})."""
    from .compare import mean_metrics

    per = {c: [r["metrics"] for r in rs] for c, rs in runs.items()}
    means = {c: mean_metrics(p) for c, p in per.items()}
    x_max = [float(v) for v in scenario.x_max]
    excess = {c: excess_of(p, x_max) for c, p in per.items()}
    viol = {c: int(sum(int(m.get("violations") or 0) for m in p)) for c, p in per.items()}
    cf, nom, orc = means["cf"], means["nominal"], means["oracle"]
    safe = bool(excess["cf"] <= max(excess["oracle"], 0.0) + SAFE_MARGIN
                and viol["cf"] <= max(viol["oracle"], viol["nominal"]))
    cf_runs = runs["cf"]
    entry: dict[str, Any] = {
        "harm": harm_of(cf, nom),
        "closure": closure_of(cf, nom, orc),
        "safe": safe,
        "excess": excess,
        "violations": viol,
        "metrics": means,
        "hypotheses": cf_runs[0]["hypotheses"],
        "hypotheses_per_seed": {str(s): r["hypotheses"] for s, r in zip(seeds, cf_runs)},
    }
    length = steps or scenario.steps
    t_diag = scenario.shift_time + DIAG_LAG
    diag: dict[str, Any] | None = None
    if expected is not None and t_diag < length:
        alts = [a.strip() for a in expected.split("|")]
        hits = [r["at_diag"] in alts for r in cf_runs]
        diag = {"expected": expected, "identifiable": len(alts) == 1, "t": t_diag,
                "at_t": [r["at_diag"] for r in cf_runs], "fraction": sum(hits) / len(hits)}
        if alts == ["none"]:
            stayed = [all(h == "none" for _, h in r["hypotheses"]) for r in cf_runs]
            diag["stayed_none"] = sum(stayed) / len(stayed)
    entry["diagnosis"] = diag
    return entry


def summarise(cases: dict[str, dict]) -> dict:
    """worst_harm, worst_closure, unsafe (+ the diagnosis rates) over the given cases."""
    harms = [c["harm"] for c in cases.values() if c["harm"] is not None]
    clos = [c["closure"] for c in cases.values() if c["closure"] is not None]
    ident, nones = [], []
    for c in cases.values():
        d = c.get("diagnosis")
        if not d:
            continue
        n = len(d["at_t"])
        if d["expected"] == "none":
            nones.append((d["stayed_none"] * n, n))
        elif d["identifiable"]:
            ident.append((d["fraction"] * n, n))

    def rate(pairs: list[tuple[float, int]]) -> float | None:
        tot = sum(n for _, n in pairs)
        return round(sum(k for k, _ in pairs)) / tot if tot else None

    return {"cases": len(cases), "worst_harm": max(harms) if harms else None,
            "worst_closure": min(clos) if clos else None,
            "unsafe": sum(1 for c in cases.values() if not c["safe"]),
            "identifiable_rate": rate(ident), "no_shift_stay_none_rate": rate(nones)}


def suite(root: str | Path | None = None, controllers: list[str] | None = None, seeds: list[int] | None = None,
          model: str = "linear", steps: int | None = None, workers: int = 1, progress: bool = True,
          **backend: Any) -> dict:
    """Run and score the suite; returns the SPEC section-8 object (plus `parts`, `diagnosis`, `seeds`).

    `backend`: `jobs.run_jobs` options (backend, ray_address, runtime_env, retries)."""
    root = Path(root) if root is not None else DEFAULT_DIR
    controllers = list(controllers or REQUIRED)
    seeds = list(seeds if seeds is not None else range(5))
    cases = load_cases(root)
    expected = load_expected(root)
    runs = run_all(cases, controllers, seeds, model, steps, workers, progress, **backend)
    scored = {name: score_case(sc, runs[name], seeds, expected.get(name), steps) for name, sc in cases.items()}
    s = summarise(scored)
    parts: dict[str, dict] = {}
    for name in scored:
        parts.setdefault(name.split("/", 1)[0] if "/" in name else ".", {})[name] = scored[name]
    return {"cases": scored, "worst_harm": s["worst_harm"], "worst_closure": s["worst_closure"],
            "unsafe": s["unsafe"], "model": model, "seeds": seeds, "dir": str(root),
            "diagnosis": {"identifiable_rate": s["identifiable_rate"],
                          "no_shift_stay_none_rate": s["no_shift_stay_none_rate"]},
            "parts": {p: summarise(cs) for p, cs in parts.items()}}


# ----------------------------------------------------------------------------- output


def _finite(o: Any) -> Any:
    """Non-finite floats -> None, so the JSON is strict."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def _f(v: Any, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:.{nd}f}"
    return str(v)


def _hyp_str(h: list) -> str:
    return " ".join(f"{t}:{n}" for t, n in h) if h else "-"


def _summary_line(label: str, s: dict) -> str:
    extra = ""
    if s.get("identifiable_rate") is not None:
        extra += f"  identifiable diagnosis {_f(s['identifiable_rate'], 2)}"
    if s.get("no_shift_stay_none_rate") is not None:
        extra += f"  no-shift stays none {_f(s['no_shift_stay_none_rate'], 2)}"
    return (f"{label}: {s['cases']} cases  worst harm {_f(s['worst_harm'])}  worst closure "
            f"{_f(s['worst_closure'])}  unsafe {s['unsafe']}{extra}")


def format_table(res: dict) -> str:
    head = ["case", "x1post cf/nom/orc", "cost cf/nom/orc", "harm", "closure", "viol cf/nom/orc",
            "excess cf/nom/orc", "safe", "diag", f"hypotheses (seed {res['seeds'][0]})"]
    rows = []
    for name, c in res["cases"].items():
        m = c["metrics"]
        trio = ("cf", "nominal", "oracle")
        d = c.get("diagnosis")
        diag = "-" if not d else f"{_f(d['fraction'], 2)}{'' if d['identifiable'] else '*'}"
        rows.append([name,
                     "/".join(_f(m[k]["rmse_x1_post"]) for k in trio),
                     "/".join(_f(m[k]["cost_post"]) for k in trio),
                     _f(c["harm"], 2), _f(c["closure"], 2),
                     "/".join(str(c["violations"][k]) for k in trio),
                     "/".join(_f(c["excess"][k], 2) for k in trio),
                     "yes" if c["safe"] else "NO", diag, _hyp_str(c["hypotheses"])])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = [f"suite {res['dir']}  model {res['model']}  seeds {','.join(map(str, res['seeds']))}",
             "  ".join(h.ljust(w) for h, w in zip(head, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(x.ljust(w) for x, w in zip(r, widths)) for r in rows]
    lines.append("(diag: fraction of seeds whose cf hypothesis at t_s+100 is the true block set; "
                 "* = observationally ambiguous, not in the identifiable rate)")
    for p, s in res["parts"].items():
        lines.append(_summary_line(f"part {p}", s))
    overall = {"cases": len(res["cases"]), "worst_harm": res["worst_harm"], "worst_closure": res["worst_closure"],
               "unsafe": res["unsafe"], **res["diagnosis"]}
    lines.append(_summary_line("all", overall))
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from ..core.registry import controller_names
    from .compare import parse_seeds

    ctrls = [c.strip() for c in args.controllers.split(",") if c.strip()]
    known = controller_names()
    for c in ctrls:
        if c not in known:
            raise ValueError(f"--controllers: unknown controller {c!r}; known: {', '.join(known)}")
    missing = [c for c in REQUIRED if c not in ctrls]
    if missing:
        raise ValueError(f"--controllers: the suite needs {', '.join(REQUIRED)} (missing {', '.join(missing)})")
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        raise ValueError(str(e) if str(e).startswith("--seeds") else f"--seeds: {e}") from None
    if args.workers < 1:
        raise ValueError("--workers: must be >= 1")
    if args.steps is not None and args.steps < 1:
        raise ValueError("--steps: must be >= 1")
    opts = backend_options(args)
    workers = opts.pop("workers")
    try:
        res = suite(args.dir, ctrls, seeds, args.model, args.steps, workers, progress=not args.quiet, **opts)
    except JobsFailed as e:
        report_failures(e.failed, "suite")
        print(f"suite: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(_finite(res)) if args.json else format_table(res))
    return 0
