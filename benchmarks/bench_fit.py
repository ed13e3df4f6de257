"""Speed of a fit: seconds per leaf after compile, and what the first call (compile) costs.

Leaves from ``tests/leafgen.py`` (independent of wiltfit), side views at ``--size`` and
``--px-per-cm``, each with its own template rebuilt from its scan: templates of one size bucket
share one compiled solver, so only the first leaf of a bucket compiles.

    python benchmarks/bench_fit.py [--seeds 0-5] [--size 960x720] [--px-per-cm 40]

Prints per leaf: the template's size bucket, whether it compiled, and the fit's seconds; then
the median seconds per leaf over the leaves that did not compile. The fit runs through the
public :func:`wiltfit.fit.fit_views`; the bucket is read from ``wiltfit.fit._template.Layout``
(internal: the padded sizes decide which leaves share a compiled solver). SciPy's
``least_squares`` in the same stages is ``bench_fit_scipy.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import leafgen  # noqa: E402
from fit_independent import parse_seeds  # noqa: E402


def main(argv=None):
    import jax

    jax.config.update("jax_enable_x64", True)
    import wiltfit
    from wiltfit.fit import View, fit_views
    from wiltfit.fit._template import Layout

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-5")
    ap.add_argument("--size", default="960x720")
    ap.add_argument("--px-per-cm", type=float, default=40.0)
    a = ap.parse_args(argv)
    W, H = (int(x) for x in a.size.split("x"))
    seen, warm = set(), []
    for seed in parse_seeds(a.seeds):
        case = leafgen.make_case(seed, view="side", image_size=(W, H), px_per_cm=a.px_per_cm)
        tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
        bucket = tuple(sorted(Layout(tpl, 1).size.items()))
        first = bucket not in seen
        seen.add(bucket)
        view = View.orthographic(case.masks["side"], px_per_cm=case.px_per_cm["side"], view="side")
        t0 = time.perf_counter()
        fit = fit_views([view], tpl)
        sec = time.perf_counter() - t0
        if not first:
            warm.append(sec)
        print(f"seed {seed}: bucket {dict(bucket)} {'compiled' if first else 'warm':8s} {sec:6.2f} s  ({fit.steps} steps)", flush=True)
    if warm:
        print(f"per leaf after compile: median {np.median(warm):.2f} s, range {min(warm):.2f}-{max(warm):.2f} s over {len(warm)} leaves")


if __name__ == "__main__":
    main()
