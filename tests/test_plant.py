"""Plants (§7): leaf instances on a stem, wilting toward the world's down, counts that add up."""

import jax
import numpy as np
import pytest

import wiltfit

from wiltfit import WiltfitError
from wiltfit.animate import wilt
from wiltfit.plant import LeafInstance, Plant, cucumber_plant, strip_leaf
from wiltfit.schedule import plant_schedule

DROOP = 5.0


@pytest.fixture(scope="module")
def plant():
    return cucumber_plant()


@pytest.fixture(scope="module")
def plant_wilt(plant):
    T = plant_schedule(plant.leaves, 300, t_final=0.8)
    return T, wilt(plant, T, max_droop_cm=DROOP, min_angle_deg=120.0, avoid_collisions=False)


def test_cucumber_plant_is_three_different_leaves_of_about_4000_vertices(plant):
    assert len(plant.leaves) == 3
    leaf_vertices = sum(x.n_vertices for x in plant.leaves)
    assert 3500 <= leaf_vertices <= 4500
    # different skeletons, but the same three veins
    for a in range(3):
        assert len(np.unique(plant.leaves[a].vein)) == 3
        for b in range(a + 1, 3):
            A, B = plant.leaves[a].rest, plant.leaves[b].rest
            assert A.shape != B.shape or not np.allclose(A, B)
    heights = [x.position[2] for x in plant.leaves]
    assert len(set(heights)) == 3


def test_plant_vertex_and_face_counts_add_up(plant):
    stem = plant.stem()
    assert plant.n_vertices == sum(x.n_vertices for x in plant.leaves) + len(stem.vertices)
    assert plant.n_faces == sum(x.n_faces for x in plant.leaves) + len(stem.faces)
    m = plant.mesh()
    assert len(m.vertices) == plant.n_vertices and len(m.faces) == plant.n_faces
    assert plant.leaf_faces.max() == sum(x.n_vertices for x in plant.leaves) - 1
    assert plant.leaf_uv.shape == (sum(x.n_vertices for x in plant.leaves), 2)


def test_300_frames_have_nothing_nan_and_keep_the_droop_limit_in_the_world(plant, plant_wilt):
    T, result = plant_wilt
    assert result.vertices.shape == (300, plant.leaf_uv.shape[0], 3)
    assert np.all(np.isfinite(result.vertices)) and np.all(np.isfinite(result.t))
    np.testing.assert_allclose(result.vertices[0], plant.rest_vertices(), atol=1e-9)
    # every leaf's joints stay within the limit below its own base, along world -Z
    for leaf, sl in zip(plant.leaves, plant.joint_slices):
        P = posed_joints_world(leaf, result.t[:, sl])
        drop = leaf.position[2] - P[..., 2]
        assert drop.max() <= DROOP + 1e-6
    # the requested schedule alone would go past it
    low = plant.leaves[0]
    P = posed_joints_world(low, T[:, plant.joint_slices[0]])
    assert (low.position[2] - P[..., 2]).max() > DROOP + 0.5


# one compiled pose per skeleton size: rest, tree (traced: the scan path) and down are arguments
_pose_frames = jax.jit(jax.vmap(
    lambda rest, parent, t, down: wiltfit.pose(rest, parent, t, down=down)[0],
    in_axes=(None, None, 0, None)))


def posed_joints_world(leaf, T):
    P = _pose_frames(leaf.rest, jax.numpy.asarray(leaf.parent), T, leaf.down)
    return leaf.position + np.asarray(P) @ leaf.rotation.T


def test_an_inclined_turned_leaf_hangs_along_world_down_at_t_one():
    leaf = strip_leaf(6.0, 1.0, n_joints=4, nx=3, ny=1, position=(1.0, 2.0, 10.0),
                      azimuth_deg=40.0, inclination_deg=30.0)
    res = wilt(Plant((leaf,)), np.ones((1, 4)), avoid_collisions=False)
    V = res.vertices[0]
    # all joints straight below the base: every vertex within the half-width of the vertical line
    horiz = np.linalg.norm(V[:, :2] - leaf.position[:2], axis=1)
    assert horiz.max() <= 0.5 + 1e-9
    assert V[:, 2].max() <= 10.0 + 1e-9 and V[:, 2].min() < 10.0 - 5.0


def test_rest_vertices_follow_the_leaf_placement():
    leaf = strip_leaf(6.0, 1.0, n_joints=3, nx=3, ny=1, position=(0, 0, 4.0), azimuth_deg=90.0,
                      inclination_deg=0.0)
    V = Plant((leaf,)).rest_vertices()
    tip = V[np.argmax(leaf.vertices[:, 0] - np.abs(leaf.vertices[:, 1]))]
    np.testing.assert_allclose(tip, [0.0, 6.0, 4.0], atol=0.51)  # +X of the leaf turned to +Y


def test_leaf_instance_rejects_bad_arrays():
    good = strip_leaf(4.0, 1.0, n_joints=3, nx=2, ny=1)
    kw = {k: getattr(good, k) for k in ("rest", "parent", "vein", "vertices", "faces", "uv",
                                         "joints", "weights")}
    with pytest.raises(WiltfitError, match="uv must have shape"):
        LeafInstance(**{**kw, "uv": kw["uv"][:-1]})
    with pytest.raises(WiltfitError, match="joints must be integer indices"):
        LeafInstance(**{**kw, "joints": kw["joints"] + 5})
    with pytest.raises(WiltfitError, match="position must have shape"):
        LeafInstance(**kw, position=(0.0, 1.0))
    with pytest.raises(WiltfitError, match="leaves must be"):
        Plant(())


def test_leaf_poses_of_any_leaves_match_each_leafs_own_deformer(rng):
    # leaves of different sizes: the shared program pads joints and vertices
    plant = Plant((strip_leaf(8.0, 2.0, n_joints=6, nx=8, ny=2, position=(0, 0, 4.0)),
                   strip_leaf(5.0, 3.0, n_joints=4, nx=5, ny=3, position=(0, 0, 6.0),
                              azimuth_deg=150.0, inclination_deg=25.0)))
    poses = plant.leaf_poses(max_droop_cm=2.0, min_angle_deg=150.0)
    assert plant.leaf_poses(max_droop_cm=2.0, min_angle_deg=150.0) is poses  # compiled once
    leaf = np.array([0, 1, 1, 0, 1])
    t = rng.uniform(0.0, 1.0, (leaf.size, poses.n_joints))
    tu, V = (np.asarray(a) for a in poses(leaf, t))
    for r, i in enumerate(leaf):
        x = plant.leaves[i]
        t_ref, v_ref = jax.jit(x.leaf_deformer(max_droop_cm=2.0, min_angle_deg=150.0))(t[r, : x.n_joints])
        np.testing.assert_allclose(tu[r, : x.n_joints], t_ref, atol=1e-12)
        np.testing.assert_allclose(V[r, : x.n_vertices], x.position + np.asarray(v_ref) @ x.rotation.T,
                                   atol=1e-12)
    # the plant's deformer is the same program over its leaves
    T = np.concatenate([t[0, :6], t[1, :4]])
    t_all, V_all = plant.deformer(max_droop_cm=2.0, min_angle_deg=150.0)(T)
    np.testing.assert_allclose(np.asarray(t_all)[:6], tu[0, :6], atol=1e-12)
    np.testing.assert_allclose(np.asarray(V_all)[plant.vertex_slices[1]], V[1, :plant.leaves[1].n_vertices],
                               atol=1e-12)
