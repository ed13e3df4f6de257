"""Self-intersection detection and avoidance, checked against an independent all-pairs test."""

import jax
import numpy as np
import pytest

import wiltfit
from wiltfit import WiltfitError
from wiltfit.collision import avoid_self_intersection, self_intersections
from wiltfit.deform import skin
from wiltfit.plant import Plant, strip_leaf


def reference_intersections(V, F, eps=1e-12):
    """All non-adjacent face pairs that intersect, by Möller's (1997) interval-overlap test.

    Written independently of wiltfit.collision (which uses a grid and edge-piercing): every pair,
    plane-side tests, then overlap of the two triangles' intervals on the planes' common line.
    """
    T = V[F]
    a, b = np.triu_indices(len(F), 1)
    share = np.any(F[a][:, :, None] == F[b][:, None, :], axis=(1, 2))
    a, b = a[~share], b[~share]
    A, B = T[a], T[b]
    nA = np.cross(A[:, 1] - A[:, 0], A[:, 2] - A[:, 0])
    nB = np.cross(B[:, 1] - B[:, 0], B[:, 2] - B[:, 0])
    sB = np.einsum("ikj,ij->ik", B - A[:, :1], nA)  # B's vertices against A's plane
    sA = np.einsum("ikj,ij->ik", A - B[:, :1], nB)
    sB[np.abs(sB) < eps] = 0.0
    sA[np.abs(sA) < eps] = 0.0
    straddle = lambda s: ~(np.all(s > 0, 1) | np.all(s < 0, 1))  # noqa: E731
    D = np.cross(nA, nB)
    keep = straddle(sA) & straddle(sB) & (np.linalg.norm(D, axis=1) > 1e-15)
    a, b, A, B, sA, sB, D = a[keep], b[keep], A[keep], B[keep], sA[keep], sB[keep], D[keep]

    def interval(X, s):
        p = np.einsum("ikj,ij->ik", X, D)
        lo = np.full(len(X), np.inf)
        hi = np.full(len(X), -np.inf)
        for i in range(3):
            j = (i + 1) % 3
            on = s[:, i] == 0
            lo = np.where(on, np.minimum(lo, p[:, i]), lo)
            hi = np.where(on, np.maximum(hi, p[:, i]), hi)
            cross = s[:, i] * s[:, j] < 0
            x = p[:, i] + (p[:, j] - p[:, i]) * s[:, i] / np.where(cross, s[:, i] - s[:, j], 1.0)
            lo = np.where(cross, np.minimum(lo, x), lo)
            hi = np.where(cross, np.maximum(hi, x), hi)
        return lo, hi

    la, ha = interval(A, sA)
    lb, hb = interval(B, sB)
    hit = (la <= hb) & (lb <= ha)
    return np.stack([a[hit], b[hit]], 1)


# A strap leaf stood on its edge (rolled 80 degrees about its midvein): gravity then lies almost in
# the blade's plane, so wilting bends the blade sideways and the bands on the inner side of the
# bend are pushed through one another.
LEAF = strip_leaf(12.0, 6.0, n_joints=5, nx=24, ny=8, roll_deg=80.0)
DOWN = LEAF.down


@jax.jit
def _deform(t):
    P, R = wiltfit.pose(LEAF.rest, LEAF.parent, t, down=DOWN)
    return skin(P, R, LEAF.rest, LEAF.vertices, LEAF.joints, LEAF.weights)


def deform(t):
    return np.asarray(t), np.asarray(_deform(t))


def test_detection_agrees_with_an_independent_all_pairs_test(rng):
    for k in range(6):
        t = rng.uniform(0.0, 1.0, LEAF.n_joints)
        V = np.asarray(_deform(t)) + rng.normal(scale=0.02 * k, size=LEAF.vertices.shape)
        got = {tuple(p) for p in self_intersections(V, LEAF.faces)}
        ref = {tuple(p) for p in reference_intersections(V, LEAF.faces)}
        assert got == ref


def test_a_random_triangle_soup_agrees_with_the_reference(rng):
    V = rng.uniform(0, 4, size=(150, 3))
    F = rng.integers(0, 150, size=(60, 3))
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    got = {tuple(p) for p in self_intersections(V, F)}
    ref = {tuple(p) for p in reference_intersections(V, F)}
    assert len(ref) > 5
    assert got == ref


def test_flat_rest_leaf_has_no_self_intersection():
    assert self_intersections(LEAF.vertices, LEAF.faces).shape == (0, 2)


def test_a_strong_curl_comes_out_intersection_free():
    t = np.full(LEAF.n_joints, 0.9)
    _, V = deform(t)
    assert len(reference_intersections(V, LEAF.faces)) > 0  # the curl alone pierces the blade
    tu, V2, cut = avoid_self_intersection(deform, LEAF.faces, np.zeros(LEAF.n_joints), t,
                                          parent=LEAF.parent, vertex_joint=LEAF.vertex_joint)
    assert cut
    assert len(reference_intersections(V2, LEAF.faces)) == 0
    np.testing.assert_allclose(V2, deform(tu)[1], atol=1e-12)  # the mesh is the corrected pose
    assert np.all(tu <= t + 1e-12) and tu[1:].max() > 0.3  # cut back, not frozen at rest
    # the correction goes to the joints that caused the piercing; the others keep their move
    assert np.any(np.isclose(tu[1:], t[1:])) and np.any(tu[1:] < t[1:] - 0.05)


def test_a_wilting_curl_is_intersection_free_at_every_frame():
    from wiltfit.animate import wilt
    from wiltfit.schedule import wilting_schedule

    plant = Plant((LEAF,))
    T = wilting_schedule(LEAF.rest, LEAF.parent, 6, t_final=0.9, spread=0.3)
    free = wilt(plant, T, avoid_collisions=False)
    assert any(len(reference_intersections(v, LEAF.faces)) for v in free.vertices)
    held = wilt(plant, T, avoid_collisions=True)
    assert held.cuts.any()
    for v in held.vertices:
        assert len(reference_intersections(v, LEAF.faces)) == 0
    assert np.all(np.isfinite(held.vertices))


def test_bad_mesh_input_raises_a_named_error():
    with pytest.raises(WiltfitError, match="vertices must have shape"):
        self_intersections(np.zeros((4, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(WiltfitError, match="faces must have shape"):
        self_intersections(np.zeros((4, 3)), np.array([0, 1, 2]))
    with pytest.raises(WiltfitError, match="faces must be integers"):
        self_intersections(np.zeros((4, 3)), np.array([[0.0, 1, 2]]))
    with pytest.raises(WiltfitError, match="outside"):
        self_intersections(np.zeros((4, 3)), np.array([[0, 1, 7]]))


def test_the_grid_finds_every_overlapping_box_pair_once(rng):
    from wiltfit.collision import _candidate_pairs

    for scale in (0.3, 3.0):  # small triangles, and big ones that span many cells
        V = rng.uniform(0, 10, size=(400, 3))
        F = rng.integers(0, 400, size=(300, 3))
        T = V[F[:, :1]] + (V[F] - V[F[:, :1]]) * scale / 10
        got = [tuple(p) for p in _candidate_pairs(T)]
        lo, hi = T.min(1), T.max(1)
        a, b = np.triu_indices(len(T), 1)
        ov = np.all((lo[a] <= hi[b]) & (lo[b] <= hi[a]), axis=1)
        assert len(got) == len(set(got))
        assert set(got) == set(zip(a[ov].tolist(), b[ov].tolist()))
