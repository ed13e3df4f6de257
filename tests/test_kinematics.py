"""Properties of eq. (1) kinematics: lengths kept, identity at t = 0, down at t = 1, derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wiltfit
from wiltfit import WiltfitError
from wiltfit.kinematics import bone_rotation


def random_tree(rng, n, planar=False):
    parent = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])
    rest = np.zeros((n, 3))
    for i in range(1, n):
        step = rng.normal(size=3)
        if planar:
            step[2] = 0.0
        rest[i] = rest[parent[i]] + step / np.linalg.norm(step) * rng.uniform(0.3, 2.0)
    return rest, parent


def bone_lengths(P, parent):
    P = np.asarray(P)
    return np.linalg.norm(P[1:] - P[parent[1:]], axis=1)


# One compiled pose for trees of 12 joints (parent static through a closure per tree would
# recompile; the traced-parent path compiles once for all trees of that size).
pose_traced = jax.jit(wiltfit.pose)


@pytest.mark.parametrize("planar", [False, True])
def test_bone_lengths_are_preserved(rng, planar):
    for _ in range(5):
        rest, parent = random_tree(rng, 12, planar)
        t = rng.uniform(0, 1, 12)
        P, R = pose_traced(rest, parent, t)
        np.testing.assert_allclose(bone_lengths(P, parent), bone_lengths(rest, parent), rtol=1e-6)
        # rotations stay orthonormal
        RtR = np.einsum("nji,njk->nik", np.asarray(R), np.asarray(R))
        np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-9)


def test_t_zero_is_the_identity(rng):
    rest, parent = random_tree(rng, 12)
    P, R = pose_traced(rest, parent, np.zeros(12))
    np.testing.assert_allclose(np.asarray(P), rest, atol=1e-12)
    np.testing.assert_allclose(np.asarray(R), np.broadcast_to(np.eye(3), (12, 3, 3)), atol=1e-12)


def test_t_one_points_every_bone_straight_down(rng):
    rest, parent = random_tree(rng, 12)
    P, _ = pose_traced(rest, parent, np.ones(12))
    bones = np.asarray(P)[1:] - np.asarray(P)[parent[1:]]
    unit = bones / np.linalg.norm(bones, axis=1, keepdims=True)
    np.testing.assert_allclose(unit, np.broadcast_to([0, 0, -1.0], unit.shape), atol=1e-9)


def test_children_inherit_parent_motion():
    # a straight chain: turning only the first joint moves the whole chain rigidly
    rest = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]])
    parent = np.array([-1, 0, 1, 2])
    P, R = wiltfit.pose(rest, parent, np.array([0, 0.5, 0, 0]))
    P = np.asarray(P)
    np.testing.assert_allclose(P[3] - P[1], 2 * (P[1] - P[0]), atol=1e-12)
    np.testing.assert_allclose(np.asarray(R[3]), np.asarray(R[1]), atol=1e-12)


def test_follows_equation_1_for_a_single_bone(rng):
    for _ in range(10):
        v = rng.normal(size=3)
        t = rng.uniform(0, 1)
        n = np.linalg.norm(v)
        vn = np.array([0, 0, -n])
        expected = n / np.linalg.norm(v + t * (vn - v)) * (v + t * (vn - v))
        P, _ = wiltfit.pose(np.stack([np.zeros(3), v]), np.array([-1, 0]), np.array([0.0, t]))
        np.testing.assert_allclose(np.asarray(P[1]), expected, atol=1e-9)


def test_static_and_traced_parent_agree(rng):
    rest, parent = random_tree(rng, 12)
    t = rng.uniform(0, 1, 12)
    P1, R1 = wiltfit.pose(rest, parent, t)
    P2, R2 = pose_traced(rest, parent, t)
    np.testing.assert_allclose(np.asarray(P1), np.asarray(P2), atol=1e-12)
    np.testing.assert_allclose(np.asarray(R1), np.asarray(R2), atol=1e-12)


def test_jacfwd_equals_central_finite_differences(rng):
    rest, parent = random_tree(rng, 12)
    t = rng.uniform(0.1, 0.9, 12)
    f = jax.jit(lambda t: wiltfit.pose(rest, parent, t)[0])
    J = np.asarray(jax.jacfwd(f)(t))  # (n, 3, n)
    h = 1e-6
    Jfd = np.zeros_like(J)
    for k in range(12):
        e = np.zeros(12)
        e[k] = h
        Jfd[..., k] = (np.asarray(f(t + e)) - np.asarray(f(t - e))) / (2 * h)
    np.testing.assert_allclose(J, Jfd, atol=1e-6)
    Jrev = np.asarray(jax.jacrev(f)(t))
    np.testing.assert_allclose(Jrev, J, atol=1e-10)


def test_traced_tree_derivatives_in_t_down_and_rest_equal_finite_differences(rng):
    # a traced tree is differentiated through its own Jacobian in t and down (a custom rule)
    rest, parent = random_tree(rng, 12)
    t = rng.uniform(0.1, 0.9, 12)
    down = np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0])
    flat = jax.jit(lambda rest, t, down, parent: jnp.concatenate([x.ravel() for x in wiltfit.pose(rest, parent, t, down=down)]))

    def f(rest, t, down):
        return flat(rest, t, down, parent)  # parent an argument of the jitted function: traced

    args = [rest, t, down]
    for k in range(3):
        J = np.asarray(jax.jacfwd(f, argnums=k)(*args)).reshape(-1, args[k].size)
        Jrev = np.asarray(jax.jacrev(f, argnums=k)(*args)).reshape(-1, args[k].size)
        Jfd = np.zeros_like(J)
        for i in range(args[k].size):
            e = np.zeros(args[k].size)
            e[i] = 1e-6
            hi = [a if j != k else a + e.reshape(a.shape) for j, a in enumerate(args)]
            lo = [a if j != k else a - e.reshape(a.shape) for j, a in enumerate(args)]
            Jfd[:, i] = (np.asarray(f(*hi)) - np.asarray(f(*lo))) / 2e-6
        np.testing.assert_allclose(J, Jfd, atol=1e-6)
        np.testing.assert_allclose(Jrev, J, atol=1e-10)


def test_vmap_equals_a_python_loop(rng):
    rest, parent = random_tree(rng, 12)
    T = rng.uniform(0, 1, (6, 12))
    Pv, Rv = jax.jit(jax.vmap(lambda t: wiltfit.pose(rest, parent, t)))(T)
    for k in range(6):
        P, R = pose_traced(rest, parent, T[k])
        np.testing.assert_allclose(np.asarray(Pv[k]), np.asarray(P), atol=1e-12)
        np.testing.assert_allclose(np.asarray(Rv[k]), np.asarray(R), atol=1e-12)


def test_straight_up_bone_keeps_length_moves_continuously_and_has_finite_gradients():
    rest = np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0]])
    parent = np.array([-1, 0, 1])
    ts = np.linspace(0, 1, 2001)
    f = jax.jit(jax.vmap(lambda s: wiltfit.pose(rest, parent, jnp.stack([0.0, s, 0.0]))[0]))
    P = np.asarray(f(ts))
    assert np.all(np.isfinite(P))
    np.testing.assert_allclose(np.linalg.norm(P[:, 1], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(P[:, 2] - P[:, 1], axis=1), 1.0, atol=1e-12)
    # continuous: no jump between neighbouring t (the full sweep is pi over 2000 steps)
    assert np.max(np.linalg.norm(np.diff(P[:, 2], axis=0), axis=1)) < 0.01
    np.testing.assert_allclose(P[-1, 2], [0, 0, -2.0], atol=1e-9)
    J = jax.jit(jax.vmap(jax.jacfwd(lambda s: wiltfit.pose(rest, parent, jnp.stack([0.0, s, s]))[0])))(ts)
    assert np.all(np.isfinite(np.asarray(J)))
    g = jax.grad(lambda s: wiltfit.pose(rest, parent, jnp.stack([0.0, s, 0.0]))[0].sum())(0.5)
    assert np.isfinite(float(g))


def test_near_vertical_bone_falls_the_way_it_leans():
    for sign in (1.0, -1.0):
        v = np.array([sign * 1e-4, 0, 1.0])
        R = np.asarray(bone_rotation(jnp.asarray(v), jnp.asarray(0.75), jnp.array([0, 0, -1.0]),
                                     jnp.array([1.0, 0, 0])))
        assert np.sign((R @ v)[0]) == sign


def test_leaf_frame_down_is_respected():
    rest = np.array([[0, 0, 0], [1, 0, 0.0]])
    down = np.array([0, -1.0, 0])
    P, _ = wiltfit.pose(rest, np.array([-1, 0]), np.array([0, 1.0]), down=down)
    np.testing.assert_allclose(np.asarray(P[1]), [0, -1, 0], atol=1e-12)


@pytest.mark.parametrize(
    "rest, parent, t, match",
    [
        (np.zeros((3, 2)), np.array([-1, 0, 1]), np.zeros(3), "rest must have shape"),
        (np.ones((3, 3)), np.array([0, 0, 1]), np.zeros(3), r"parent\[0\] must be -1"),
        (np.ones((3, 3)), np.array([-1, 2, 1]), np.zeros(3), r"parent\[1\]"),
        (np.ones((3, 3)), np.array([-1, 0, 1]), np.zeros(4), r"t must have shape \(3,\)"),
    ],
)
def test_bad_input_raises_a_named_error(rest, parent, t, match):
    with pytest.raises(WiltfitError, match=match):
        wiltfit.pose(rest, parent, t)
