"""Outlines: presets and the parametric generator give valid leaf-frame outlines; user polylines
are moved into the leaf frame; bad outlines and bad parameters are rejected by name."""

import numpy as np
import pytest
import shapely

from wiltfit import Outline, WiltfitError
from wiltfit.outline import parametric, preset


def random_lobed(rng, length=10.0):
    return parametric(
        length,
        rng.uniform(0.5, 1.2) * length,
        points_per_side=int(rng.integers(30, 70)),
        center=rng.uniform(0.15, 0.45),
        lobes_per_side=int(rng.integers(0, 4)),
        lobe_depth=rng.uniform(0.0, 0.7),
        lobe_sharpness=rng.uniform(0.5, 3.0),
        lobe_spread_deg=rng.uniform(90, 150),
        basal_sinus=rng.uniform(0.3, 1.0),
        tip_pointedness=rng.uniform(0, 0.5),
        asymmetry=rng.uniform(-0.2, 0.2),
    )


@pytest.mark.parametrize("name", ["cucumber", "watermelon"])
def test_presets_are_in_the_leaf_frame(name):
    o = preset(name, length_cm=15.0)
    np.testing.assert_allclose(o.base, [0, 0], atol=1e-12)
    np.testing.assert_allclose(o.tip, [15.0, 0], atol=1e-12)
    assert o.length == pytest.approx(15.0)
    assert shapely.LinearRing(o.polygon()).is_simple
    # left on +Y, right on -Y
    assert o.left[1:-1, 1].mean() > 0 > o.right[1:-1, 1].mean()
    assert o.validate() is o


def test_parametric_width_and_feature_point_counts():
    o = parametric(10.0, 7.0, points_per_side=31, midvein_points=9)
    assert o.left.shape == (31, 2) and o.right.shape == (31, 2) and o.midvein.shape == (9, 2)
    width = o.polygon()[:, 1].max() - o.polygon()[:, 1].min()
    assert width == pytest.approx(7.0, rel=1e-9)


def test_watermelon_is_more_deeply_lobed_than_cucumber():
    # solidity: blade area over its convex hull area
    def solidity(o):
        p = o.shapely()
        return p.area / p.convex_hull.area

    assert solidity(preset("watermelon")) < solidity(preset("cucumber")) - 0.1


def test_random_lobed_outlines_are_simple(rng):
    for _ in range(20):
        o = random_lobed(rng)
        assert shapely.LinearRing(o.polygon()).is_simple
        assert o.area > 0


def test_from_polylines_moves_curves_into_the_leaf_frame(rng):
    o = preset("cucumber", length_cm=8.0)
    a = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    shift = rng.normal(size=2) * 5
    # swap the sides too: from_polylines must put the +Y curve on the left
    moved = Outline.from_polylines(o.right @ rot.T + shift, o.left @ rot.T + shift)
    np.testing.assert_allclose(moved.base, [0, 0], atol=1e-9)
    np.testing.assert_allclose(moved.tip, [8.0, 0], atol=1e-9)
    assert moved.area == pytest.approx(o.area, rel=1e-9)
    assert moved.left[1:-1, 1].mean() > 0


def test_self_intersecting_outline_is_rejected():
    left = np.array([[0, 0], [2, 1], [4, -1.5], [6, 0.0]])
    right = np.array([[0, 0], [3, -1], [6, 0.0]])
    with pytest.raises(WiltfitError, match="self-intersecting"):
        Outline.from_polylines(left, right)


def test_degenerate_outline_is_rejected():
    line = np.array([[0, 0], [3, 0], [6, 0.0]])
    with pytest.raises(WiltfitError, match="degenerate"):
        Outline.from_polylines(line, line.copy())
    with pytest.raises(WiltfitError, match="degenerate"):
        Outline.from_polylines(np.array([[1, 1], [1, 1.0]]), np.array([[1, 1], [1, 1.0]]))


def test_baseless_outline_is_rejected():
    left = np.array([[0, 0.5], [3, 2], [6, 0.0]])
    right = np.array([[0, -0.5], [3, -2], [6, 0.0]])
    with pytest.raises(WiltfitError, match="no base"):
        Outline.from_polylines(left, right)
    with pytest.raises(WiltfitError, match="no tip"):
        Outline.from_polylines(np.array([[0, 0], [3, 2], [6, 1.0]]), np.array([[0, 0], [3, -2], [6, -1.0]]))


def test_midvein_leaving_the_blade_is_rejected():
    left = np.array([[0, 0], [3, 1], [6, 0.0]])
    right = np.array([[0, 0], [3, -1], [6, 0.0]])
    with pytest.raises(WiltfitError, match="midvein"):
        Outline.from_polylines(left, right, np.array([[0, 0], [3, 2.5], [6, 0.0]]))


@pytest.mark.parametrize(
    "value, match",
    [
        (np.zeros((3, 2, 1)), "ndim"),
        (np.zeros((3, 3)), "shape"),
        (np.array([["a", "b"], ["c", "d"]]), "dtype"),
    ],
)
def test_from_polylines_checks_ndim_shape_dtype(value, match):
    right = np.array([[0, 0], [3, -1], [6, 0.0]])
    with pytest.raises(WiltfitError, match=f"left.*{match}"):
        Outline.from_polylines(value, right)


@pytest.mark.parametrize(
    "kw",
    [
        dict(length_cm=-1.0),
        dict(length_cm=float("nan")),
        dict(width_cm=0.0),
        dict(points_per_side=2),
        dict(points_per_side=10.5),
        dict(midvein_points=1),
        dict(center=0.0),
        dict(lobes_per_side=-1),
        dict(lobe_depth=1.5),
        dict(lobe_sharpness=0.0),
        dict(lobe_spread_deg=190.0),
        dict(basal_sinus=0.0),
        dict(tip_pointedness=2.0),
        dict(asymmetry=0.9),
    ],
)
def test_parametric_rejects_bad_parameters_by_name(kw):
    (name,) = kw
    with pytest.raises(WiltfitError, match=name):
        parametric(**kw)


def test_unknown_preset_is_rejected():
    with pytest.raises(WiltfitError, match="preset name"):
        preset("oak")
