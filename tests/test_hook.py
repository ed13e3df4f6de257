"""A leaf whose tip curls past vertical, back under toward the stem: eq. (1)'s joints, each
turning toward straight down, hang at most vertical and cannot reach it. Such a fit (steep, and
not within tolerance) is fitted again with the joints turning toward a direction past vertical
(``wiltfit.fit._objective.pull_in_leaf``), and the better match is the answer."""

import math

import numpy as np
import pytest

import leafgen
import wiltfit
from wiltfit.camera import gravity_in_leaf, leaf_rotation
from wiltfit.fit._objective import pull_in_leaf


@pytest.mark.parametrize("az,inc,roll", [(0.0, 0.0, 0.0), (35.0, -20.0, 10.0), (-120.0, 40.0, -5.0)])
def test_the_pull_is_world_down_at_no_tilt_and_tilts_back_toward_the_base(az, inc, roll):
    R = np.asarray(leaf_rotation(az, inc, roll))
    np.testing.assert_array_equal(np.asarray(pull_in_leaf(R, 0.0)), np.asarray(gravity_in_leaf(R)))
    tilt = math.radians(40.0)
    d = R @ np.asarray(pull_in_leaf(R, tilt))  # in the world
    assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-12)
    assert math.degrees(math.acos(-d[2])) == pytest.approx(40.0, abs=1e-9)
    heading = R[:2, 0] / np.linalg.norm(R[:2, 0])
    np.testing.assert_allclose(d[:2], -math.sin(tilt) * heading, atol=1e-12)  # toward the base


#: A uniform bend of 150 degrees from a level base: the tip turns 60 degrees past vertical.
HOOK = dict(profile="uniform", bend_deg=150.0, exponent=1.0, twist_deg=0.0, fold_left_deg=3.0, fold_right_deg=3.0,
            curl_left_per_cm=0.0, curl_right_per_cm=0.0, yaw_deg=8.0, pitch_deg=0.0, roll_deg=0.0)


@pytest.fixture(scope="module")
def hook():
    case = leafgen.make_case(5, view="side", image_size=(640, 480), px_per_cm=30.0, outline="elliptic", wilt=HOOK)
    tpl = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    return case, tpl


def test_a_leaf_curled_past_vertical_is_fitted_with_a_pull_past_vertical(hook):
    from wiltfit.fit import View
    from wiltfit.fit._fit import _Case, _fit_pulled

    case, tpl = hook
    truth = case.truth["droop_angle_deg"]
    view = View.orthographic(case.masks["side"], px_per_cm=case.px_per_cm["side"], view="side")
    fit = wiltfit.fit.fit_views([view], tpl)
    # by eq. (1) alone the chain hangs at most vertical: not within tolerance, and short
    eq1 = _fit_pulled(_Case([view], tpl), "levenberg-marquardt", 60)
    print("truth", truth, "fit", fit.traits.droop_angle_deg, fit.converged, fit.pose["pull_deg"],
          "eq1", eq1.traits.droop_angle_deg, eq1.converged, eq1.quality)
    assert not eq1.converged
    assert fit.pose["pull_deg"] > 0 and eq1.pose["pull_deg"] == 0
    assert fit.boundary_px < eq1.boundary_px
    assert abs(fit.traits.droop_angle_deg - truth) <= 5.0


def test_a_cloud_of_a_leaf_curled_past_vertical_is_fitted_with_a_pull_past_vertical(hook):
    """The point-cloud fit does the same: its eq. (1) fit, which cannot follow the tip, is
    fitted again pulled past vertical, and that fit is kept, closer to the points."""
    import wiltfit.fit._points as P

    case, tpl = hook
    truth = case.truth["droop_angle_deg"]
    pts = leafgen.sample_points(case, 20000)
    fit = wiltfit.fit_points(pts, tpl)
    core = pts[P._inliers(pts)]
    stems = P.stem_junctions(core, float(tpl.length_cm))
    eq1, _ = P._fit_once(pts, core, P._base_candidates(core, None, float(tpl.length_cm), stems), stems, tpl, None, None,
                         "levenberg-marquardt", P.STAGE_STEPS, P.FIT_POINTS, 0.0)
    print("truth", truth, "fit", fit.traits.droop_angle_deg, fit.converged, fit.pose["pull_deg"], fit.quality,
          "eq1", eq1.traits.droop_angle_deg, eq1.converged, eq1.quality)
    assert not eq1.converged and eq1.pose["pull_deg"] == 0
    assert fit.pose["pull_deg"] == pytest.approx(P.PULL_DEG)
    assert fit.quality[0]["median_cm"] < eq1.quality[0]["median_cm"]
    assert abs(fit.traits.droop_angle_deg - truth) <= 5.0
