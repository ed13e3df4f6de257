"""Speed of a fit: seconds per leaf after compile, and what the first call (compile) costs.

Leaves from ``tests/leafgen.py`` (independent of wiltfit), side views at ``--size`` and
``--px-per-cm``, each with its own template rebuilt from its scan: templates of one size bucket
share one compiled solver, so only the first leaf of a bucket compiles.

    python benchmarks/bench_fit.py [--seeds 0-5] [--size 960x720] [--px-per-cm 40]
    python benchmarks/bench_fit.py --seeds 100-109 --baseline ../old-checkout/src

Prints per leaf: the template's size bucket, whether it compiled, and the fit's seconds; then
the median seconds per leaf over the leaves that did not compile. With ``--baseline SRC`` (another
checkout's ``src/``), this code and that one each run in a process of their own, and every leaf
is fitted by one and then the other, the order alternating from leaf to leaf: on a shared
machine whose speed drifts, the two see the same conditions. It then prints each leaf's ratio of
seconds (baseline over this code) and their median. The fit runs through the
public :func:`wiltfit.fit.fit_views`; the bucket is read from ``wiltfit.fit._template.Layout``
(internal: the padded sizes decide which leaves share a compiled solver). SciPy's
``least_squares`` in the same stages is ``bench_fit_scipy.py``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import leafgen  # noqa: E402
from fit_independent import parse_seeds  # noqa: E402


def _fitter(size, px_per_cm):
    """A function of a seed that fits its leaf and returns ``(bucket, seconds, steps, droop)``."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import wiltfit
    from wiltfit.fit import View, fit_views
    from wiltfit.fit._template import Layout

    W, H = size

    def fit(seed):
        case = leafgen.make_case(seed, view="side", image_size=(W, H), px_per_cm=px_per_cm)
        tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
        bucket = tuple(sorted(Layout(tpl, 1).size.items()))
        view = View.orthographic(case.masks["side"], px_per_cm=case.px_per_cm["side"], view="side")
        t0 = time.perf_counter()
        res = fit_views([view], tpl)
        return bucket, time.perf_counter() - t0, int(res.steps), float(res.traits.droop_angle_deg)

    return fit


def _serve(size, px_per_cm):
    """The child of ``--baseline``: a seed per line in, one JSON line per fit out."""
    fit = _fitter(size, px_per_cm)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        bucket, sec, steps, droop = fit(int(line))
        print(json.dumps({"bucket": [list(b) for b in bucket], "seconds": sec, "steps": steps, "droop": droop}), flush=True)


def _side_by_side(seeds, size, px_per_cm, baseline: str) -> None:
    import os
    import subprocess

    codes = {"this code": str(HERE.parent / "src"), "baseline": str(Path(baseline).resolve())}
    procs = {}
    for name, src in codes.items():
        env = dict(os.environ, PYTHONPATH=src)
        cmd = [sys.executable, __file__, "--serve", "--size", f"{size[0]}x{size[1]}", "--px-per-cm", str(px_per_cm)]
        procs[name] = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        json.loads(procs[name].stdout.readline())  # imported
    seen = {k: set() for k in codes}
    ratios = []
    try:
        for i, seed in enumerate(seeds):
            order = list(codes) if i % 2 == 0 else list(codes)[::-1]
            out = {}
            for name in order:
                procs[name].stdin.write(f"{seed}\n")
                procs[name].stdin.flush()
                out[name] = json.loads(procs[name].stdout.readline())
            buckets = {k: tuple(map(tuple, out[k]["bucket"])) for k in codes}
            compiled = any(buckets[k] not in seen[k] for k in codes)
            for k in codes:
                seen[k].add(buckets[k])
            a, b = out["this code"], out["baseline"]
            note = "compiled"
            if not compiled:
                ratios.append(b["seconds"] / a["seconds"])
                note = f"baseline/this {ratios[-1]:.2f}"
            print(f"seed {seed}: this code {a['seconds']:6.2f} s ({a['steps']} steps, droop {a['droop']:.2f}), "
                  f"baseline {b['seconds']:6.2f} s ({b['steps']} steps, droop {b['droop']:.2f})  {note}", flush=True)
    finally:
        for p in procs.values():
            p.stdin.close()
            p.wait()
    if ratios:
        print(f"baseline's seconds over this code's, per leaf after compile: median {np.median(ratios):.2f}, "
              f"range {min(ratios):.2f}-{max(ratios):.2f} over {len(ratios)} leaves")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-5")
    ap.add_argument("--size", default="960x720")
    ap.add_argument("--px-per-cm", type=float, default=40.0)
    ap.add_argument("--baseline", metavar="SRC", help="another checkout's src/: fit every leaf with both, alternating")
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    size = tuple(int(x) for x in a.size.split("x"))
    if a.serve:
        return _serve(size, a.px_per_cm)
    if a.baseline:
        return _side_by_side(parse_seeds(a.seeds), size, a.px_per_cm, a.baseline)
    fit = _fitter(size, a.px_per_cm)
    seen, warm = set(), []
    for seed in parse_seeds(a.seeds):
        bucket, sec, steps, _ = fit(seed)
        first = bucket not in seen
        seen.add(bucket)
        if not first:
            warm.append(sec)
        print(f"seed {seed}: bucket {dict(bucket)} {'compiled' if first else 'warm':8s} {sec:6.2f} s  ({steps} steps)", flush=True)
    if warm:
        print(f"per leaf after compile: median {np.median(warm):.2f} s, range {min(warm):.2f}-{max(warm):.2f} s over {len(warm)} leaves")


if __name__ == "__main__":
    main()
