"""In-process A/B of the structural bank's refit (`HypothesisBank.fit`): a base tree against this one, on the
very fits of a cf run, interleaved, with a check that both give the same scores bit for bit.

    OMP_NUM_THREADS=1 python benchmarks/bank_fit_ab.py /path/to/base/worktree [--scenario abrupt] [--seed 1]
        [--model linear] [--rounds 12]

The run (this tree) is replayed once; the bank's state and window are captured at each refit, then each tree
refits all of them from copies (the base tree's classes over the same state), rounds alternating in order.
A bank fit is the cf tail (docs/speed.md): its parts set the p99 of a step.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("base", help="root of the base worktree (holding cfdash/)")
    ap.add_argument("--scenario", default="abrupt")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--model", default="linear")
    ap.add_argument("--rounds", type=int, default=12)
    a = ap.parse_args()
    link_dir = tempfile.mkdtemp(prefix="cfdash_ab_")
    os.symlink(os.path.join(os.path.abspath(a.base), "cfdash"), os.path.join(link_dir, "cfdash_base"))
    sys.path.insert(0, link_dir)
    import cfdash_base.core.bank as base_bank  # type: ignore[import-not-found]

    import cfdash
    import cfdash.core.bank as new_bank

    snaps = []
    fit_parts = new_bank.HypothesisBank._fit_parts

    def grab(self, st):  # type: ignore[no-untyped-def]
        snaps.append((copy.deepcopy(self), copy.deepcopy(st)))
        return fit_parts(self, st)

    new_bank.HypothesisBank._fit_parts = grab  # type: ignore[method-assign]
    cfdash.simulate(a.scenario, controller="cf", model=a.model, seed=a.seed)
    new_bank.HypothesisBank._fit_parts = fit_parts  # type: ignore[method-assign]

    def refit_all(mod) -> list:  # type: ignore[no-untyped-def]
        out = []
        for b, st in snaps:
            b2 = object.__new__(mod.HypothesisBank)
            b2.__dict__ = dict(b.__dict__)
            b2._theta = dict(b._theta)      # the warm starts a fit writes
            b2.cfg = mod.HypothesisConfig(**{f: getattr(b.cfg, f) for f in b.cfg.__dataclass_fields__})
            out.append(b2.fit(mod.WindowStats(st.M, st.n)))
        return out

    same = repr(refit_all(base_bank)) == repr(refit_all(new_bank))
    t: dict[str, list[float]] = {"base": [], "new": []}
    for r in range(a.rounds):
        order = (("base", base_bank), ("new", new_bank)) if r % 2 == 0 else (("new", new_bank), ("base", base_bank))
        for name, mod in order:
            t0 = time.perf_counter()
            refit_all(mod)
            t[name].append((time.perf_counter() - t0) / len(snaps) * 1e6)
    b, n = np.median(t["base"]), np.median(t["new"])
    print(f"{a.scenario} seed {a.seed}, {a.model}: {len(snaps)} refits, scores {'identical' if same else 'DIFFER'}; "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"us per refit (median of {a.rounds} rounds): base {b:.0f}, new {n:.0f}, new / base {n / b:.3f}")


if __name__ == "__main__":
    main()
