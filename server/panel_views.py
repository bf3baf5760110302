"""What the live panel draws, as pure functions of step records (`cfdash.core.records.StepRecord`).

No viser here: `server.panel` owns the GUI handles and the threads; this module turns a window of
step records (and, in compare mode, the paired baseline run's records) into uPlot data tuples and
phase-plane geometry, so the arithmetic can be tested without a browser.

Charts (uPlot aligned mode, x = step t; the baseline series come first so the watched run is drawn
on top of them):

    x1        r, x1, x_hat1, baseline x1                      and the shift marker
    x2        x2, x_hat2, baseline x2
    u         u, +u_max, -u_max, baseline u
    surprise  S raw, S normalised, alpha (right axis), baseline S normalised
    cfi       CFI, the 1.0 line (the rate limit), baseline CFI
    tighten   beta1, beta2 (left); x_max1, x_tight1, x_max2, x_tight2 (right)

The shift marker is a series on its own fixed scale [0, 1]: -1 (below the plot, clipped) except at
the first sample at or after each shift time, where it is 1, so the line draws a full-height spike.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cfdash.core.records import StepRecord

# Colours: the watched run in saturated hues; the paired baseline as a wide translucent orange band
# drawn under it (visible even where both runs coincide); bounds in red.
BLUE, GREEN, GREY, RED, ORANGE, PURPLE, TEAL = ("#1f77b4", "#2ca02c", "#7f7f7f", "#d62728", "#ff7f0e",
                                                 "#9467bd", "#17becf")


BASE = "rgba(255, 127, 14, 0.45)"


@dataclass(frozen=True)
class Line:
    """One uPlot series: `get(record) -> float`; `baseline` reads the paired run's record."""

    label: str
    get: Callable[[StepRecord], float]
    stroke: str
    width: float = 1.5
    dash: tuple[float, ...] | None = None
    scale: str = "y"
    baseline: bool = False


@dataclass(frozen=True)
class Chart:
    key: str
    title: str
    lines: tuple[Line, ...]
    right_scale: str | None = None          # a second y scale drawn on the right axis
    right_label: str = ""
    y_label: str = ""
    extra_scales: dict[str, Any] = field(default_factory=dict)


CHARTS: tuple[Chart, ...] = (
    Chart("x1", "x1 vs reference", (
        Line("x1 baseline", lambda r: r.x[0], BASE, 4.0, baseline=True),
        Line("r", lambda r: r.r, GREY, 1.5, (6, 4)),
        Line("x1", lambda r: r.x[0], BLUE, 2.0),
        Line("x_hat1", lambda r: r.x_hat[0], GREEN, 1.5, (3, 3)),
    ), y_label="x1"),
    Chart("x2", "x2 (regulated to 0)", (
        Line("x2 baseline", lambda r: r.x[1], BASE, 4.0, baseline=True),
        Line("x2", lambda r: r.x[1], BLUE, 2.0),
        Line("x_hat2", lambda r: r.x_hat[1], GREEN, 1.5, (3, 3)),
    ), y_label="x2"),
    Chart("u", "input u and its bounds", (
        Line("u baseline", lambda r: r.u, BASE, 4.0, baseline=True),
        Line("u", lambda r: r.u, BLUE, 2.0),
        Line("+u_max", lambda r: r.bounds.u_max, RED, 1.0, (6, 4)),
        Line("-u_max", lambda r: -r.bounds.u_max, RED, 1.0, (6, 4)),
    ), y_label="u"),
    Chart("surprise", "surprise: raw, normalised; alpha (right)", (
        Line("S norm baseline", lambda r: r.surprise_norm, BASE, 4.0, baseline=True),
        Line("S raw", lambda r: r.surprise, PURPLE, 1.0),
        Line("S norm", lambda r: r.surprise_norm, RED, 2.0),
        Line("alpha", lambda r: r.alpha, GREEN, 1.5, scale="alpha"),
    ), right_scale="alpha", right_label="alpha", y_label="S"),
    Chart("cfi", "CFI = ||dtheta|| / epsilon (limit 1.0)", (
        Line("CFI baseline", lambda r: r.cfi, BASE, 4.0, baseline=True),
        Line("CFI", lambda r: r.cfi, BLUE, 2.0),
        Line("1.0", lambda r: 1.0, RED, 1.0, (6, 4)),
    ), y_label="CFI", extra_scales={"y": {"range": (0.0, 1.2)}}),
    Chart("tighten", "tightening beta (left) vs bounds (right)", (
        Line("beta1 baseline", lambda r: r.beta[0], BASE, 4.0, baseline=True),
        Line("beta1", lambda r: r.beta[0], BLUE, 2.0),
        Line("beta2", lambda r: r.beta[1], TEAL, 2.0),
        Line("x_max1", lambda r: r.bounds.x_max[0], RED, 1.0, (6, 4), scale="bound"),
        Line("x_tight1", lambda r: r.bounds.x_tight[0], BLUE, 1.0, (2, 2), scale="bound"),
        Line("x_max2", lambda r: r.bounds.x_max[1], PURPLE, 1.0, (6, 4), scale="bound"),
        Line("x_tight2", lambda r: r.bounds.x_tight[1], TEAL, 1.0, (2, 2), scale="bound"),
    ), right_scale="bound", right_label="bound", y_label="beta"),
)


def uplot_config(chart: Chart, compare: bool) -> dict[str, Any]:
    """Keyword arguments for `gui.add_uplot` (minus `data`): series, scales, axes, title."""
    series: list[dict[str, Any]] = [{"label": "t"}]
    for ln in chart.lines:
        s: dict[str, Any] = {"label": ln.label, "stroke": ln.stroke, "width": ln.width, "scale": ln.scale,
                             "points": {"show": False}}
        if ln.dash:
            s["dash"] = ln.dash
        if ln.baseline and not compare:
            s["show"] = False
        series.append(s)
    series.append({"label": "shift", "stroke": ORANGE, "width": 2.0, "scale": "mark",
                   "points": {"show": False}})
    scales: dict[str, Any] = {"x": {"time": False}, "mark": {"range": (0.0, 1.0)}}
    scales.update(chart.extra_scales)
    axes: list[dict[str, Any]] = [{"label": "step"}, {"label": chart.y_label, "size": 48}]
    if chart.right_scale:
        axes.append({"scale": chart.right_scale, "side": 1, "label": chart.right_label, "size": 48,
                     "grid": {"show": False}})
    return {"series": tuple(series), "scales": scales, "axes": tuple(axes), "title": chart.title}


def _val(get: Callable[[StepRecord], float], rec: StepRecord | None) -> float:
    if rec is None:
        return math.nan
    try:
        v = float(get(rec))
    except (IndexError, TypeError, ValueError):   # a null (diverged) value read back from JSON
        return math.nan
    return v


def marker(t: np.ndarray, shift_times: list[int]) -> np.ndarray:
    """-1 everywhere, 1 at the first sample at or after each shift time inside the window."""
    m = np.full(t.shape, -1.0)
    if t.size == 0:
        return m
    for ts in shift_times:
        if t[0] <= ts <= t[-1]:
            m[int(np.searchsorted(t, ts))] = 1.0
    return m


# Every line of every chart is one column of a per-record row, computed once per record (RowCache):
# re-extracting a 2000-step window for 45 series at each push cost ~50 ms; stacking cached rows ~2 ms.
COLUMNS: tuple[tuple[str, int, Line], ...] = tuple((ch.key, j, ln) for ch in CHARTS for j, ln in enumerate(ch.lines))
_COL = {(key, j): c for c, (key, j, _ln) in enumerate(COLUMNS)}


def record_row(rec: StepRecord | None) -> np.ndarray:
    """All chart values of one record, in COLUMNS order (NaN where the record lacks one)."""
    return np.array([_val(ln.get, rec) for _k, _j, ln in COLUMNS], dtype=float)


class RowCache:
    """record_row per step t, kept for the records of the last window only. One per watched run."""

    def __init__(self) -> None:
        self._rows: dict[int, np.ndarray] = {}

    def matrix(self, recs: Sequence[StepRecord]) -> np.ndarray:
        old, new = self._rows, {}
        for r in recs:
            row = old.get(r.t)
            new[r.t] = row if row is not None else record_row(r)
        self._rows = new
        if not recs:
            return np.zeros((0, len(COLUMNS)))
        return np.stack([new[r.t] for r in recs])

    def rows_for(self, ts: np.ndarray) -> np.ndarray:
        """Rows at the given steps (NaN rows where this run has none), after `matrix`."""
        nan = np.full(len(COLUMNS), np.nan)
        return np.stack([self._rows.get(int(t), nan) for t in ts]) if len(ts) else np.zeros((0, len(COLUMNS)))


def all_chart_data(recs: Sequence[StepRecord], base_recs: Sequence[StepRecord] | None, shift_times: list[int],
                   rows: RowCache | None = None, base_rows: RowCache | None = None) -> dict[str, tuple]:
    """{chart key: uPlot data tuple (t, one array per line, marker)} for a window of records.

    `base_recs` are the paired baseline run's records (None: no baseline; its hidden series are
    zeros, since non-finite values in a hidden series can still upset uPlot's auto-range).
    """
    rows = rows or RowCache()
    M = rows.matrix(recs)
    t = np.array([r.t for r in recs], dtype=float)
    if base_recs is not None:
        base_rows = base_rows or RowCache()
        base_rows.matrix(base_recs)
        B = base_rows.rows_for(t)
    else:
        B = np.zeros_like(M)
    mark = marker(t, shift_times)
    out = {}
    for ch in CHARTS:
        cols = [t]
        for j, ln in enumerate(ch.lines):
            c = _COL[(ch.key, j)]
            cols.append(np.ascontiguousarray((B if ln.baseline else M)[:, c]))
        cols.append(mark)
        out[ch.key] = tuple(cols)
    return out


def chart_data(chart: Chart, recs: Sequence[StepRecord], base_by_t: dict[int, StepRecord] | None,
               shift_times: list[int]) -> tuple[np.ndarray, ...]:
    """The uPlot data tuple of one chart (see all_chart_data); `base_by_t` maps t -> baseline record."""
    base = None if base_by_t is None else list(base_by_t.values())
    return all_chart_data(recs, base, shift_times)[chart.key]


# ----------------------------------------------------------------------------- phase plane

def box_segments(half: np.ndarray | Sequence[float], z: float = 0.0) -> np.ndarray:
    """The rectangle |x1| <= half[0], |x2| <= half[1] as 4 line segments, shape (4, 2, 3)."""
    a, b = float(half[0]), float(half[1])
    c = np.array([[-a, -b, z], [a, -b, z], [a, b, z], [-a, b, z]])
    return np.stack([np.stack([c[i], c[(i + 1) % 4]]) for i in range(4)])


def ellipse_segments(center: list[float] | np.ndarray, cov: list[list[float]] | np.ndarray,
                     k: float, n: int = 48, z: float = 0.0) -> np.ndarray:
    """The ellipse {x : (x - c)^T cov^-1 (x - c) = k^2} as n segments, shape (n, 2, 3).

    With k = sqrt(chi2_2(0.95)) = 2.448 this is the 95 % belief region of a 2-D Gaussian.
    """
    P = np.asarray(cov, dtype=float)
    P = 0.5 * (P + P.T)
    w, V = np.linalg.eigh(P)
    w = np.clip(w, 0.0, None)
    th = np.linspace(0.0, 2.0 * math.pi, n + 1)
    circle = np.stack([np.cos(th), np.sin(th)])                 # (2, n+1)
    pts = (V @ (np.sqrt(w)[:, None] * circle)).T * k + np.asarray(center, dtype=float)[:2]
    p3 = np.column_stack([pts, np.full(n + 1, z)])
    return np.stack([p3[:-1], p3[1:]], axis=1)


def grid_segments(half: float, step: float, z: float = 0.0) -> np.ndarray:
    """Lines x = k*step and y = k*step for |k*step| <= half, as segments (M, 2, 3)."""
    ks = np.arange(-half, half + 1e-9, step)
    if step >= half:
        ks = np.array([0.0])
    v = [[[k, -half, z], [k, half, z]] for k in ks]
    h = [[[-half, k, z], [half, k, z]] for k in ks]
    return np.array(v + h, dtype=float)


def polyline_segments(xy: np.ndarray | list, z: float = 0.0) -> np.ndarray:
    """Consecutive points (M, 2) as M-1 segments (M-1, 2, 3); a degenerate segment if M < 2."""
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(p) < 2:
        p = np.vstack([p, p]) if len(p) else np.zeros((2, 2))
    p3 = np.column_stack([p, np.full(len(p), z)])
    return np.stack([p3[:-1], p3[1:]], axis=1)


CHI2_95_2D = 2.4477468306808166   # sqrt of the 95 % quantile of chi-square with 2 degrees of freedom


# ----------------------------------------------------------------------------- diagnosis bar

#: the order of the rows of the diagnosis bar (others, if a bank ever scores them, come after, by name)
HYPOTHESIS_ORDER = ("none", "gain", "A", "B", "C", "A+B", "A+C", "B+C")


def hypothesis_key(name: str) -> tuple[int, str]:
    return (HYPOTHESIS_ORDER.index(name) if name in HYPOTHESIS_ORDER else len(HYPOTHESIS_ORDER), name)


@dataclass(frozen=True)
class HypothesisBar:
    name: str
    p: float            # posterior probability at the latest step (0 where that step did not score it)
    current: bool       # the block set the controller adapts now


@dataclass(frozen=True)
class Diagnosis:
    """What the controller thinks changed, at step `t`: one bar per hypothesis seen in the window."""

    t: int
    hypothesis: str
    bars: tuple[HypothesisBar, ...]
    since: int | None   # the step the current hypothesis took over (None: before the window)


def diagnosis(recs: Sequence[StepRecord]) -> Diagnosis | None:
    """The diagnosis bar of a window of records; None for a controller without a bank (no scores).

    Rows: every hypothesis scored anywhere in the window, in HYPOTHESIS_ORDER, so rows do not come
    and go while the bank opens and closes (a closed bank reports only its winner, at 1.0).
    """
    if not recs or recs[-1].hypothesis_scores is None:
        return None
    last = recs[-1]
    names: set[str] = set()
    for r in recs:
        if r.hypothesis_scores:
            names.update(r.hypothesis_scores)
    cur = last.hypothesis or "none"
    names.add(cur)
    scores = last.hypothesis_scores or {}
    bars = tuple(HypothesisBar(n, float(scores.get(n, 0.0)), n == cur) for n in sorted(names, key=hypothesis_key))
    since = None
    for prev, r in zip(reversed(recs[:-1]), reversed(recs), strict=False):
        if prev.hypothesis != r.hypothesis:
            since = r.t
            break
    return Diagnosis(last.t, cur, bars, since)


def hypothesis_changes(recs: Sequence[StepRecord]) -> list[tuple[int, str]]:
    """(t, new hypothesis) wherever the hypothesis differs from the step before, inside the window."""
    return [(r.t, r.hypothesis or "none") for prev, r in zip(recs[:-1], recs[1:], strict=True)
            if prev.hypothesis != r.hypothesis]


def _pct(p: float) -> str:
    if not math.isfinite(p):
        return "–"
    if p <= 0.0:
        return "0 %"
    return f"{100 * p:.1f} %" if p >= 0.001 else "<0.1 %"


def diagnosis_html(d: Diagnosis | None, controller: str = "", note: str | None = None) -> str:
    """The diagnosis bar as HTML for `gui.add_html` (inline styles only; names are escaped).

    `d` None: greyed, with `note` if given, else "<controller> has no hypothesis bank"."""
    import html

    if d is None:
        who = html.escape(controller) if controller else "this controller"
        text = html.escape(note) if note is not None else f"No diagnosis: {who} has no hypothesis bank."
        return f'<div data-diag="off" style="opacity:.55;font-size:13px;padding:2px 0">{text}</div>'
    cur = html.escape(d.hypothesis)
    what = "nothing (none)" if d.hypothesis == "none" else f"<b>{cur}</b>"
    since = f" since t = {d.since}" if d.since is not None else ""
    rows = [f'<div style="font-size:13px;margin:0 0 4px">Adapting {what}{since} · t = {d.t}</div>']
    for b in d.bars:
        w = max(0.0, min(1.0, b.p)) * 100 if math.isfinite(b.p) else 0.0
        color, weight = (BLUE, 600) if b.current else ("#9aa4b2", 400)
        rows.append(
            f'<div data-hyp="{html.escape(b.name)}" data-p="{b.p!r}" style="display:flex;align-items:center;'
            f'gap:6px;margin:2px 0;font-size:12px;font-weight:{weight}">'
            f'<span style="width:36px">{html.escape(b.name)}</span>'
            '<span style="flex:1;height:12px;background:#eef0f4;border-radius:3px;overflow:hidden">'
            f'<span data-fill style="display:block;height:100%;width:{w:.2f}%;background:{color}"></span></span>'
            f'<span style="width:52px;text-align:right;font-variant-numeric:tabular-nums">{_pct(b.p)}</span></div>')
    rows.append('<div style="font-size:11px;opacity:.6;margin-top:3px">posterior P(hypothesis | window); '
                "blue: the block set the controller adapts</div>")
    return "\n".join(rows)
