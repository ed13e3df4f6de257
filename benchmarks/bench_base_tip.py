"""How often a template's base and tip are found right: ``scan.find_base_tip`` on the flat scans
of ``tests/leafgen.py``'s independent cases (its own outlines, textures and petioles), against
leafgen's true base and tip.

    python benchmarks/bench_base_tip.py --seeds 0-99          # tuning seeds
    python benchmarks/bench_base_tip.py --seeds 3000-3099     # held out

A scan counts as right when both the base and the tip are within ``--tol`` (default 15 %) of the
leaf's length of the truth. The ends are those the template gets (``template_from_scan``'s base
and tip pixels); where both are right, how far each is from the truth is reported too, as a
distribution in % of the length. Prints each miss (seed, outline, texture, petiole or not, the rule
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
    from wiltfit.scan import find_base_tip, template_from_scan

    case = leafgen.make_case(seed, view="side", image_size=(320, 240), px_per_cm=10.0)
    row = dict(seed=seed, outline=case.truth["outline"], texture=case.truth["texture"],
               petiole=bool(case.truth["scan_petiole"]))
    try:
        # the ends the template gets (its base and tip pixels), and the rule that told them
        tpl = template_from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
        base, tip = np.asarray(tpl.base_px, float), np.asarray(tpl.tip_px, float)
        info = find_base_tip(tpl.leaf_mask, case.scan)[2]
    except Exception as e:  # a scan the rules cannot read counts as a miss
        return dict(row, rule="error", right=False, how=f"{type(e).__name__}: {e}")
    b0, t0 = case.scan_base_px, case.scan_tip_px
    L = float(np.linalg.norm(b0 - t0))
    right = bool(np.linalg.norm(base - b0) < tol * L and np.linalg.norm(tip - t0) < tol * L)
    swapped = bool(np.linalg.norm(base - t0) < tol * L)
    # where the ends are right, how far off each is (fractions of the length): along the
    # leaf's axis (+ = toward the tip) and in all
    ax = (t0 - b0) / L
    return dict(row, rule=info["rule"], right=right, how="" if right else ("swapped" if swapped else "off"),
                base_err=float(np.linalg.norm(base - b0)) / L, tip_err=float(np.linalg.norm(tip - t0)) / L,
                base_along=float((base - b0) @ ax) / L, tip_along=float((tip - t0) @ ax) / L)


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
    ok = [r for r in rows if r["right"]]
    for end in ("base", "tip"):
        e = 100 * np.array([r[f"{end}_err"] for r in ok])
        al = 100 * np.array([r[f"{end}_along"] for r in ok])
        if len(e):
            print(f"{end} error where both ends are right (% of the length): median {np.median(e):.2f}, "
                  f"p90 {np.percentile(e, 90):.2f}, max {e.max():.2f}; over 1 %: {int((e > 1).sum())}, "
                  f"over 3 %: {int((e > 3).sum())}; along the axis median {np.median(al):+.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
