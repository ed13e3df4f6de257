"""The fit on photos wiltfit did not make: real flat scans seen from above, and leaves drawn and
wilted by an independent generator (``tests/leafgen.py``: its own outlines, mesh, ribbon wilting
law, rasteriser, textures and stem; it shares no code with wiltfit).

Nothing from the truth reaches the solver: the template is built from the scan with automatic base
and tip, the photo's base pixel is estimated, the photo is segmented by wiltfit (real scans) or
given as leafgen's mask (side views, so that these tests measure the fit, not the segmentation).
The seeds and turns here were fixed before they were first run; the thresholds were fixed then
too, from the tuning cases in ``benchmarks/fit_independent.py`` (seeds 0-19). The full sweeps, with
the whole distributions, are in ``benchmarks/``.
"""

import numpy as np
import pytest

import leafgen
import wiltfit
from wiltfit.fit import View, fit_photo, fit_views

from conftest import PHOTOS

#: (scan, turn in degrees, scale): not among the turns and scales looked at while tuning.
FLAT = [("tree_leaf_scan_single_01.jpg", 90.0, 1.0), ("tree_leaf_scan_single_02.jpg", 270.0, 0.7)]


@pytest.mark.parametrize("name,angle,scale", FLAT)
def test_a_real_flat_leaf_seen_from_above_comes_back_flat(name, angle, scale):
    src = wiltfit.load_image(PHOTOS / name)
    rgb, info = leafgen.render_real_scan_top_view(str(PHOTOS / name), angle_deg=angle, scale=scale, seed=7)
    tpl = wiltfit.LeafModel.from_scan(src, px_per_cm=info["src_px_per_cm"])
    fit = fit_photo(rgb, template=tpl, px_per_cm=info["px_per_cm"], view="top")
    L = tpl.length_cm
    print(name, angle, scale, "droop", round(fit.traits.droop_angle_deg, 2), "tip drop / L",
          round(fit.traits.tip_drop_cm / L, 4), "IoU", round(fit.iou, 4), "converged", fit.converged)
    assert fit.converged
    assert fit.iou >= 0.97  # the target
    # regression guards (the targets are 1 deg and 1 % of the length; not yet met)
    assert abs(fit.traits.droop_angle_deg) <= 5.0
    assert abs(fit.traits.tip_drop_cm) <= 0.08 * L


#: leafgen seeds never used while tuning (the benchmark's tuning seeds are 0-19).
HELD_OUT = [1000, 1001, 1002, 1003]


@pytest.fixture(scope="module")
def side_fits():
    out = []
    for seed in HELD_OUT:
        case = leafgen.make_case(seed, view="side", image_size=(640, 480), px_per_cm=30.0)
        tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
        view = View.orthographic(case.masks["side"], px_per_cm=case.px_per_cm["side"], view="side")
        out.append((case, fit_views([view], tpl)))
    return out


def test_independent_side_views_give_finite_traits_near_the_truth(side_fits):
    droop, drop, conv = [], [], []
    for case, fit in side_fits:
        tr = case.truth
        assert fit.traits is not None
        assert np.isfinite(fit.traits.droop_angle_deg) and np.isfinite(fit.traits.tip_drop_cm)
        droop.append(abs(fit.traits.droop_angle_deg - tr["droop_angle_deg"]))
        drop.append(abs(fit.traits.tip_drop_cm - tr["tip_drop_cm"]) / tr["length_cm"])
        conv.append(fit.converged)
    print("droop error (deg):", np.round(droop, 2), "tip drop error / L:", np.round(drop, 3), "converged:", conv)
    # regression guards from the tuning seeds (median droop error 6.8 deg, 5 of 6 converged);
    # the targets (median 2 deg, 90th percentile 5 deg, 95 % converged) are not yet met
    assert np.median(droop) <= 10.0
    assert np.median(drop) <= 0.12
    assert sum(conv) >= len(conv) // 2
