"""Metric differences between two trees' `cfdash compare --json` (or `cfdash suite --json`) outputs, for a
change that moves last bits: per controller, the largest |change| of each mean metric, and the seeds whose
metrics moved by more than `--tol` (a closed-loop decision that landed elsewhere, not rounding); for a suite
output (no per-controller means), every leaf: numbers by |change|, the others by equality.

    python benchmarks/metrics_diff.py base.json new.json [--tol 1e-9]
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def _num(v):
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, (int, float)):
        return np.array([float(v)])
    if isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        return np.array(v, float)
    return None


def diff_dicts(a: dict, b: dict) -> dict[str, float]:
    out = {}
    for k, v in a.items():
        if k.startswith("step_us") or k not in b:
            continue
        x, y = _num(v), _num(b[k])
        if x is not None and y is not None and x.shape == y.shape:
            with np.errstate(invalid="ignore"):
                d = np.abs(x - y)
            out[k] = float(np.nanmax(d)) if d.size else 0.0
    return out


def print_worst(worst: dict[str, float], title: str) -> None:
    """The largest |change| of each metric, one a line."""
    print(title)
    for k, v in sorted(worst.items()):
        print(f"  {k:28s} {v:.3g}")


def walk(a, b, path, rows):
    """Find every dict holding a 'mean' (and maybe 'per_seed') below a and b."""
    if isinstance(a, dict) and isinstance(b, dict):
        if "mean" in a and isinstance(a["mean"], dict):
            rows.append((path, a, b))
            return
        for k in a:
            if k in b:
                walk(a[k], b[k], path + (str(k),), rows)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            name = x.get("name", x.get("scenario", i)) if isinstance(x, dict) else i
            walk(x, y, path + (str(name),), rows)


def flat(x, path=()):
    """(path, leaf) for every leaf of a JSON value."""
    if isinstance(x, dict):
        for k, v in x.items():
            yield from flat(v, path + (str(k),))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from flat(v, path + (str(i),))
    else:
        yield path, x


def flat_diff(a, b, tol: float) -> None:
    """Every leaf of two JSON documents (a `cfdash suite --json` output): numbers by |difference| (timing keys
    left out), others (booleans, strings, None) by equality."""
    fa, fb = dict(flat(a)), dict(flat(b))
    worst: dict[str, tuple[float, str]] = {}
    other, big = [], []
    for k, v in fa.items():
        if any(p.startswith("step_us") for p in k) or k not in fb:
            continue
        w = fb[k]
        num = (isinstance(v, (int, float)) and not isinstance(v, bool) and isinstance(w, (int, float))
               and not isinstance(w, bool))
        if num:
            d = abs(float(w) - float(v))
            leaf = k[-1]
            if d > worst.get(leaf, (-1.0, ""))[0]:
                worst[leaf] = (d, "/".join(k))
            if d > tol:
                big.append((d, "/".join(k), v, w))
        elif v != w:
            other.append(("/".join(k), v, w))
    print(f"{len(fa)} leaves; {len(big)} numbers moved by more than {tol}; {len(other)} other leaves differ")
    for d, k, v, w in sorted(big, reverse=True)[:40]:
        print(f"  {d:.3g}  {k}: {v} -> {w}")
    for k, v, w in other[:40]:
        print(f"  {k}: {v!r} -> {w!r}")
    print("largest |change| of each numeric leaf name:")
    for leaf, (d, k) in sorted(worst.items()):
        print(f"  {leaf:28s} {d:.3g}  ({k})")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--tol", type=float, default=1e-9)
    ap.add_argument("--quiet", action="store_true", help="only the rows with a moved seed")
    args = ap.parse_args()
    with open(args.a) as f:
        a = json.load(f)
    with open(args.b) as f:
        b = json.load(f)
    rows: list = []
    walk(a, b, (), rows)
    if not rows:
        flat_diff(a, b, args.tol)
        return
    worst: dict[str, float] = {}
    moved_total = 0
    for path, x, y in rows:
        dm = diff_dicts(x["mean"], y["mean"])
        for k, v in dm.items():
            worst[k] = max(worst.get(k, 0.0), v)
        moved = []
        for i, (sa, sb) in enumerate(zip(x.get("per_seed", []), y.get("per_seed", []))):
            d = diff_dicts(sa, sb)
            big = {k: v for k, v in d.items() if v > args.tol}
            if big:
                moved.append((i, big))
        moved_total += len(moved)
        top = max(dm.items(), key=lambda kv: kv[1]) if dm else ("-", 0.0)
        if moved or not args.quiet:
            print(f"{'/'.join(path):60s} max |d mean| {top[1]:.3g} ({top[0]}); seeds moved > tol: {len(moved)}")
            for i, big in moved:
                print("    seed index", i, {k: round(v, 6) for k, v in sorted(big.items(), key=lambda kv: -kv[1])[:6]})
    print(f"{len(rows)} rows, {moved_total} seed-runs moved by more than {args.tol}")
    print_worst(worst, "largest |change| of each mean metric:")


if __name__ == "__main__":
    main()
