"""The fit on photos wiltfit did not make: real flat scans seen from above, and leaves drawn and
wilted by an independent generator (``tests/leafgen.py``: its own outlines, mesh, ribbon wilting
law, rasteriser, textures and stem; it shares no code with wiltfit).

What the fit is given is what a user has: the photo and the flat scan with their scales (px/cm);
the template is built from the scan with automatic base and tip and the photo's base pixel is
estimated. The photo is segmented by wiltfit (real scans) or given as leafgen's true mask (side
views, so that these tests measure the fit, not the segmentation).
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

#: (scan, turn in degrees, scale): not among the turns and scales looked at while tuning (20, 135
#: and 200 degrees at 1.2, 0.6 and 1.4). Every single-leaf real scan in tests/data/photos.
FLAT = [
    ("tree_leaf_scan_single_01.jpg", 90.0, 1.0),
    ("tree_leaf_scan_single_02.jpg", 270.0, 0.7),
    ("tree_leaf_scan_single_01.jpg", 235.0, 0.55),
    ("tree_leaf_scan_single_02.jpg", 45.0, 1.45),
    ("soybean_leaflet_blue_bg_pliman.jpg", 310.0, 1.3),
]
#: px/cm given for a scan whose scale is not known (the soybean leaflet): any consistent value.
ASSUMED_PX_PER_CM = 40.0


@pytest.fixture(scope="module")
def flat_fits():
    out = []
    for name, angle, scale in FLAT:
        src = wiltfit.load_image(PHOTOS / name)
        rgb, info = leafgen.render_real_scan_top_view(str(PHOTOS / name), angle_deg=angle, scale=scale, seed=7)
        assert info["scale"] == scale  # the scale asked for fits on the canvas
        src_ppc = info["src_px_per_cm"] or ASSUMED_PX_PER_CM
        tpl = wiltfit.LeafModel.from_scan(src, px_per_cm=src_ppc)
        fit = fit_photo(rgb, template=tpl, px_per_cm=src_ppc * scale, view="top")
        print(name, angle, scale, "droop", round(fit.traits.droop_angle_deg, 2), "tip drop / L",
              round(fit.traits.tip_drop_cm / tpl.length_cm, 4), "IoU", round(fit.iou, 4), "converged", fit.converged)
        out.append((tpl, fit))
    return out


def test_a_real_flat_leaf_seen_from_above_is_found_and_outlined(flat_fits):
    for tpl, fit in flat_fits:
        assert fit.converged
        assert fit.iou >= 0.97  # the target


def test_a_real_flat_leaf_seen_from_above_comes_back_flat(flat_fits):
    for tpl, fit in flat_fits:
        assert abs(fit.traits.droop_angle_deg) <= 1.0  # the targets
        assert abs(fit.traits.tip_drop_cm) <= 0.01 * tpl.length_cm
        assert np.all(fit.t >= 0)  # from above alone, eq. (1)'s range: no side vein folded up


def test_a_leaf_seen_from_above_keeps_a_wilt_its_outline_shows():
    """The flat comparison of a top view must not flatten a leaf whose silhouette is visibly
    shorter: the first leafgen case from seed 1100 on whose truth droops at least 40 degrees
    (chosen by its truth, before any fit), fitted from its true top-view mask."""
    case = next(c for c in (leafgen.make_case(s, view="top", image_size=(640, 480), px_per_cm=30.0)
                            for s in range(1100, 1200)) if c.truth["droop_angle_deg"] >= 40.0)
    tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    fit = fit_views([View.orthographic(case.masks["top"], px_per_cm=case.px_per_cm["top"], view="top")], tpl)
    print("truth droop", case.truth["droop_angle_deg"], "fitted", fit.traits.droop_angle_deg)
    assert fit.traits.droop_angle_deg >= 0.5 * case.truth["droop_angle_deg"]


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


def _side_errors(side_fits):
    droop, drop, conv = [], [], []
    for case, fit in side_fits:
        tr = case.truth
        assert fit.traits is not None
        assert np.isfinite(fit.traits.droop_angle_deg) and np.isfinite(fit.traits.tip_drop_cm)
        droop.append(abs(fit.traits.droop_angle_deg - tr["droop_angle_deg"]))
        drop.append(abs(fit.traits.tip_drop_cm - tr["tip_drop_cm"]) / tr["length_cm"])
        conv.append(fit.converged)
    print("droop error (deg):", np.round(droop, 2), "tip drop error / L:", np.round(drop, 3), "converged:", conv)
    return np.array(droop), np.array(drop), np.array(conv)


def test_independent_side_views_give_finite_traits_near_the_truth(side_fits):
    droop, drop, conv = _side_errors(side_fits)
    # regression guards fixed from the tuning seeds (median droop error 6.8 deg, 5 of 6 converged)
    assert np.median(droop) <= 10.0
    assert conv.sum() >= len(conv) // 2


@pytest.mark.xfail(reason="not yet met: measured droop errors 16.95, 0.61, 59.07, 0.13 deg; tip drop 30, 1.3, 97, 0.4 % "
                   "of L; the 16.95 and 59.07 deg fits say they converged", strict=False)
def test_independent_side_views_meet_the_targets(side_fits):
    _assert_side_targets(side_fits)


def _assert_side_targets(fits):
    """Issue 11's side-view targets."""
    droop, drop, conv = _side_errors(fits)
    assert np.median(droop) <= 2.0 and np.percentile(droop, 90) <= 5.0
    assert np.median(drop) <= 0.02
    assert conv.mean() >= 0.95
    assert not np.any((droop > 5.0) & conv)  # every fit off by more than 5 deg is flagged


#: leafgen seeds never used while tuning, fitted the way a user fits a photo: wiltfit segments it,
#: finds the stem and the base, and builds the template from the scan. Fixed before first run,
#: as the conditions (the benchmark's: 960 x 720 px at 40 px/cm) and the targets (issue 11's).
HELD_OUT_PHOTOS = list(range(1300, 1308))


@pytest.fixture(scope="module")
def photo_fits():
    out = []
    for seed in HELD_OUT_PHOTOS:
        case = leafgen.make_case(seed, view="side")
        tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
        out.append((case, fit_photo(case.photos["side"], template=tpl, px_per_cm=case.px_per_cm["side"], view="side")))
    return out


# regression guards from the tuning seeds 0-39 of benchmarks/fit_independent.py, where the
# median droop error is 1.1 deg and 35-38 of 40 converge
def test_independent_side_photos_give_finite_traits_near_the_truth(photo_fits):
    droop, drop, conv = _side_errors(photo_fits)
    assert np.median(droop) <= 3.0


def test_most_independent_side_photos_converge(photo_fits):
    droop, drop, conv = _side_errors(photo_fits)
    assert conv.mean() >= 0.75


@pytest.mark.xfail(reason="not yet met: droop errors 15.35, 3.27, 1.16, 0.43, 0.24, 0.41, 0.16, 0.41 deg, tip drop "
                   "errors 0.5-24 % of L (median 2.2 %), 7 of 8 converge, and seed 1300 (15.35 deg) says it converged",
                   strict=False)
def test_independent_side_photos_meet_the_targets(photo_fits):
    _assert_side_targets(photo_fits)


def test_a_stem_at_one_end_of_a_thin_leaf_marks_its_base():
    """A thin lanceolate leaf seen edge-on looks alike from either end; its stem meets it at
    the base. Fitted from the stem, its outline misses the photo's by more than the tolerance,
    and a fit from every base finds the leaf read from its other end, within tolerance but
    with its tip where the stem is (54 deg off). That reading is refused: the stem's stays,
    flagged as not converged. Leafgen seed 2125, a tuning seed of
    ``benchmarks/fit_independent.py``: the case the rule was made from, kept as its guard."""
    from dataclasses import replace

    from wiltfit.fit._fit import _stem_at_tip
    from wiltfit.fit import photo_view

    case = leafgen.make_case(2125, view="side")
    tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    v = photo_view(case.photos["side"], px_per_cm=case.px_per_cm["side"], view="side")
    assert v.base_from_stem  # the stem's contact is the base hint
    fit = fit_views([v], tpl)
    L_px = case.truth["length_cm"] * case.px_per_cm["side"]
    base = np.asarray(fit.pose["base_px"][0])
    assert np.linalg.norm(base - case.base_px["side"]) <= 0.1 * L_px  # not at the tip
    assert abs(fit.traits.droop_angle_deg - case.truth["droop_angle_deg"]) <= 5.0
    if not fit.converged:
        assert "tip where the stem meets the leaf" in fit.message
    # the check itself: a stem at the fitted leaf's base is not at its tip; at its tip, it is
    assert not _stem_at_tip(fit, [v])
    tip = int(tpl.skeleton.vein_joints(0)[-1])
    j = np.asarray(fit.joints)
    s = case.px_per_cm["side"]
    tip_px = base + s * np.array([j[tip, 0] - j[0, 0], -(j[tip, 2] - j[0, 2])])
    at_tip = View.orthographic(v.mask, px_per_cm=s, view="side", base=tip_px)
    assert _stem_at_tip(fit, [replace(at_tip, base_from_stem=True)])
    assert not _stem_at_tip(fit, [at_tip])  # a base the user gave is no stem
