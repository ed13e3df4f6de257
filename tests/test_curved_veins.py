"""Curved midveins: a leaf whose base→tip chord leaves the blade gets a midvein along its
centreline, with joints placed so that no bone leaves the blade."""

import numpy as np
import pytest
import shapely

from wiltfit import WiltfitError
from wiltfit.outline import Outline, preset
from wiltfit.venation import VeinSpec, actinodromous, check_inside, joints_along, midvein_spec, pinnate, skeleton_from_veins


def banana(bend_deg=120.0, length=10.0, width=1.2, hook=False, n=80):
    """A strap-shaped blade bent along an arc of ``bend_deg`` (its chord leaves the blade),
    optionally ending in a thin hook (a dried drip tip) that turns 90 degrees the other way;
    the midvein runs along the centreline."""
    a = np.radians(bend_deg)
    R = length / a
    t = np.linspace(0.0, a, n)
    centre = np.column_stack([R * np.sin(t), R * (1 - np.cos(t))])
    heading = t
    if hook:
        r = 0.3
        turn = np.linspace(0.0, np.pi / 2, 15)[1:]
        c0 = centre[-1] + r * np.array([np.sin(a), -np.cos(a)])  # centre of the hook's circle
        hook_pts = c0 + r * np.column_stack([-np.sin(a - turn), np.cos(a - turn)])
        centre = np.vstack([centre, hook_pts])
        heading = np.concatenate([heading, a - turn])
    seg = np.linalg.norm(np.diff(centre, axis=0), axis=1)
    ell = np.concatenate([[0.0], np.cumsum(seg)])
    half = 0.5 * width * np.sin(np.pi * np.clip(ell / length, 0, 1)) ** 0.6
    if hook:
        half = np.maximum(half, 0.04 * np.clip((ell[-1] - ell) / (ell[-1] - length + 1e-9), 0, 1))
    nrm = np.column_stack([-np.sin(heading), np.cos(heading)])
    left = centre + nrm * half[:, None]
    right = centre - nrm * half[:, None]
    left[0] = right[0] = centre[0]
    left[-1] = right[-1] = centre[-1]
    return Outline.from_polylines(left, right, centre)


@pytest.mark.parametrize("hook", [False, True])
def test_a_curved_leaf_gets_a_midvein_along_its_centreline(hook):
    o = banana(hook=hook)
    assert not o.shapely().covers(shapely.LineString([o.base, o.tip]))  # the chord leaves it
    spec = midvein_spec(o, 20)
    assert spec.path is not None
    for make in (lambda: pinnate(o, secondaries_per_side=2), lambda: actinodromous(o, primaries=1, segments=20)):
        sk = make()
        check_inside(sk, o)  # no bone leaves the blade
        mid = sk.rest[sk.vein_joints(0), :2]
        assert len(mid) == 21
        assert np.allclose(mid[0], o.base) and np.allclose(mid[-1], o.tip)
        # every joint lies on (or next to) the centreline
        assert max(shapely.LineString(o.midvein).distance(shapely.points(mid))) < 0.02 * o.length


def test_a_straight_leaf_keeps_its_straight_midvein():
    o = preset("cucumber", length_cm=10.0)
    assert midvein_spec(o, 20).path is None
    sk = pinnate(o, midvein_segments=20)
    mid = sk.rest[sk.vein_joints(0)]
    assert np.allclose(mid[:, 1], 0.0) and np.allclose(np.diff(mid[:, 0]), o.length / 20)


def test_joints_along_a_hook_put_a_joint_at_the_bend():
    # an L-shaped strip: a straight run and a short hook at right angles
    path = np.array([[0.0, 0.0], [9.0, 0.0], [9.0, 1.0]])
    blade = shapely.LineString(path).buffer(0.05)
    even = joints_along(path, 5)  # without a blade: evenly spaced, cutting the corner
    assert not all(shapely.covers(blade, shapely.linestrings(np.stack([even[:-1], even[1:]], 1))))
    pts = joints_along(path, 5, blade)
    assert len(pts) == 6 and np.allclose(pts[0], path[0]) and np.allclose(pts[-1], path[-1])
    assert np.min(np.linalg.norm(pts - [9.0, 0.0], axis=1)) < 1e-9  # a joint at the corner
    assert all(shapely.covers(blade.buffer(1e-9), shapely.linestrings(np.stack([pts[:-1], pts[1:]], 1))))
    with pytest.raises(WiltfitError, match="segments"):
        joints_along(path, 0)


def test_a_vein_spec_may_follow_a_path():
    o = banana(bend_deg=60.0)
    spec = VeinSpec("midvein", tuple(o.base), tuple(o.tip), 12, path=tuple(map(tuple, o.midvein[1:-1])))
    sk = skeleton_from_veins([spec], o)
    assert sk.n_joints == 13
    with pytest.raises(WiltfitError, match="path"):
        skeleton_from_veins([VeinSpec("midvein", (0, 0), (1, 0), 3, path=((0.5,),))])
