"""`cfdash plot RUN --out fig.png`: one recorded run as a figure (PNG or SVG; PDF works too).

RUN is a server run's telemetry (.jsonl), a recording written by cfdash (.rrd) or a per-step table
(.parquet, .csv from `cfdash run --out` or `cfdash export`). Six panels on one step axis, shifts as
dashed vertical lines in each:

    x1 with the reference r, the estimate, the box |x1| <= x_max1 and the tightened bound x_tight1
        (the bounds are drawn where they are within reach of the signal, else named in the legend)
    x2 with its box and tightened bound (the same way)
    u with |u| <= u_max
    normalised and smoothed surprise (symmetric log scale)
    CFI, the hypothesis posterior P(name) per hypothesis, and the adapted hypothesis as shaded spans
    the tightened bounds x_tight1, x_tight2 under the box x_max1, x_max2

From Python: `plot_table(cfdash.tables.read_table(path), "fig.svg")` or `plot_table(run.to_arrow(), ...)`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

import numpy as np

FORMATS = (".png", ".svg", ".pdf")
_HYP_COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]


def _col(table: Any, name: str) -> np.ndarray | None:
    if name not in table.column_names:
        return None
    c = table.column(name)
    if str(c.type) in ("string", "large_string"):
        return np.array(c.to_pylist(), dtype=object)
    return np.asarray(c.to_numpy(zero_copy_only=False), dtype=float)


def shift_times(table: Any) -> list[int]:
    """The steps at which shifts apply, from the `shifts` column (JSON lists of shift events)."""
    s, t = _col(table, "shifts"), _col(table, "t")
    if s is None or t is None:
        return []
    out: set[int] = set()
    for ti, v in zip(t, s):
        if isinstance(v, str) and v:
            try:
                evs = json.loads(v)
            except json.JSONDecodeError:
                continue
            out.update(int(e.get("at", ti)) for e in evs if isinstance(e, dict))
    return sorted(out)


def _spans(t: np.ndarray, labels: np.ndarray) -> list[tuple[float, float, str]]:
    out: list[tuple[float, float, str]] = []
    start = 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            if isinstance(labels[start], str):
                out.append((float(t[start]), float(t[i - 1]) + 1.0, labels[start]))
            start = i
    return out


def plot_table(table: Any, out: str, title: str | None = None, dpi: int = 120) -> str:
    """Draw the run's figure from its flat table (pyarrow) and save it to `out` (format by suffix)."""
    ext = os.path.splitext(out)[1].lower()
    if ext not in FORMATS:
        raise ValueError(f"--out: the format follows the suffix, one of {', '.join(FORMATS)}; got {out!r}")
    for need in ("t", "x1", "x2", "r", "u"):
        if need not in table.column_names:
            raise ValueError(f"RUN: the table has no column {need!r} (not a cfdash step table)")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = lambda n: _col(table, n)

    def req(n: str) -> np.ndarray:   # checked above
        v = _col(table, n)
        assert v is not None
        return v

    t = req("t")
    fig, axes = plt.subplots(6, 1, figsize=(11, 14), sharex=True, height_ratios=[3, 2, 2, 2, 2.4, 1.8])
    shifts = shift_times(table)

    def bounds(ax: Any, i: str, lim: float) -> float:
        """Draw the box and the tightened bound of x_i if within 1.6 lim; return the y limit."""
        xm, xt = c(f"x_max{i}"), c(f"x_tight{i}")
        top = lim
        for v, color, ls, lab in ((xm, "#b22222", "-", f"|x{i}| <= x_max{i}"),
                                  (xt, "#1f77b4", ":", "tightened bound")):
            if v is None or not np.isfinite(v).any():
                continue
            if float(np.nanmin(v)) <= 1.6 * lim:
                ax.plot(t, v, color=color, lw=1.0, ls=ls, label=lab)
                ax.plot(t, -v, color=color, lw=1.0, ls=ls)
                top = max(top, 1.08 * float(np.nanmax(v)) if float(np.nanmax(v)) <= 1.6 * lim else top)
            else:
                ax.plot([], [], color=color, lw=1.0, ls=ls,
                        label=f"{lab} (off scale: {float(np.nanmin(v)):.3g} .. {float(np.nanmax(v)):.3g})")
        return top

    ax = axes[0]
    ax.plot(t, c("r"), color="0.45", lw=1.2, ls="--", label="reference r")
    ax.plot(t, c("x1"), color="k", lw=1.3, label="x1 (true)")
    xh = c("x_hat1")
    if xh is not None:
        ax.plot(t, xh, color="#2ca02c", lw=0.9, alpha=0.8, label="x1 estimate")
    lim = max(1.2 * float(np.nanmax(np.abs(req("x1")))), 1.2 * float(np.nanmax(np.abs(req("r")))), 0.1)
    lim = bounds(ax, "1", lim)
    ax.set_ylim(-lim, lim)
    ax.set_ylabel("x1")
    ax.set_title("tracking", loc="left", fontsize=10)

    ax = axes[1]
    ax.plot(t, c("x2"), color="k", lw=1.2, label="x2 (true, regulated to 0)")
    lim2 = bounds(ax, "2", max(1.3 * float(np.nanmax(np.abs(req("x2")))), 0.1))
    ax.set_ylim(-lim2, lim2)
    ax.set_ylabel("x2")

    ax = axes[2]
    ax.plot(t, c("u"), color="#9467bd", lw=1.1, label="u")
    um = c("u_max")
    if um is not None:
        ax.plot(t, um, color="#b22222", lw=1.0, label="|u| <= u_max")
        ax.plot(t, -um, color="#b22222", lw=1.0)
    ax.set_ylabel("input u")

    ax = axes[3]
    for name, color, lab in (("surprise_norm", "#ff7f0e", "normalised surprise"),
                             ("surprise_smoothed", "#d62728", "smoothed (drives steps and tightening)")):
        v = c(name)
        if v is not None:
            ax.plot(t, v, color=color, lw=1.0, label=lab)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_ylabel("surprise (nats)")

    ax = axes[4]
    cfi = c("cfi")
    if cfi is not None:
        ax.plot(t, cfi, color="k", lw=1.0, label="CFI")
    score_names = [n for n in table.column_names if n.startswith("hypothesis_score_")]
    for i, n in enumerate(score_names):
        v = c(n)
        if v is not None:
            ax.plot(t, v, color=_HYP_COLORS[i % len(_HYP_COLORS)], lw=1.0, alpha=0.85,
                    label=f"P({n.removeprefix('hypothesis_score_')})")
    hyp = c("hypothesis")
    if hyp is not None:
        names = sorted({h for h in hyp if isinstance(h, str)})
        for a, b, h in _spans(t, hyp):
            if h != "none":
                k = (score_names.index(f"hypothesis_score_{h}") if f"hypothesis_score_{h}" in score_names
                     else names.index(h))
                ax.axvspan(a, b, color=_HYP_COLORS[k % len(_HYP_COLORS)], alpha=0.12, lw=0)
                ax.text(a, 1.04, f"adapts {h}", fontsize=8, va="bottom")
    ax.set_ylim(-0.02, 1.15)
    ax.set_ylabel("CFI, P(hypothesis)")

    ax = axes[5]
    for j, color in (("1", "#1f77b4"), ("2", "#2ca02c")):
        xm, xt = c(f"x_max{j}"), c(f"x_tight{j}")
        if xt is not None:
            ax.plot(t, xt, color=color, lw=1.1, label=f"x_tight{j} = x_max{j} - beta{j}")
        if xm is not None:
            ax.plot(t, xm, color=color, lw=0.8, ls="--", alpha=0.7, label=f"x_max{j}")
    ax.set_ylabel("tightened bounds")
    ax.set_xlabel("step t")

    for a in axes:
        for s in shifts:
            a.axvline(s, color="#b22222", ls="--", lw=0.9, alpha=0.7)
        a.grid(alpha=0.25)
        a.legend(loc="best", fontsize=7.5, ncol=4, framealpha=0.8)
    if shifts:
        axes[0].text(shifts[0], axes[0].get_ylim()[0], " shift", color="#b22222", fontsize=8, va="bottom")
    fig.suptitle(title or "cfdash run", fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", metavar="RUN", help="a server run's telemetry (.jsonl), a cfdash recording (.rrd), "
                                              "or a per-step table (.parquet, .csv)")
    p.add_argument("--out", required=True, metavar="FIG", help="the figure: .png, .svg or .pdf")
    p.add_argument("--title", default=None, help="figure title (default: the input's file name)")
    p.add_argument("--dpi", type=int, default=120, help="resolution of a PNG (default 120)")


def main(args: argparse.Namespace) -> int:
    from ..tables import read_table

    if os.path.splitext(args.out)[1].lower() not in FORMATS:
        raise ValueError(f"--out: the format follows the suffix, one of {', '.join(FORMATS)}; got {args.out!r}")
    if args.dpi < 10:
        raise ValueError(f"--dpi: must be >= 10, got {args.dpi}")
    try:
        table = read_table(args.run)
    except ValueError as e:
        raise ValueError(str(e).replace("input:", "RUN:", 1)) from None
    plot_table(table, args.out, title=args.title or os.path.basename(args.run), dpi=args.dpi)
    print(f"cfdash plot: wrote {args.out} ({table.num_rows} steps)", file=sys.stderr)
    return 0
