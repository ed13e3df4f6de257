"""Accuracy and speed of :func:`wiltfit.fit_points` on point clouds wiltfit did not make.

Each cloud is sampled by ``tests/leafgen.py`` (independent of wiltfit: its own outlines, mesh
and wilting law, a bent, twisted, folded and curled ribbon, not eq. (1)) from a 3D leaf:
20,000 points, 1 mm Gaussian noise, a band across the leaf holding 30 % of its area left empty,
2 % outliers in the bounding box, and 5 % of the points on a stem from the base. wiltfit gets
only the points (cm) and the leaf's flat scan with its px/cm: the template is rebuilt from the
scan (``LeafModel.from_scan``, automatic base and tip), and the base is estimated.

Errors are against leafgen's truth: the chord droop angle (base to tip), the tip drop as a
fraction of the length, the droop of each of the template's veins (its start and end mapped
through leafgen's own deformation of the flat leaf), and the RMS distance of the leaf's points
(not the stem's, nor the outliers) to the fitted mesh, as a multiple of the noise.

    python benchmarks/bench_points.py --seeds 0-9            # tuning seeds
    python benchmarks/bench_points.py --seeds 3000-3029      # held out (the reported figures)
    python benchmarks/bench_points.py --seeds 3000-3004 --scipy   # speed against SciPy

Speed: the first cloud compiles; "after compile" is every later cloud's ``fit_points`` (each with
its own template, all in one size bucket). With ``--scipy``, each cloud is also fitted with
``scipy.optimize.least_squares`` doing every stage's solve (the same starts, stages, residual,
Jacobian and step budget, matched tolerances: see ``bench_fit_scipy.py``), both warm, the
faster of two runs each, alternating.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import leafgen  # noqa: E402
from fit_independent import parse_seeds  # noqa: E402

NOISE_CM = 0.1


def droop_deg(d) -> float:
    d = np.asarray(d, dtype=float)
    return math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1])))


def make_case(seed: int):
    """leafgen's case of one cloud seed (its flat scan, 3D leaf and truth)."""
    return leafgen.make_case(seed, view="side", image_size=(320, 240), px_per_cm=10.0)


def make_cloud(seed: int, n: int = 20000, secondaries: int | None = None, case=None):
    """``(case, template, points, labels)`` of one held-out or tuning seed (``case``: its
    :func:`make_case`, when it is at hand)."""
    import wiltfit

    case = make_case(seed) if case is None else case
    kw = {} if secondaries is None else dict(venation_kw=dict(secondaries_per_side=secondaries))
    tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm, **kw)
    pts, labels = leafgen.sample_points(case, n, noise_cm=NOISE_CM, return_labels=True)
    return case, tpl, pts, labels


def errors(case, tpl, pts, labels, fit) -> dict:
    """The fit's errors against leafgen's truth."""
    from wiltfit.fit._fit import layout_of
    from wiltfit.fit._points import point_distances

    tr = case.truth
    out = dict(
        droop_err_deg=fit.traits.droop_angle_deg - tr["droop_angle_deg"],
        tip_drop_err=(fit.traits.tip_drop_cm - tr["tip_drop_cm"]) / tr["length_cm"],
    )
    # each template vein's chord, through leafgen's deformation of the flat leaf
    skel = tpl.skeleton
    vein_err = {}
    for k, name in enumerate(skel.vein_names):
        idx = skel.vein_joints(k)
        if len(idx) < 2:
            continue
        ends = np.asarray(skel.rest)[[idx[0], idx[-1]], :2]
        P = leafgen.deform(ends, case.length_cm, case.wilt)
        vein_err[name] = fit.traits.vein_droop_deg[name] - droop_deg(P[1] - P[0])
    out["vein_err_deg"] = vein_err
    placed = fit.vertices + np.asarray(fit.pose["base_xyz"])
    d = point_distances(pts[labels == 0], placed, layout_of(tpl, 1, 3))
    out["rms_over_noise"] = float(np.sqrt(np.mean(d**2))) / NOISE_CM
    return out


def summary(rows: list[dict]) -> dict:
    d = np.abs([r["droop_err_deg"] for r in rows])
    t = np.abs([r["tip_drop_err"] for r in rows])
    v = np.abs([e for r in rows for e in r["vein_err_deg"].values()])
    q = np.array([r["rms_over_noise"] for r in rows])
    s = np.array([r["seconds"] for r in rows[1:]]) if len(rows) > 1 else np.array([np.nan])
    return dict(
        n=len(rows),
        converged=int(sum(r["converged"] for r in rows)),
        droop_abs_deg=dict(median=float(np.median(d)), p90=float(np.percentile(d, 90)), max=float(d.max())),
        tip_drop_abs=dict(median=float(np.median(t)), p90=float(np.percentile(t, 90)), max=float(t.max())),
        vein_abs_deg=dict(median=float(np.median(v)), p90=float(np.percentile(v, 90)), max=float(v.max())),
        rms_over_noise=dict(median=float(np.median(q)), p90=float(np.percentile(q, 90)), max=float(q.max())),
        over_2deg=int((d > 2).sum()),
        unflagged_over_5deg=int(sum((abs(r["droop_err_deg"]) > 5) and r["converged"] for r in rows)),
        seconds_after_compile=dict(median=float(np.median(s)), p90=float(np.percentile(s, 90)), max=float(s.max())),
        compile_seconds=float(rows[0]["seconds"]),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="3000-3029")
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--scipy", action="store_true", help="also time SciPy's least_squares on each cloud")
    ap.add_argument("--json", help="write the rows and the summary here")
    ap.add_argument("--secondaries", type=int, help="secondary veins per side of a pinnate template (default: the template's)")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)  # as the command line runs the fit
    import wiltfit

    rows, failed = [], []
    for seed in parse_seeds(a.seeds):
        case = make_case(seed)
        try:
            case, tpl, pts, labels = make_cloud(seed, a.points, a.secondaries, case=case)
        except wiltfit.WiltfitError as e:  # a scan no template can be built from: a failure
            failed.append(dict(seed=seed, outline=case.truth["outline"], message=f"template: {e}"))
            print(f"seed {seed:5d} {failed[-1]['outline']:10s} NO TEMPLATE: {e}", flush=True)
            continue
        t0 = time.perf_counter()
        try:
            fit = wiltfit.fit_points(pts, tpl)
        except wiltfit.WiltfitError as e:  # e.g. a template whose base and tip were found together
            failed.append(dict(seed=seed, outline=case.truth["outline"], message=str(e)))
            print(f"seed {seed:5d} {case.truth['outline']:10s} REFUSED: {e}", flush=True)
            continue
        sec = time.perf_counter() - t0
        row = dict(seed=seed, seconds=sec, converged=bool(fit.converged), message=fit.message,
                   true_droop_deg=case.truth["droop_angle_deg"], outline=case.truth["outline"],
                   **errors(case, tpl, pts, labels, fit))
        if a.scipy:
            from bench_fit_scipy import scipy_solver

            sp = scipy_solver("trf")
            times = {"wiltfit": [], "scipy": []}
            for _ in range(2):
                for name, kw in (("wiltfit", {}), ("scipy", {"solver": sp})):
                    t1 = time.perf_counter()
                    f2 = wiltfit.fit_points(pts, tpl, **kw)
                    times[name].append(time.perf_counter() - t1)
                    if name == "scipy":
                        row["scipy_droop_err_deg"] = f2.traits.droop_angle_deg - case.truth["droop_angle_deg"]
            row["warm_seconds"] = min(times["wiltfit"])
            row["scipy_seconds"] = min(times["scipy"])
        rows.append(row)
        vmax = max(abs(e) for e in row["vein_err_deg"].values())
        print(f"seed {seed:5d} {row['outline']:10s} droop {row['true_droop_deg']:6.1f} err {row['droop_err_deg']:+6.2f} deg  "
              f"tip {100 * row['tip_drop_err']:+6.2f}% L  veins max {vmax:5.2f} deg  rms {row['rms_over_noise']:.2f} x noise  "
              f"{sec:5.2f} s  {'ok' if row['converged'] else 'NOT CONVERGED: ' + row['message']}"
              + (f"  warm {row['warm_seconds']:.2f} s, scipy {row['scipy_seconds']:.2f} s" if a.scipy else ""), flush=True)
    s = summary(rows)
    s["refused"] = len(failed)  # counted as failures (no template, or refused): not in the distributions above
    if a.scipy:
        ratio = np.array([r["scipy_seconds"] / r["warm_seconds"] for r in rows])
        s["scipy_over_wiltfit"] = dict(median=float(np.median(ratio)), min=float(ratio.min()), max=float(ratio.max()))
    print(json.dumps(s, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(dict(rows=rows, refused=failed, summary=s), indent=1, default=float))


if __name__ == "__main__":
    main()
