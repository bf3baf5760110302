"""The paper's figures (Sec. V) from per-step traces over seeds, as PNG (matplotlib, Agg backend).

A trace set is {controller: {field: array (n_seeds, steps)}} for one scenario, with the fields of
`reproduce.TRACE_FIELDS`. Every curve is the mean over seeds with a band from the 5th to the 95th
percentile over seeds. A step shift is marked by a vertical dashed line at t_s, a drift (exp profile)
by a dashed line plus a shaded region from t_s on, as in the paper.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np

from ..core.scenario import Scenario

# one colour per registered controller (tests/integration/test_reproduce.py checks that none is missing);
# a controller registered by a user gets OTHER_COLOR
COLORS = {"cf": "#1f77b4", "nominal": "#d62728", "robust": "#2ca02c", "fixed": "#9467bd",
          "oracle": "#7f7f7f", "cf-no-ratelimit": "#ff7f0e", "cf-no-tightening": "#8c564b",
          "cf-theorem1": "#bcbd22"}
OTHER_COLOR = "#393b79"
LABELS = {"cf": "CF (full)", "nominal": "nominal MPC", "robust": "robust MPC", "fixed": "fixed model",
          "oracle": "oracle"}


def _color(c: str) -> str:
    return COLORS.get(c, OTHER_COLOR)


def _label(c: str) -> str:
    return LABELS.get(c, c)


STYLES = {"robust": "--", "fixed": "-.", "cf-no-tightening": (0, (1, 1)), "oracle": (0, (3, 1, 1, 1))}
ROLL = 50  # window (steps) of the rolling tracking RMSE in the comparison figures
BAND = (5, 95)

Traces = dict[str, dict[str, np.ndarray]]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def mark_shift(ax, scenario: Scenario) -> None:
    """Dashed line at each shift; drifts (exp profile) also shade [at, end)."""
    for i, s in enumerate(scenario.shifts):
        ax.axvline(s.at, color="k", ls="--", lw=1.0, label="shift $t_s$" if i == 0 else None)
        if s.profile == "exp":
            ax.axvspan(s.at, scenario.steps, color="0.5", alpha=0.12, lw=0,
                       label="drift" if i == 0 else None)


def band(ax, t: np.ndarray, a: np.ndarray, color: str, label: str | None, lw: float = 1.3,
         alpha: float = 0.22, ls: object = "-") -> None:
    """Mean over seeds (rows of `a`) with a 5-95 % percentile band."""
    a = np.asarray(a, dtype=float)
    ax.plot(t, a.mean(axis=0), color=color, lw=lw, label=label, ls=ls)
    if a.shape[0] > 1:
        lo, hi = np.percentile(a, BAND, axis=0)
        ax.fill_between(t, lo, hi, color=color, alpha=alpha, lw=0)


def rolling_rmse(e: np.ndarray, w: int = ROLL) -> np.ndarray:
    """Trailing RMSE over the last w steps (fewer at the start), per row of e (n_seeds, steps)."""
    sq = np.asarray(e, dtype=float) ** 2
    cs = np.concatenate([np.zeros((sq.shape[0], 1)), np.cumsum(sq, axis=1)], axis=1)
    n = sq.shape[1]
    hi = np.arange(1, n + 1)
    lo = np.maximum(0, hi - w)
    return np.sqrt((cs[:, hi] - cs[:, lo]) / (hi - lo))


def _t(tr: dict[str, np.ndarray]) -> np.ndarray:
    return np.arange(tr["x1"].shape[1])


def _finish(fig, axes, path: str, title: str, scenario: Scenario, n: int, note: str = "") -> str:
    axes = list(np.atleast_1d(axes))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_xlim(0, scenario.steps - 1)
    axes[-1].set_xlabel("step t")
    extra = f", {note}" if note else ""
    axes[0].set_title(f"{title}\n{scenario.name}{extra}: mean over {n} seeds, band {BAND[0]}-{BAND[1]} %", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    _plt().close(fig)
    return path


def _legend(ax, **kw) -> None:
    """Outside the axes, on the right: a legend never hides a curve."""
    kw.pop("loc", None)
    kw.pop("ncol", None)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, framealpha=0.85, **kw)


# ----------------------------------------------------------------------------- figure kinds


def tracking(path: str, sc: Scenario, tr: Traces, ctrl: str = "cf", note: str = "") -> str:
    plt = _plt()
    d = tr[ctrl]
    t = _t(d)
    fig, ax = plt.subplots(2, 1, figsize=(8.6, 4.6), sharex=True)
    ax[0].plot(t, d["r"][0], color="k", ls=":", lw=1.0, label="reference $r_t$")
    band(ax[0], t, d["x1"], _color(ctrl), f"$x_1$ ({_label(ctrl)})")
    mark_shift(ax[0], sc)
    ax[0].set_ylabel("$x_1$")
    _legend(ax[0], loc="lower left")
    ax[1].axhline(0, color="k", ls=":", lw=1.0, label="reference 0")
    band(ax[1], t, d["x2"], _color(ctrl), f"$x_2$ ({_label(ctrl)})")
    mark_shift(ax[1], sc)
    ax[1].set_ylabel("$x_2$")
    _legend(ax[1], loc="lower left")
    return _finish(fig, ax, path, "Tracking response (true state)", sc, d["x1"].shape[0], note)


def control(path: str, sc: Scenario, tr: Traces, ctrl: str = "cf", note: str = "") -> str:
    plt = _plt()
    d = tr[ctrl]
    t = _t(d)
    fig, ax = plt.subplots(figsize=(8.6, 3.2))
    band(ax, t, d["u"], _color(ctrl), f"$u_t$ ({_label(ctrl)})")
    for s in (1, -1):
        ax.axhline(s * sc.u_max, color="r", lw=1.2, label="$\\pm u_{max}$" if s == 1 else None)
    mark_shift(ax, sc)
    ax.set_ylim(-1.15 * sc.u_max, 1.15 * sc.u_max)
    ax.set_ylabel("$u_t$")
    _legend(ax, loc="lower left", ncol=3)
    return _finish(fig, ax, path, "Control input", sc, d["u"].shape[0], note)


def surprise(path: str, sc: Scenario, tr: Traces, ctrl: str = "cf", with_cfi: bool = False, note: str = "") -> str:
    """S_t (raw, -log p), the normalised surprise, alpha_t and optionally CFI_t, stacked."""
    plt = _plt()
    d = tr[ctrl]
    t = _t(d)
    rows = 4 if with_cfi else 3
    fig, ax = plt.subplots(rows, 1, figsize=(8.6, 1.9 * rows + 0.6), sharex=True)
    band(ax[0], t, d["s_raw"], _color(ctrl), "$S_t = -\\log p_\\theta(o_{t+1}|z_t,u_t)$")
    ax[0].set_ylabel("$S_t$")
    band(ax[1], t, d["s_norm"], "#17becf", "normalised surprise $\\tilde S_t \\geq 0$")
    ax[1].set_ylabel("$\\tilde S_t$")
    band(ax[2], t, d["alpha"], "#e377c2", "step size $\\alpha_t$")
    ax[2].set_ylabel("$\\alpha_t$")
    if with_cfi:
        band(ax[3], t, d["cfi"], _color(ctrl), "CFI$_t$")
        ax[3].axhline(1.0, color="r", lw=1.0, ls="-", label="bound CFI = 1")
        ax[3].set_ylabel("CFI$_t$")
        ax[3].set_ylim(-0.05, 1.15)
    for a in ax:
        mark_shift(a, sc)
        _legend(a, loc="upper left")
    title = "Surprise and bounded learning" if with_cfi else "Surprise $S_t$ and step size $\\alpha_t$"
    return _finish(fig, ax, path, f"{title} ({_label(ctrl)})", sc, d["s_raw"].shape[0], note)


def cfi(path: str, sc: Scenario, tr: Traces, ctrls: tuple[str, ...] = ("cf",), note: str = "") -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.6, 3.2))
    n = 0
    for c in ctrls:
        d = tr[c]
        band(ax, _t(d), d["cfi"], _color(c), f"CFI$_t$ ({_label(c)})")
        n = d["cfi"].shape[0]
    ax.axhline(1.0, color="r", lw=1.0, label="rate limit CFI = 1")
    mark_shift(ax, sc)
    top = max(1.15, float(max(np.percentile(tr[c]["cfi"], 95, axis=0).max() for c in ctrls)) * 1.1)
    ax.set_ylim(-0.05, top)
    ax.set_ylabel("CFI$_t = \\|\\theta_{t+1}-\\theta_t\\| / \\epsilon$")
    _legend(ax, loc="upper left", ncol=3)
    return _finish(fig, ax, path, "Cognitive-flexibility index", sc, n, note)


def safety(path: str, sc: Scenario, tr: Traces, ctrls: tuple[str, ...] = ("cf",), title: str = "Safety",
           note: str = "") -> str:
    """|x_i| against x_max,i (red) and the tightened bound x_max,i - beta_i (dashed, per controller)."""
    plt = _plt()
    fig, ax = plt.subplots(2, 1, figsize=(8.6, 4.8), sharex=True)
    n = 0
    for i in range(2):
        a = ax[i]
        for c in ctrls:
            d = tr[c]
            t = _t(d)
            n = d["x1"].shape[0]
            band(a, t, np.abs(d[f"x{i + 1}"]), _color(c), f"$|x_{i + 1}|$ ({_label(c)})", ls=STYLES.get(c, "-"))
            if np.any(d[f"xt{i + 1}"] < sc.x_max[i] - 1e-5):  # traces are float32
                a.plot(t, d[f"xt{i + 1}"].mean(axis=0), color=_color(c), ls="--", lw=0.9,
                       label=f"tightened bound ({_label(c)})")
        a.axhline(sc.x_max[i], color="r", lw=1.4, label=f"$x_{{max,{i + 1}}}$ = {sc.x_max[i]:g}")
        mark_shift(a, sc)
        # never clip a violation: the axis reaches the highest 95th-percentile excursion
        peak = max(float(np.percentile(np.abs(tr[c][f"x{i + 1}"]), BAND[1], axis=0).max()) for c in ctrls)
        a.set_ylim(0, max(1.12 * sc.x_max[i], 1.05 * peak))
        a.set_ylabel(f"$|x_{i + 1}|$")
        _legend(a, loc="lower left", ncol=3)
    return _finish(fig, ax, path, title, sc, n, note)


def compare(path: str, sc: Scenario, tr: Traces, ctrls: tuple[str, ...], title: str = "Comparison",
            note: str = "") -> str:
    """Top: x1 against r (means); bottom: rolling RMSE of x1 - r (window ROLL) with bands."""
    plt = _plt()
    fig, ax = plt.subplots(2, 1, figsize=(8.6, 5.0), sharex=True, gridspec_kw={"height_ratios": [1, 1.2]})
    t = _t(tr[ctrls[0]])
    ax[0].plot(t, tr[ctrls[0]]["r"][0], color="k", ls=":", lw=1.0, label="$r_t$")
    n = 0
    rm = {c: rolling_rmse(tr[c]["x1"] - tr[c]["r"]) for c in ctrls}
    for j, c in enumerate(ctrls):
        d = tr[c]
        n = d["x1"].shape[0]
        ls = STYLES.get(c, "-")
        label = _label(c)
        same = [o for o in ctrls[:j] if np.allclose(tr[o]["x1"], d["x1"], rtol=0, atol=1e-9)]
        if same:  # e.g. robust = nominal when the margin is never active: say so, the curves coincide
            label += f" (= {_label(same[0])})"
        ax[0].plot(t, d["x1"].mean(axis=0), color=_color(c), lw=1.0, label=label, ls=ls)
        band(ax[1], t, rm[c], _color(c), label, alpha=0.15, ls=ls)
    ax[0].set_ylabel("$x_1$ (mean)")
    ax[1].set_ylabel(f"RMSE($x_1 - r$), last {ROLL} steps")
    top = max(float(np.percentile(v, BAND[1], axis=0).max()) for v in rm.values())
    typical = float(np.median([v.mean(axis=0).max() for v in rm.values()]))
    if top > 4 * typical:  # one controller diverges: a log axis keeps the others readable
        ax[1].set_yscale("log")
        ax[1].set_ylim(bottom=0.5 * min(float(v.mean(axis=0)[ROLL:].min()) for v in rm.values()))
        ax[1].set_ylabel(f"RMSE($x_1 - r$), last {ROLL} steps (log)")
    else:
        ax[1].set_ylim(bottom=0)
    for a in ax:
        mark_shift(a, sc)
    _legend(ax[0])
    return _finish(fig, ax, path, title, sc, n, note)


# ----------------------------------------------------------------------------- the paper's set

FigureFn = Callable[[str, Scenario, Traces, str], str]  # (path, scenario, traces, note) -> path

# name -> (scenario, controllers whose traces it needs, how to draw it)
FIGURES: dict[str, tuple[str, tuple[str, ...], FigureFn]] = {
    "S1a-tracking": ("abrupt", ("cf",), lambda p, s, t, n: tracking(p, s, t, note=n)),
    "S1b-control": ("abrupt", ("cf",), lambda p, s, t, n: control(p, s, t, note=n)),
    "S1c-surprise": ("abrupt", ("cf",), lambda p, s, t, n: surprise(p, s, t, note=n)),
    "S1d-cfi": ("abrupt", ("cf",), lambda p, s, t, n: cfi(p, s, t, note=n)),
    "S1e-safety": ("abrupt", ("cf",), lambda p, s, t, n: safety(p, s, t, note=n)),
    "S1f-compare": ("abrupt", ("nominal", "robust", "cf"),
                    lambda p, s, t, n: compare(p, s, t, ("nominal", "robust", "cf"), "Comparison", note=n)),
    "S2a-tracking": ("obs-drift", ("cf",), lambda p, s, t, n: tracking(p, s, t, note=n)),
    "S2b-surprise": ("obs-drift", ("cf",), lambda p, s, t, n: surprise(p, s, t, with_cfi=True, note=n)),
    "S2c-safety": ("obs-drift", ("cf",), lambda p, s, t, n: safety(p, s, t, title="Safety feasibility", note=n)),
    "S2d-compare": ("obs-drift", ("nominal", "robust", "fixed", "cf", "cf-no-ratelimit", "cf-no-tightening"),
                    lambda p, s, t, n: compare(p, s, t, ("nominal", "robust", "fixed", "cf-no-ratelimit",
                                                      "cf-no-tightening", "cf"),
                                            "Tracking comparison with baselines and ablations", note=n)),
    "S3a-compare": ("gradual", ("nominal", "robust", "cf"),
                    lambda p, s, t, n: compare(p, s, t, ("nominal", "robust", "cf"), "Baseline comparison", note=n)),
    "S3b-cfi": ("gradual", ("cf",), lambda p, s, t, n: cfi(p, s, t, note=n)),
    # not in the paper: the safety-active scenario, where tightening matters
    "S4a-tight-safety": ("abrupt-tight", ("nominal", "robust", "cf", "cf-no-tightening"),
                         lambda p, s, t, n: safety(p, s, t, ("nominal", "cf-no-tightening", "robust", "cf"),
                                                "Safety with active constraints (not in the paper)", note=n)),
}


def traced_runs() -> dict[str, set[str]]:
    """scenario -> controllers whose per-step traces the figures need."""
    out: dict[str, set[str]] = {}
    for scn, ctrls, _ in FIGURES.values():
        out.setdefault(scn, set()).update(ctrls)
    return out


def save_traces(path: str, traces: dict[str, Traces]) -> None:
    """All traces in one compressed .npz (keys scenario/controller/field), for redrawing without rerunning."""
    arrays: dict[str, Any] = {f"{s}/{c}/{k}": v for s, tc in traces.items() for c, tr in tc.items()
                              for k, v in tr.items()}
    np.savez_compressed(path, **arrays)


def load_traces(path: str) -> dict[str, Traces]:
    out: dict[str, Traces] = {}
    with np.load(path) as z:
        for key in z.files:
            s, c, k = key.split("/")
            out.setdefault(s, {}).setdefault(c, {})[k] = z[key]
    return out


def make_all(out_dir: str, scenarios: dict[str, Scenario], traces: dict[str, Traces], note: str = "") -> list[str]:
    """Write every figure whose traces are present; returns the paths written."""
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for name, (scn, ctrls, fn) in FIGURES.items():
        if scn in traces and all(c in traces[scn] for c in ctrls):
            paths.append(fn(os.path.join(out_dir, f"{name}.png"), scenarios[scn], traces[scn], note))
    return paths
