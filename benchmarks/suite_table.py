"""The README's suite table rows from a `cfdash suite --json` output, and what changed against another one.

    python benchmarks/suite_table.py suite.json [--closure 0.8] [--base base.json]

Per part (tuning, validation): cases, the worst harm and its case, harm <= 1.05, "oracle-relative" (cf's
harm at most max(1.05, the oracle's own harm, computed from the oracle's and the nominal's metrics as
SPEC section 8 computes cf's)), closure >= --closure where closure is defined, unsafe, the identifiable
diagnosis rate and no-shift stays none, as one markdown row. With --base: every case whose harm moved by
more than 0.005, closure by more than 0.01, or whose violations or safety changed (cases of one output
only are listed as new or gone).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from cfdash.experiments.suite import harm_of


def oracle_harm(case: dict) -> float | None:
    """The oracle's own harm: `harm_of` (SPEC section 8) with the oracle in cf's place."""
    m = case["metrics"]
    if not m.get("oracle") or not m.get("nominal"):
        return None
    return harm_of(m["oracle"], m["nominal"])


def part_row(name: str, cases: dict[str, dict], summary: dict, closure_min: float) -> str:
    harms = {k: c["harm"] for k, c in cases.items() if c["harm"] is not None}
    worst = max(harms, key=lambda k: harms[k]) if harms else None
    ok = sum(1 for h in harms.values() if h <= 1.05)
    orel = 0
    for c in cases.values():
        oh = oracle_harm(c)
        if c["harm"] is not None and c["harm"] <= max(1.05, oh if oh is not None else 1.05):
            orel += 1
    clo = [c["closure"] for c in cases.values() if c["closure"] is not None]
    n = len(cases)
    worst_s = f"{harms[worst]:.2f} ({worst.split('/', 1)[-1]})" if worst else "-"

    def rate(v: Any) -> str:
        return "-" if v is None else f"{v:.2f}"

    return (f"| {name} | {n} | {worst_s} | {ok} / {n} | {orel} / {n} | {sum(1 for x in clo if x >= closure_min)} / "
            f"{len(clo)} | {summary['unsafe']} | {rate(summary.get('identifiable_rate'))} | "
            f"{rate(summary.get('no_shift_stay_none_rate'))} |")


def _f(v: Any) -> str:
    return "-" if v is None else f"{v:.2f}"


def changes(base: dict, new: dict) -> list[str]:
    out = []
    for k in sorted(set(base) | set(new)):
        if k not in base:
            c = new[k]
            out.append(f"  new  {k}: harm {_f(c['harm'])}, closure {_f(c['closure'])}, violations "
                       f"{c['violations']['cf']}, safe {c['safe']}")
            continue
        if k not in new:
            out.append(f"  gone {k}")
            continue
        a, b = base[k], new[k]
        ha, hb, ca, cb = a["harm"], b["harm"], a["closure"], b["closure"]
        moved = (ha is None) != (hb is None) or (ha is not None and abs(hb - ha) > 0.005)
        moved |= (ca is None) != (cb is None) or (ca is not None and abs(cb - ca) > 0.01)
        moved |= a["violations"]["cf"] != b["violations"]["cf"] or a["safe"] != b["safe"]
        if moved:
            out.append(f"  {k}: harm {_f(ha)} -> {_f(hb)}, closure {_f(ca)} -> {_f(cb)}, violations "
                       f"{a['violations']['cf']} -> {b['violations']['cf']}, safe {a['safe']} -> {b['safe']}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("suite", help="a `cfdash suite --json` output")
    ap.add_argument("--closure", type=float, default=0.8, help="the closure target (0.8 linear, 0.7 deep)")
    ap.add_argument("--base", help="another suite output to compare with")
    a = ap.parse_args()
    res = json.load(open(a.suite))
    print("| part | cases | worst harm | harm <= 1.05 | oracle-relative | closure >= "
          f"{a.closure:g} | unsafe | identifiable diagnosis | no-shift stays none |")
    print("|---|---|---|---|---|---|---|---|---|")
    for part, summary in res["parts"].items():
        cases = {k: c for k, c in res["cases"].items() if (k.split("/", 1)[0] if "/" in k else ".") == part}
        print(part_row(part, cases, summary, a.closure))
    if a.base:
        base = json.load(open(a.base))
        print(f"\nchanged against {a.base}:")
        print("\n".join(changes(base["cases"], res["cases"])) or "  nothing")


if __name__ == "__main__":
    main()
