"""Accuracy of the fit on eq. (1) cases: ``wiltfit.synth``'s photos, wilted by the very model
the fit uses, but fitted the way a user fits a photo.

wiltfit gets only the photo (segmented by wiltfit, stem and all), its px/cm, and the flat scan
with its px/cm: the template is rebuilt from the rendered scan (``LeafModel.from_scan``,
automatic base and tip), and the base pixel in the photo is estimated. The errors are against
``wiltfit.synth``'s truth. Seeds 0-9 were used while the fit was developed; 100-105 are the
test suite's held-out seeds (``tests/test_fit.py``, on the noise-free mask).

    python benchmarks/fit_synth.py --seeds 200-239                 # held out
    python benchmarks/fit_synth.py --seeds 200-239 --preset watermelon

Prints one line per case and the same distribution as ``fit_independent.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from fit_independent import parse_seeds, report  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="200-239")
    ap.add_argument("--preset", default="cucumber", choices=("cucumber", "watermelon"))
    ap.add_argument("--size", default="960x720", help="photo size WxH")
    ap.add_argument("--px-per-cm", type=float, default=40.0)
    ap.add_argument("--scan-px-per-cm", type=float, default=30.0)
    ap.add_argument("--json", help="write the rows and the summary here")
    ap.add_argument("--x64", action="store_true",
                    help="fit in float64, as `wiltfit fit` does (default: JAX's float32, what a notebook gets)")
    a = ap.parse_args(argv)
    if a.x64:
        import jax

        jax.config.update("jax_enable_x64", True)

    import wiltfit
    from wiltfit import synth

    W, H = (int(x) for x in a.size.split("x"))
    rows = []
    for seed in parse_seeds(a.seeds):
        case = synth.make_case(seed, preset=a.preset, view="side", image_size=(W, H), px_per_cm=a.px_per_cm,
                               scan_px_per_cm=a.scan_px_per_cm)
        tr, L = case.truth["traits"], case.truth["length_cm"]
        try:
            tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
            t0 = time.perf_counter()
            fit = wiltfit.fit_photo(case.photo, template=tpl, px_per_cm=case.px_per_cm, view="side")
            sec = time.perf_counter() - t0
        except wiltfit.WiltfitError as e:  # a case wiltfit refuses is a failure, counted
            print(f"seed {seed}: error {e}", flush=True)
            rows.append(dict(seed=seed, converged=False, droop_err_deg=np.nan, tip_drop_err=np.nan, error=str(e)))
            continue
        r = dict(seed=seed, converged=bool(fit.converged), message=fit.message, iou=fit.iou, seconds=sec,
                 boundary_px=fit.boundary_px, tolerance_px=min(q["tolerance_px"] for q in fit.quality),
                 scale=float(fit.pose["scale"]), pull_deg=float(fit.pose.get("pull_deg", 0.0)),
                 truth_droop_deg=tr["droop_angle_deg"],
                 droop_err_deg=fit.traits.droop_angle_deg - tr["droop_angle_deg"],
                 tip_drop_err=(fit.traits.tip_drop_cm - tr["tip_drop_cm"]) / L)
        rows.append(r)
        print(f"seed {seed:5d} truth droop {r['truth_droop_deg']:6.1f}  droop err {r['droop_err_deg']:+6.2f} deg  "
              f"tip drop err {100 * r['tip_drop_err']:+5.1f} % L  conv {r['converged']!s:5}  outline {r['boundary_px']:5.1f}"
              f"/{r['tolerance_px']:4.1f} px  IoU {r['iou']:.3f}  {sec:4.1f} s",
              flush=True)
    report(rows, a.json)


if __name__ == "__main__":
    main()
