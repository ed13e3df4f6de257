"""Wilting schedules (§7): tips before the base, lower leaves before upper ones, a speed."""

import numpy as np
import pytest

from wiltfit import WiltfitError
from wiltfit.plant import strip_leaf
from wiltfit.schedule import plant_schedule, relative_position, wilting_schedule
from wiltfit.venation import Skeleton


def leaf_skeleton():
    mid = np.column_stack([np.linspace(0, 10, 11), np.zeros(11), np.zeros(11)])
    sec = mid[3] + np.outer(np.arange(1, 4), [0.6, 0.8, 0.0])
    parent = np.concatenate([np.arange(-1, 10), [3, 11, 12]])
    return Skeleton(np.concatenate([mid, sec]), parent, np.array([0] * 11 + [1] * 3),
                    ("midvein", "secondary"))


SK = leaf_skeleton()
TIP, BASE_JOINT = 10, 1  # midvein tip joint; the first joint that moves (its bone leaves the base)


def first_moving_frame(T):
    moving = T > 1e-12
    return np.where(moving.any(0), moving.argmax(0), T.shape[0])


def test_the_tip_starts_moving_before_the_base():
    T = wilting_schedule(SK.rest, SK.parent, 40)
    start = first_moving_frame(T)
    assert start[TIP] < start[BASE_JOINT]
    assert start[13] < start[11]  # the secondary vein's tip before its first joint too
    # joint by joint along the midvein: never later than its parent
    assert np.all(np.diff(start[1:11]) <= 0)


def test_every_tip_is_at_one_and_the_root_at_zero():
    r = relative_position(SK.rest, SK.parent)
    assert r[0] == 0.0
    np.testing.assert_allclose(r[[10, 13]], 1.0)
    assert np.all((r >= 0) & (r <= 1))


def test_t_never_decreases_starts_at_rest_and_reaches_t_final():
    T = wilting_schedule(SK.rest, SK.parent, 25, t_final=0.7)
    assert T.shape == (25, SK.n_joints)
    assert np.all(np.diff(T, axis=0) >= -1e-15)
    np.testing.assert_allclose(T[0], 0.0)
    np.testing.assert_allclose(T[-1, 1:], 0.7, atol=1e-12)
    assert np.all((T >= 0) & (T <= 0.7 + 1e-12))


def test_a_faster_speed_gets_there_sooner():
    slow = wilting_schedule(SK.rest, SK.parent, 50, speed=1.0)
    fast = wilting_schedule(SK.rest, SK.parent, 50, speed=2.0)
    assert np.all(fast >= slow - 1e-12)
    assert (fast > slow + 1e-3).any()
    done = lambda T: int(np.argmax(np.all(T[:, 1:] >= T[-1, 1:].max() - 1e-12, axis=1)))  # noqa: E731
    assert done(fast) < done(slow)


def test_a_lower_leaf_starts_before_an_upper_one():
    upper = strip_leaf(8.0, 2.0, n_joints=6, nx=4, ny=1, position=(0, 0, 20.0))
    lower = strip_leaf(8.0, 2.0, n_joints=6, nx=4, ny=1, position=(0, 0, 5.0), azimuth_deg=180.0)
    T = plant_schedule([upper, lower], 60, leaf_lag=0.2)  # listed upper first on purpose
    start = first_moving_frame(T)
    up, lo = start[:6], start[6:]
    assert lo[1:].min() < up[1:].min()
    assert lo[5] < up[5] and lo[1] < up[1]
    # equal heights start together
    same = plant_schedule([upper, upper], 30)
    np.testing.assert_array_equal(same[:, :6], same[:, 6:])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_frames=1), "n_frames"),
        (dict(n_frames=10, speed=0.0), "speed"),
        (dict(n_frames=10, t_final=1.5), "t_final"),
        (dict(n_frames=10, spread=1.0), "spread"),
    ],
)
def test_bad_input_raises_a_named_error(kwargs, match):
    with pytest.raises(WiltfitError, match=match):
        wilting_schedule(SK.rest, SK.parent, **kwargs)


def test_a_plant_whose_last_leaf_would_start_too_late_is_refused():
    leaves = [strip_leaf(5.0, 1.0, n_joints=3, nx=2, ny=1, position=(0, 0, float(h))) for h in range(4)]
    with pytest.raises(WiltfitError, match="leaf_lag"):
        plant_schedule(leaves, 10, leaf_lag=0.3, spread=0.4)
    with pytest.raises(WiltfitError, match="heights must have shape"):
        plant_schedule(leaves, 10, heights=[1.0, 2.0])
