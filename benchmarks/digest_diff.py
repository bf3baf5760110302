"""Summary of two `behaviour_digest.py` outputs for a change that moves last bits: per group of runs, how many
differ, the largest |du| over their step records, and the largest change of each metric.

    python benchmarks/digest_diff.py base.json new.json
"""

from __future__ import annotations

import json
import sys

import numpy as np
from metrics_diff import diff_dicts, print_worst  # a sibling script (run as python benchmarks/digest_diff.py)


def main() -> None:
    with open(sys.argv[1]) as f:
        a = json.load(f)
    with open(sys.argv[2]) as f:
        b = json.load(f)
    groups: dict[str, list[str]] = {}
    for k in a:
        scn, ctrl, model, _ = k.split("/")
        groups.setdefault(f"{ctrl}/{model}", []).append(k)
    worst: dict[str, float] = {}
    for g, keys in groups.items():
        nd, du = 0, 0.0
        for k in keys:
            if a[k]["hash"] == b[k]["hash"]:
                continue
            nd += 1
            du = max(du, float(np.max(np.abs(np.array(a[k]["u"]) - np.array(b[k]["u"])))))
            for m, d in diff_dicts(a[k]["metrics"], b[k]["metrics"]).items():
                worst[m] = max(worst.get(m, 0.0), d)
        print(f"{g:24s} runs {len(keys):2d}  differing {nd:2d}  max |du| {du:.3g}")
    print_worst(worst, "largest |change| of each metric over all runs:")


if __name__ == "__main__":
    main()
