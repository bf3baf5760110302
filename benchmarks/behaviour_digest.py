"""Behaviour digest of a tree: each run's metrics and a hash of every step record (timing removed), over a grid
of scenarios x controllers x model families x seeds, to compare a speed change against its base commit.

    OMP_NUM_THREADS=1 python benchmarks/behaviour_digest.py out.json          (in each tree, then:)
    python benchmarks/behaviour_digest.py --compare base.json new.json

Grid: linear and deep x abrupt, obs-drift, gradual x cf, nominal, oracle x seeds 0-2, plus fixed, robust,
cf-no-ratelimit, cf-no-tightening and cf-theorem1 on abrupt seed 0 (64 runs, about 35 s).
"""

from __future__ import annotations

import argparse
import hashlib
import json

import numpy as np


def grid() -> list[tuple[str, str, str, int]]:
    g = [(scn, ctrl, model, seed) for model in ("linear", "deep") for scn in ("abrupt", "obs-drift", "gradual")
         for ctrl in ("cf", "nominal", "oracle") for seed in (0, 1, 2)]
    g += [("abrupt", ctrl, model, 0) for ctrl in ("fixed", "robust", "cf-no-ratelimit", "cf-no-tightening",
                                                  "cf-theorem1") for model in ("linear", "deep")]
    return g


def digest(path: str) -> None:
    import cfdash

    out = {}
    for scn, ctrl, model, seed in grid():
        run = cfdash.simulate(scn, controller=ctrl, model=model, seed=seed)
        h = hashlib.sha1()
        for r in run.records:
            d = r.to_dict()
            d.pop("timing")
            h.update(json.dumps(d, sort_keys=True).encode())
        m = {k: v for k, v in run.metrics.items() if not k.startswith("step_us")}
        out[f"{scn}/{ctrl}/{model}/{seed}"] = {"hash": h.hexdigest(), "metrics": m, "u": [r.u for r in run.records]}
    with open(path, "w") as f:
        json.dump(out, f)
    print(f"{len(out)} runs -> {path}")


def compare(pa: str, pb: str) -> int:
    with open(pa) as f:
        a = json.load(f)
    with open(pb) as f:
        b = json.load(f)
    diff = 0
    for k in a:
        if a[k]["hash"] == b.get(k, {}).get("hash"):
            continue
        diff += 1
        du = np.max(np.abs(np.array(a[k]["u"]) - np.array(b[k]["u"]))) if k in b else float("nan")
        moved = {m: (v, b[k]["metrics"].get(m)) for m, v in a[k]["metrics"].items() if k in b
                 and b[k]["metrics"].get(m) != v}
        print(f"{k}: records differ, max |du| = {du:.3g}; metrics moved: {moved}")
    print(f"identical {len(a) - diff}, differing {diff}")
    return 1 if diff else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+")
    ap.add_argument("--compare", action="store_true", help="compare two digests (base.json new.json)")
    a = ap.parse_args()
    if a.compare:
        raise SystemExit(compare(*a.paths))
    digest(a.paths[0])


if __name__ == "__main__":
    main()
