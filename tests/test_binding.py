"""Binding: nearest-joint banding (one joint, weight 1) and smooth weights (rows sum to 1, a
few joints), both measured inside the leaf so no vertex is bound across a sinus."""

import numpy as np
import pytest

from wiltfit import Outline, WiltfitError
from wiltfit.binding import Binding, bind, geodesic_distances
from wiltfit.mesh import triangulate
from wiltfit.model import LeafModel
from wiltfit.venation import VeinSpec, skeleton_from_veins


@pytest.fixture(scope="module")
def slit_leaf():
    """A leaf with a second lobe on +Y cut off from the main blade by a deep, narrow sinus
    (0.3 cm wide, from x = 0.5 to x = 8); a vein runs down each lobe."""
    left = np.array(
        [[0, 0], [-1, 0.5], [-1, 3], [8, 3], [8, 1.9], [0.5, 1.9], [0.5, 1.6], [10, 1.6], [10, 0.0]]
    )
    right = np.array([[0, 0], [0, -1.6], [10, -1.6], [10, 0.0]])
    o = Outline.from_polylines(left, right, to_leaf_frame=False)
    sk = skeleton_from_veins(
        [
            VeinSpec("midvein", (0, 0), (10, 0), 10),
            VeinSpec("lobe_stem", (0, 0), (-0.5, 2.3), 2, parent="midvein"),
            VeinSpec("lobe", (-0.5, 2.3), (7.5, 2.3), 8, parent="lobe_stem"),
        ],
        o,
    )
    return o, sk, triangulate(o, sk, spacing_cm=0.35)


@pytest.mark.parametrize("mode", ["nearest", "smooth"])
def test_no_vertex_is_bound_across_a_sinus(slit_leaf, mode):
    o, sk, mesh = slit_leaf
    b = bind(mesh, mode)
    v = mesh.vertices
    # main-blade vertices along the sinus, and the lobe's joints beyond the sinus' closed end
    main = (v[:, 1] <= 1.6 + 1e-9) & (v[:, 0] >= 2.5) & (v[:, 0] <= 7.0)
    lobe_joints = np.nonzero((sk.vein == 2) & (sk.rest[:, 0] >= 1.5))[0]
    # the test bites: by straight-line distance many main-blade vertices are nearest the lobe
    d = np.linalg.norm(v[:, None, :] - sk.rest[None, :, :2], axis=2)
    assert np.isin(d[main].argmin(axis=1), lobe_joints).sum() >= 5
    bound_to_lobe = np.isin(b.joints[main], lobe_joints) & (b.weights[main] > 0)
    assert not bound_to_lobe.any()


def test_nearest_binding_is_one_joint_with_weight_one():
    m = LeafModel.from_preset("watermelon")
    b = m.binding
    assert b.mode == "nearest" and b.joints.shape == (len(m.vertices), 1)
    np.testing.assert_array_equal(b.weights, 1.0)
    # a joint's own vertex is bound to that joint
    jv = m.leaf_mesh.joint_vertex
    np.testing.assert_array_equal(b.joints[jv, 0], np.arange(m.n_joints))


def test_geodesic_distance_is_at_least_the_straight_distance(slit_leaf):
    _, sk, mesh = slit_leaf
    G = geodesic_distances(mesh)
    E = np.linalg.norm(mesh.vertices[None, :, :] - sk.rest[:, None, :2], axis=2)
    assert G.shape == E.shape
    assert np.all(G >= E - 1e-9)
    np.testing.assert_allclose(G[np.arange(sk.n_joints), mesh.joint_vertex], 0.0)


def test_smooth_weights_are_a_partition_of_unity_over_nearby_joints(slit_leaf):
    _, sk, mesh = slit_leaf
    b = bind(mesh, "smooth", k=3)
    assert b.joints.shape == (len(mesh.vertices), 3)
    np.testing.assert_allclose(b.weights.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(b.weights >= 0)
    # weights fall with in-leaf distance
    G = geodesic_distances(mesh).T
    g = np.take_along_axis(G, b.joints, axis=1)
    assert np.all(np.diff(g, axis=1) >= -1e-12)
    assert np.all(np.diff(b.weights, axis=1) <= 1e-12)
    # more than one joint really contributes somewhere
    assert (b.weights[:, 1] > 0.05).mean() > 0.5


def test_smooth_binding_stretches_edges_less_than_nearest_at_a_strong_wilt():
    from wiltfit.deform import edge_stretch

    out = {}
    for mode in ("nearest", "smooth"):
        m = LeafModel.from_preset("cucumber", binding=mode)
        t = np.full(m.n_joints, 0.2)
        out[mode] = edge_stretch(m.vertices, np.asarray(m.deform_vertices(t)), m.faces)
    assert out["smooth"][0] < out["nearest"][0]
    assert out["smooth"][1] < out["nearest"][1]


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda m: bind(m, "closest"), "binding"),
        (lambda m: bind(m, "smooth", k=1), "k"),
        (lambda m: bind("mesh"), "mesh"),
        (lambda m: Binding(np.zeros(3, int), np.ones(3)), "joints"),
        (lambda m: Binding(np.zeros((3, 2), int), np.ones((3, 1))), "weights"),
        (lambda m: Binding(np.zeros((3, 1)), np.ones((3, 1))), "integers"),
        (lambda m: Binding(np.zeros((3, 1), int), np.full((3, 1), 0.5)), "sum"),
    ],
)
def test_binding_rejects_bad_parameters_by_name(slit_leaf, call, match):
    with pytest.raises(WiltfitError, match=match):
        call(slit_leaf[2])
