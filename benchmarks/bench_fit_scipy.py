"""wiltfit's fit against ``scipy.optimize.least_squares`` on the same residual, stages and starts.

Both fits run through one stage driver, :func:`wiltfit.fit.fit_views`: the same candidate starts
scored the same way, the same four stages with the same priors and step budgets, the same choice
of the best track, and the same post-processing (rendering the fit, its outline quality,
standard errors, traits). Only each stage's solve differs:

- **wiltfit**: optimistix Levenberg–Marquardt (``rtol = atol = 1e-4``, Cholesky of the damped
  normal equations), compiled once and vmapped over the tracks, parameters scaled by the
  Jacobian's column norms at the start;
- **SciPy**: ``least_squares(method="trf"`` or ``"lm", x_scale="jac")`` per track, with the
  compiled JAX residual as ``fun`` and its compiled forward-mode Jacobian (``jax.jacfwd``) as
  ``jac`` (the very functions the fit's ``Solver`` uses for standard errors).

Matched tolerances. optimistix stops after an accepted step that changes every (column-scaled)
parameter by less than ``atol + rtol |y_i|`` *and* every residual by less than
``atol + rtol |r_k|``. The residual test bounds the change of the cost ``F = ½ Σ r²`` by about
``2 rtol F + atol Σ |r|``, which is SciPy's ``ftol`` test with ``ftol = rtol``; the parameter test
is SciPy's ``xtol`` test (``‖Δx‖ < xtol (xtol + ‖x‖)``) with ``xtol = rtol``. optimistix has no
gradient test, so ``gtol`` is off (``None`` for trf; 1e-15 for lm, which needs one). SciPy stops
when *either* of its tests holds, so if anything it may stop earlier. The step budgets match too:
``max_nfev`` is the stage's ``max_steps`` (each optimistix step, accepted or not, evaluates the
residual once, like each of SciPy's function evaluations).

Timing. For each leaf and each method the JAX caches are cleared first (``jax.clear_caches()``),
so the first call ("cold") compiles everything the fit compiles — for wiltfit the solver and the
scoring, residual, Jacobian and shape programs; for SciPy the latter four. "Warm" is the same fit
again, the fastest of ``--repeat`` runs, wiltfit's and SciPy's alternating (on a shared machine
the load then weighs on both alike). The template, the view and its silhouette are built outside
the timers; wall-clock seconds. NumPy's BLAS runs on one thread (``OPENBLAS_NUM_THREADS``, see
below), for both.

Internal API used, and why: :class:`wiltfit.fit._objective.Solver`, the fit's documented hook
for another solve (a subclass replacing ``solve`` alone, passed as ``fit_views(solver=...)``):
it is what lets SciPy run inside the same stages, starts and post-processing instead of a copy
of them; its ``rtol``, ``atol``, ``max_steps``, ``residual`` and ``jacobian``; and
``wiltfit.fit._template.bucket_sizes`` (via ``Layout``) to print the size bucket.

Leaves from ``tests/leafgen.py`` (independent of wiltfit), side views, leafgen's mask, the
template rebuilt from the leaf's flat scan, the base pixel estimated. Run from the repository root:

    python benchmarks/bench_fit_scipy.py [--seeds 0-2] [--size 960x720] [--px-per-cm 40] [--method trf|lm]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

# NumPy's BLAS on one thread (set before NumPy loads; an environment variable set by the caller
# wins). SciPy's trust-region steps are SVDs of the Jacobian, and on a shared 2-core machine
# OpenBLAS's threads fight XLA's and everything else: a 700x54 SVD took 340 ms with them, 4.5 ms
# without. wiltfit's own NumPy work (standard errors) runs under the same setting.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import leafgen  # noqa: E402
from fit_independent import parse_seeds  # noqa: E402


def scipy_solver(method: str):
    """A :class:`wiltfit.fit._objective.Solver` whose stage solve is SciPy's ``least_squares``."""
    import scipy.optimize

    from wiltfit.fit._objective import Solver

    class ScipySolve(Solver):
        def solve(self, y0, args):
            y0 = np.asarray(y0, dtype=float)
            ys, codes, steps, costs, rs, Js = [], [], [], [], [], []
            a = args  # the args are shared by the batch of starts
            for i in range(y0.shape[0]):
                s = scipy.optimize.least_squares(
                    lambda y: np.asarray(self.residual(y, a)),
                    y0[i],
                    jac=lambda y: np.asarray(self.jacobian(y, a)),
                    method=method,
                    x_scale="jac",
                    ftol=self.rtol,
                    xtol=self.rtol,
                    gtol=1e-15 if method == "lm" else None,
                    max_nfev=self.max_steps,
                )
                finite = np.all(np.isfinite(s.x)) and np.all(np.isfinite(s.fun))
                # outcome codes of wiltfit.fit._objective.OUTCOMES: successful, max steps, non-finite
                codes.append(2 if not finite else (0 if s.status > 0 else 1))
                ys.append(s.x)
                steps.append(s.nfev)
                costs.append(float(np.sum(s.fun**2)))
                rs.append(s.fun)
                Js.append(np.asarray(self.jacobian(s.x, a)))  # as wiltfit's solve returns it
            return np.array(ys), np.array(codes), np.array(steps), np.array(costs), np.array(rs), np.array(Js)

    ScipySolve.__name__ = ScipySolve.__qualname__ = f"ScipySolve_{method}"
    return ScipySolve


def cold(fit_views, view, tpl, solver) -> float:
    """Seconds of a fit that compiles everything it runs (the JAX caches cleared first)."""
    import jax

    jax.clear_caches()
    t0 = time.perf_counter()
    fit_views([view], tpl, solver=solver)
    return time.perf_counter() - t0


def warm(fit_views, view, tpl, solver):
    """``(FitResult, seconds)`` of a fit whose programs are compiled."""
    t0 = time.perf_counter()
    fit = fit_views([view], tpl, solver=solver)
    return fit, time.perf_counter() - t0


def main(argv=None):
    import jax

    jax.config.update("jax_enable_x64", True)
    import wiltfit
    from wiltfit.fit import View, fit_views
    from wiltfit.fit._template import Layout

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-2")
    ap.add_argument("--size", default="960x720", help="photo size WxH")
    ap.add_argument("--px-per-cm", type=float, default=40.0)
    ap.add_argument("--method", choices=("trf", "lm"), default="trf", help="least_squares method")
    ap.add_argument("--repeat", type=int, default=3, help="warm runs of each (the fastest is kept)")
    a = ap.parse_args(argv)
    W, H = (int(x) for x in a.size.split("x"))
    methods = {"wiltfit": "levenberg-marquardt", f"scipy-{a.method}": scipy_solver(a.method)}
    rows = []
    print(f"{a.size} px at {a.px_per_cm:g} px/cm, side views; seconds per leaf (cold = with compile, warm = after)")
    for seed in parse_seeds(a.seeds):
        case = leafgen.make_case(seed, view="side", image_size=(W, H), px_per_cm=a.px_per_cm)
        tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
        view = View.orthographic(case.masks["side"], px_per_cm=case.px_per_cm["side"], view="side")
        bucket = Layout(tpl, 1).size
        row = dict(seed=seed, bucket=bucket, truth_droop=case.truth["droop_angle_deg"])
        # SciPy's cold run first: wiltfit's compiles every program SciPy's runs too, so that
        # afterwards both are warm
        for name, solver in reversed(methods.items()):
            row[name] = dict(cold=cold(fit_views, view, tpl, solver), warm=math.inf)
        # warm runs alternate between the two, the fastest of each kept: a shared machine's load
        # then weighs on both alike
        for _ in range(a.repeat):
            for name, solver in methods.items():
                fit, sec = warm(fit_views, view, tpl, solver)
                row[name]["warm"] = min(row[name]["warm"], sec)
                row[name].update(cost=fit.cost, droop=fit.traits.droop_angle_deg, steps=fit.steps,
                                 converged=fit.converged, iou=fit.iou)
        for name in methods:
            r = row[name]
            print(f"seed {seed} {name:10s} cold {r['cold']:7.2f} s  warm {r['warm']:6.2f} s  cost {r['cost']:10.5g} px^2  "
                  f"droop {r['droop']:6.2f} deg (truth {row['truth_droop']:.2f})  {r['steps']} steps  "
                  f"IoU {r['iou']:.3f}  converged {r['converged']}", flush=True)
        rows.append(row)

    w, s = methods
    print()
    print(f"ratio = {s} seconds / {w} seconds (above 1: wiltfit is faster)")
    print(f"| seed | bucket (joints, vertices, faces) | {w} cold s | {s} cold s | ratio | {w} warm s | {s} warm s "
          f"| ratio | cost {w} / {s} px² | droop {w} / {s} / truth ° |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        b = r["bucket"]
        print(f"| {r['seed']} | {b['joints']}, {b['vertices']}, {b['faces']} | {r[w]['cold']:.1f} | {r[s]['cold']:.1f} "
              f"| {r[s]['cold'] / r[w]['cold']:.2f} | {r[w]['warm']:.2f} | {r[s]['warm']:.2f} "
              f"| {r[s]['warm'] / r[w]['warm']:.2f} | {r[w]['cost']:.4g} / {r[s]['cost']:.4g} "
              f"| {r[w]['droop']:.2f} / {r[s]['droop']:.2f} / {r['truth_droop']:.2f} |")
    for k in ("cold", "warm"):
        tw, ts = sum(r[w][k] for r in rows), sum(r[s][k] for r in rows)
        print(f"total {k}: {w} {tw:.1f} s, {s} {ts:.1f} s, ratio {s}/{w} {ts / tw:.2f} over {len(rows)} leaves")


if __name__ == "__main__":
    main()
