"""Accuracy of the fit on leaves wiltfit did not draw: ``tests/leafgen.py``'s independent cases.

Each case is a leaf of leafgen's own outlines (parametric and real scans), mesh, wilting law (a
bent, twisted, folded and curled ribbon, not eq. (1)), rasteriser, textures, shading, stem, noise,
blur and JPEG. wiltfit gets only what a user has: the photo, its px/cm, and the flat scan with its
px/cm. The template is rebuilt from the scan (``LeafModel.from_scan``, automatic base and tip)
and the base pixel in the photo is estimated. The errors are against leafgen's truth.

    python benchmarks/fit_independent.py --seeds 0-19            # tuning seeds
    python benchmarks/fit_independent.py --seeds 1000-1039       # held out
    python benchmarks/fit_independent.py --seeds 1000-1039 --view both --input mask
    python benchmarks/fit_independent.py --seeds 1000-1039 --x64   # in float64, as the CLI fits

Prints one line per case and the distribution: convergence rate, chord droop error (median, 90th
percentile, max), tip drop error as a fraction of the length, and whether every fit off by more
than 5 degrees is flagged not converged.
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

import leafgen  # noqa: E402


def parse_seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def fit_case(case, *, views=("side",), source="photo"):
    """Fit one leafgen case the way a user would; returns (FitResult, seconds)."""
    import wiltfit
    from wiltfit.fit import View, fit_views, photo_view

    tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    if source == "photo" and len(views) == 1:  # the user's path: segmentation, stem, base
        v = views[0]
        t0 = time.perf_counter()
        fit = wiltfit.fit_photo(case.photos[v], template=tpl, px_per_cm=case.px_per_cm[v], view=v)
        return fit, time.perf_counter() - t0
    if source == "photo":  # each photo as fit_photo takes it: a side view's stem, a top view's petiole
        vs = [photo_view(case.photos[v], px_per_cm=case.px_per_cm[v], view=v) for v in views]
    else:
        vs = [View.orthographic(case.masks[v], px_per_cm=case.px_per_cm[v], view=v) for v in views]
    t0 = time.perf_counter()
    fit = fit_views(vs, tpl)
    return fit, time.perf_counter() - t0


def errors(case, fit) -> dict:
    tr = case.truth
    return dict(
        droop_err_deg=fit.traits.droop_angle_deg - tr["droop_angle_deg"],
        tip_drop_err=(fit.traits.tip_drop_cm - tr["tip_drop_cm"]) / tr["length_cm"],
        area_err=(fit.traits.projected_area_cm2 - tr["projected_area_cm2"]) / tr["flat_area_cm2"],
    )


def summary(rows: list[dict]) -> dict:
    d = np.abs([r["droop_err_deg"] for r in rows])
    t = np.abs([r["tip_drop_err"] for r in rows])
    conv = np.array([r["converged"] for r in rows])
    return dict(
        n=len(rows),
        converged=int(conv.sum()),
        droop_median=float(np.median(d)), droop_p90=float(np.percentile(d, 90)), droop_max=float(d.max()),
        tip_drop_median=float(np.median(t)), tip_drop_p90=float(np.percentile(t, 90)),
        off_by_5_not_flagged=int(np.sum((d > 5) & conv)),
        converged_droop_p90=float(np.percentile(d[conv], 90)) if conv.any() else float("nan"),
    )


def report(rows: list[dict], json_path: str | None = None) -> dict:
    """Print the summary of ``rows`` (a row without a finite droop error is a case wiltfit
    refused, counted in ``errors``) and write the rows and the summary to ``json_path``."""
    ok = [r for r in rows if np.isfinite(r["droop_err_deg"])]
    s = summary(ok)
    s["errors"] = len(rows) - len(ok)
    print(json.dumps(s, indent=1))
    if json_path:
        Path(json_path).write_text(json.dumps(dict(rows=rows, summary=s), indent=1, default=float))
    return s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--view", choices=("side", "top", "both"), default="side")
    ap.add_argument("--input", choices=("photo", "mask"), default="photo", help="segment the photo, or use leafgen's true mask")
    ap.add_argument("--size", default="960x720", help="photo size WxH")
    ap.add_argument("--px-per-cm", type=float, default=40.0)
    ap.add_argument("--json", help="write the rows and the summary here")
    ap.add_argument("--x64", action="store_true",
                    help="fit in float64, as `wiltfit fit` does (default: JAX's float32, what a notebook gets)")
    a = ap.parse_args(argv)
    if a.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    W, H = (int(x) for x in a.size.split("x"))
    views = ("side", "top") if a.view == "both" else (a.view,)
    rows = []
    for seed in parse_seeds(a.seeds):
        case = leafgen.make_case(seed, view=a.view, image_size=(W, H), px_per_cm=a.px_per_cm)
        try:
            fit, sec = fit_case(case, views=views, source=a.input)
        except Exception as e:  # a case wiltfit refuses is a failure, counted
            print(f"seed {seed}: error {type(e).__name__}: {e}", flush=True)
            rows.append(dict(seed=seed, converged=False, droop_err_deg=np.nan, tip_drop_err=np.nan, error=str(e)))
            continue
        r = dict(seed=seed, converged=bool(fit.converged), boundary_px=fit.boundary_px,
                 tolerance_px=min(q["tolerance_px"] for q in fit.quality), iou=fit.iou, seconds=sec,
                 scale=float(fit.pose["scale"]), pull_deg=float(fit.pose.get("pull_deg", 0.0)),
                 truth_droop_deg=case.truth["droop_angle_deg"], outline=case.truth["outline"], **errors(case, fit))
        rows.append(r)
        print(f"seed {seed:5d} {r['outline']:>12s} truth droop {r['truth_droop_deg']:6.1f}  droop err {r['droop_err_deg']:+6.2f} deg"
              f"  tip drop err {100 * r['tip_drop_err']:+5.1f} % L  conv {r['converged']!s:5}  outline {r['boundary_px']:5.1f}"
              f"/{r['tolerance_px']:4.1f} px  IoU {r['iou']:.3f}  {sec:4.1f} s", flush=True)
    report(rows, a.json)


if __name__ == "__main__":
    main()
