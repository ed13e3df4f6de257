"""How often a template's base and tip are found right: ``scan.find_base_tip`` on the flat scans
of ``tests/leafgen.py``'s independent cases (its own outlines, textures and petioles), against
leafgen's true base and tip.

    python benchmarks/bench_base_tip.py --seeds 0-99          # tuning seeds
    python benchmarks/bench_base_tip.py --seeds 3000-3099     # held out

A scan counts as right when both the base and the tip are within ``--tol`` (default 15 %) of the
leaf's length of the truth. Prints each miss (seed, outline, texture, petiole or not, the rule
that decided, swapped or off) and the count per rule, right and wrong. Rendering a case takes
about 2.5 s.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import leafgen  # noqa: E402
from fit_independent import parse_seeds  # noqa: E402


def score(seed: int, tol: float) -> dict:
    from wiltfit.scan import find_base_tip
    from wiltfit.segmentation import segment_leaf

    case = leafgen.make_case(seed, view="side", image_size=(320, 240), px_per_cm=10.0)
    row = dict(seed=seed, outline=case.truth["outline"], texture=case.truth["texture"],
               petiole=bool(case.truth["scan_petiole"]))
    try:
        base, tip, info = find_base_tip(segment_leaf(case.scan), case.scan)
    except Exception as e:  # a scan the rules cannot read counts as a miss
        return dict(row, rule="error", right=False, how=f"{type(e).__name__}: {e}")
    L = float(np.linalg.norm(case.scan_base_px - case.scan_tip_px))
    right = bool(np.linalg.norm(base - case.scan_base_px) < tol * L and np.linalg.norm(tip - case.scan_tip_px) < tol * L)
    swapped = bool(np.linalg.norm(base - case.scan_tip_px) < tol * L)
    return dict(row, rule=info["rule"], right=right, how="" if right else ("swapped" if swapped else "off"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-99")
    ap.add_argument("--tol", type=float, default=0.15, help="fraction of the length")
    ap.add_argument("--json", help="write the rows here")
    a = ap.parse_args(argv)
    rows = []
    for seed in parse_seeds(a.seeds):
        r = score(seed, a.tol)
        rows.append(r)
        if not r["right"]:
            print(f"miss  seed {seed:5d}  {r['outline']:>10} {r['texture']:>8} {'petiole' if r['petiole'] else '-':>7}  "
                  f"rule {r['rule']:<16} {r['how']}", flush=True)
    per_rule = collections.Counter((r["rule"], r["right"]) for r in rows)
    for rule in sorted({k[0] for k in per_rule}):
        print(f"{rule:<18} right {per_rule[(rule, True)]:4d}  wrong {per_rule[(rule, False)]:4d}")
    wrong = sum(not r["right"] for r in rows)
    print(f"wrong {wrong} of {len(rows)}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
