"""Venation skeletons: vein specs give evenly segmented veins attached to their parent vein;
generators give pinnate and actinodromous trees inside the outline; bad input is named."""

import numpy as np
import pytest

from wiltfit import WiltfitError
from wiltfit.outline import preset
from wiltfit.venation import VeinSpec, actinodromous, check_inside, pinnate, skeleton_from_veins


@pytest.fixture(scope="module")
def cucumber():
    return preset("cucumber", length_cm=12.0)


def test_vein_specs_give_even_segments_attached_to_the_nearest_parent_joint():
    specs = [
        VeinSpec("midvein", (0, 0), (10, 0), 5),
        VeinSpec("side", (4.3, 0.2), (6, 3), 3, parent="midvein"),
    ]
    sk = skeleton_from_veins(specs)
    assert sk.n_joints == 1 + 5 + 3
    assert sk.vein_names == ("midvein", "side")
    side = sk.vein_joints(1)
    assert sk.rest[side[0], 0] == pytest.approx(4.0)  # midvein joint nearest (4.3, 0.2)
    seg = np.linalg.norm(np.diff(sk.rest[side], axis=0), axis=1)
    np.testing.assert_allclose(seg, seg[0], rtol=1e-12)
    np.testing.assert_allclose(sk.rest[side[-1], :2], [6, 3])
    mid = np.linalg.norm(np.diff(sk.rest[sk.vein_joints(0)], axis=0), axis=1)
    np.testing.assert_allclose(mid, 2.0)
    assert np.all(sk.rest[:, 2] == 0)


def test_pinnate_tree_shape(cucumber):
    sk = pinnate(cucumber, midvein_segments=12, secondaries_per_side=3, secondary_segments=4)
    assert sk.n_joints == 1 + 12 + 2 * 3 * 4
    assert len(sk.vein_names) == 1 + 6
    assert sk.parent[0] == -1 and np.all(sk.parent[1:] < np.arange(1, sk.n_joints))
    mid = set(sk.vein_joints(0).tolist())
    for k in range(1, 7):
        j = sk.vein_joints(k)
        assert j[0] in mid  # each secondary grows from a midvein joint
        assert len(j) == 5
    # secondaries come in pairs on the two sides
    ends = np.array([sk.rest[sk.vein_joints(k)[-1], 1] for k in range(1, 7)])
    assert (ends > 0).sum() == 3 and (ends < 0).sum() == 3
    np.testing.assert_allclose(sk.rest[sk.vein_joints(0)[-1], :2], cucumber.tip)


def test_actinodromous_primaries_radiate_from_the_base(cucumber):
    sk = actinodromous(cucumber, primaries=5, segments=6)
    assert len(sk.vein_names) == 5
    for k in range(5):
        assert sk.vein_joints(k)[0] == 0
    angles = [np.degrees(np.arctan2(*sk.rest[sk.vein_joints(k)[-1], 1::-1])) for k in range(5)]
    assert len(set(np.round(angles, 3))) == 5


def test_generated_veins_stay_inside_the_outline():
    for name in ("cucumber", "watermelon"):
        o = preset(name)
        check_inside(pinnate(o, secondaries_per_side=3), o)
        check_inside(actinodromous(o), o)


def test_a_vein_that_leaves_the_outline_is_an_error(cucumber):
    specs = [
        VeinSpec("midvein", (0, 0), (12, 0), 6),
        VeinSpec("stray", (4, 0), (4, 20), 3, parent="midvein"),
    ]
    with pytest.raises(WiltfitError, match="'stray' leaves the outline"):
        skeleton_from_veins(specs, cucumber)


@pytest.mark.parametrize(
    "specs, match",
    [
        ([], "veins"),
        ([VeinSpec("m", (0, 0), (1, 0), 0)], r"veins\[0\].segments"),
        ([VeinSpec("m", (0, 0), (0, 0), 2)], "zero length"),
        ([VeinSpec("m", (0, 0, 0), (1, 0), 2)], r"veins\[0\].start"),
        ([VeinSpec("m", (0, 0), (1, 0), 2, parent="x")], r"veins\[0\].parent"),
        ([VeinSpec("m", (0, 0), (1, 0), 2), VeinSpec("s", (0, 0), (1, 1), 2, parent="q")], r"veins\[1\].parent"),
        ([VeinSpec("m", (0, 0), (1, 0), 2), VeinSpec("m", (0, 0), (1, 1), 2, parent="m")], r"veins\[1\].name"),
    ],
)
def test_skeleton_from_veins_rejects_bad_specs_by_name(specs, match):
    with pytest.raises(WiltfitError, match=match):
        skeleton_from_veins(specs)


@pytest.mark.parametrize(
    "kw",
    [
        dict(midvein_segments=0),
        dict(secondaries_per_side=-1),
        dict(secondary_segments=0),
        dict(angle_deg=0.0),
        dict(reach=1.0),
        dict(first=1.5),
        dict(ends=np.zeros((3, 2))),
    ],
)
def test_pinnate_rejects_bad_parameters_by_name(cucumber, kw):
    (name,) = kw
    with pytest.raises(WiltfitError, match=name):
        pinnate(cucumber, **kw)


@pytest.mark.parametrize(
    "kw",
    [dict(primaries=0), dict(segments=0), dict(spread_deg=180.0), dict(reach=0.0), dict(ends=np.zeros((2, 2)))],
)
def test_actinodromous_rejects_bad_parameters_by_name(cucumber, kw):
    (name,) = kw
    with pytest.raises(WiltfitError, match=name):
        actinodromous(cucumber, **kw)


def test_generators_need_an_outline():
    with pytest.raises(WiltfitError, match="outline"):
        pinnate(np.zeros((3, 2)))
