"""Traits: tip drop, droop angle, projected area and its ratio, droop per vein."""

from types import SimpleNamespace

import numpy as np
import pytest

from wiltfit import WiltfitError
from wiltfit.traits import leaf_traits, projected_area
from wiltfit.venation import Skeleton

L, W = 10.0, 4.0


def _grid_model(nx=11, ny=5):
    """A rectangular stand-in leaf: grid mesh on [0, L] x [-W/2, W/2], midvein + one secondary."""
    import trimesh

    xs, ys = np.linspace(0, L, nx), np.linspace(-W / 2, W / 2, ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    verts = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    faces = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            faces += [[a, b, c], [a, c, d]]
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    mid = np.stack([np.linspace(0, L, 6), np.zeros(6), np.zeros(6)], 1)
    sec = np.array([[6.0, 1.0, 0.0], [8.0, 2.0, 0.0]])
    rest = np.concatenate([mid, sec])
    parent = np.array([-1, 0, 1, 2, 3, 4, 3, 6])
    vein = np.array([0, 0, 0, 0, 0, 0, 1, 1])
    skel = Skeleton(rest, parent, vein, ("midvein", "secondary_L1"))
    return SimpleNamespace(
        mesh=mesh, skeleton=skel, tip_joint=5, flat_area_cm2=L * W, rest=rest, parent=parent
    )


@pytest.fixture(scope="module")
def model():
    return _grid_model()


def _rot_y(deg):
    a = np.radians(deg)  # positive: +X turns toward -Z (tip goes down)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_flat_leaf_has_no_drop_and_full_area(model):
    tr = leaf_traits(np.asarray(model.mesh.vertices), model)
    assert tr.tip_drop_cm == pytest.approx(0.0, abs=1e-12)
    assert tr.droop_angle_deg == pytest.approx(0.0, abs=1e-9)
    assert tr.projected_area_cm2 == pytest.approx(L * W, rel=1e-9)
    assert tr.projected_area_ratio == pytest.approx(1.0, rel=1e-9)
    assert set(tr.vein_droop_deg) == {"midvein", "secondary_L1"}
    assert all(abs(v) < 1e-9 for v in tr.vein_droop_deg.values())


@pytest.mark.parametrize("theta", [15.0, 40.0, 75.0])
def test_rigidly_tilted_leaf_matches_trigonometry(model, theta):
    R = _rot_y(theta)
    verts = np.asarray(model.mesh.vertices) @ R.T + np.array([3.0, -2.0, 5.0])
    tr = leaf_traits(verts, model)
    assert tr.tip_drop_cm == pytest.approx(L * np.sin(np.radians(theta)), rel=1e-9)
    assert tr.droop_angle_deg == pytest.approx(theta, abs=1e-9)
    assert tr.projected_area_ratio == pytest.approx(np.cos(np.radians(theta)), rel=1e-6)
    assert tr.vein_droop_deg["midvein"] == pytest.approx(theta, abs=1e-9)
    # The secondary grows from midvein joint (6, 0, 0) to (8, 2, 0): its chord (2, 2, 0) tilted
    # about Y droops by atan(2 sin / hypot(2 cos, 2)).
    s, c = np.sin(np.radians(theta)), np.cos(np.radians(theta))
    expect = np.degrees(np.arctan2(2 * s, np.hypot(2 * c, 2.0)))
    assert tr.vein_droop_deg["secondary_L1"] == pytest.approx(expect, abs=1e-9)


def test_raised_tip_has_negative_drop(model):
    verts = np.asarray(model.mesh.vertices) @ _rot_y(-20.0).T
    tr = leaf_traits(verts, model)
    assert tr.tip_drop_cm < 0 and tr.droop_angle_deg == pytest.approx(-20.0, abs=1e-9)


def test_traits_do_not_change_under_rotation_about_vertical(model):
    verts = np.asarray(model.mesh.vertices) @ _rot_y(30.0).T
    a = leaf_traits(verts, model)
    b = leaf_traits(verts @ _rot_z(57.0).T, model)
    assert b.tip_drop_cm == pytest.approx(a.tip_drop_cm, rel=1e-9)
    assert b.droop_angle_deg == pytest.approx(a.droop_angle_deg, abs=1e-9)
    assert b.projected_area_cm2 == pytest.approx(a.projected_area_cm2, rel=1e-6)


def test_leaf_hanging_straight_down_projects_to_nothing(model):
    verts = np.asarray(model.mesh.vertices) @ _rot_y(90.0).T
    tr = leaf_traits(verts, model)
    assert tr.droop_angle_deg == pytest.approx(90.0, abs=1e-9)
    assert tr.projected_area_cm2 == pytest.approx(0.0, abs=1e-6)
    assert np.isfinite(tr.projected_area_ratio)


def test_folded_leaf_counts_overlapping_area_once(model):
    # Fold the outer half back over the inner half (mirror x about L/2, lift it a little):
    # the triangle areas sum to the full leaf but its shadow is only half.
    v = np.asarray(model.mesh.vertices).copy()
    outer = v[:, 0] > L / 2
    v[outer, 0] = L - v[outer, 0]
    v[outer, 2] = 0.1
    faces = np.asarray(model.mesh.faces)
    assert projected_area(v, faces) == pytest.approx(L * W / 2, rel=1e-6)


def test_given_joints_are_used_for_tip_and_veins(model):
    verts = np.asarray(model.mesh.vertices)
    joints = model.skeleton.rest.copy()
    joints[model.tip_joint, 2] = -3.0
    tr = leaf_traits(verts, model, joints=joints)
    assert tr.tip_drop_cm == pytest.approx(3.0)
    assert tr.droop_angle_deg == pytest.approx(np.degrees(np.arctan2(3.0, L)))


def test_as_dict_is_json_ready(model):
    import json

    d = leaf_traits(np.asarray(model.mesh.vertices) @ _rot_y(10).T, model).as_dict()
    back = json.loads(json.dumps(d))
    assert {"tip_drop_cm", "droop_angle_deg", "projected_area_cm2", "projected_area_ratio"} <= set(back)


@pytest.mark.parametrize(
    "bad, word",
    [
        (np.zeros(3), "ndim"),
        (np.zeros((4, 3)), "shape"),
        (np.zeros((55, 3), dtype=int), "dtype"),
        (np.full((55, 3), np.nan), "NaN"),
    ],
)
def test_bad_vertices_raise_naming_the_problem(model, bad, word):
    with pytest.raises(WiltfitError, match=word):
        leaf_traits(bad, model)


def test_bad_joints_raise(model):
    with pytest.raises(WiltfitError, match="joints"):
        leaf_traits(np.asarray(model.mesh.vertices), model, joints=np.zeros((3, 3)))


def test_a_wilted_leaf_model_agrees_with_and_without_joints():
    from wiltfit import LeafModel

    m = LeafModel.from_preset("cucumber", length_cm=10.0)
    flat = leaf_traits(np.asarray(m.mesh.vertices), m)
    assert flat.projected_area_ratio == pytest.approx(1.0, abs=1e-6)
    s = np.linalg.norm(m.rest[:, :2], axis=1) / m.length_cm
    t = 0.12 * s**1.5
    v = np.asarray(m.deform_vertices(t))
    P, _ = m.pose(t)
    a, b = leaf_traits(v, m), leaf_traits(v, m, joints=np.asarray(P))
    assert a.tip_drop_cm > 0.5 and 0 < a.projected_area_ratio < 1
    assert a.tip_drop_cm == pytest.approx(b.tip_drop_cm, abs=0.05)
    assert a.droop_angle_deg == pytest.approx(b.droop_angle_deg, abs=0.5)
    # Wilting more droops more, everywhere.
    c = leaf_traits(np.asarray(m.deform_vertices(2 * t)), m)
    assert c.tip_drop_cm > a.tip_drop_cm and c.projected_area_cm2 < a.projected_area_cm2
    assert all(c.vein_droop_deg[k] > a.vein_droop_deg[k] for k in a.vein_droop_deg)
