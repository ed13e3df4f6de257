"""Self-intersection detection and avoidance, checked against independent all-pairs tests."""

import jax
import numpy as np
import pytest

import wiltfit
from wiltfit import WiltfitError
from wiltfit.animate import wilt
from wiltfit.collision import (CutBack, MeshCheck, avoid_self_intersection, self_intersections)
from wiltfit.deform import skin
from wiltfit.plant import Plant, cucumber_plant, strip_leaf
from wiltfit.schedule import plant_schedule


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
    # (nearly) parallel planes: coplanar, or apart; their "common line" is rounding noise
    parallel = np.linalg.norm(D, axis=1) <= 1e-9 * np.linalg.norm(nA, axis=1) * np.linalg.norm(nB, axis=1)
    keep = straddle(sA) & straddle(sB) & ~parallel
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


def crossing_pairs(V, F, rel=1e-10):
    """All pairs of triangles sharing no vertex where an edge of one meets the other (closed).

    A second all-pairs test, written apart from wiltfit.collision and from Möller's test above:
    orientation predicates (signed volumes), segment against triangle in both directions. It errs
    on the side of piercing: a volume within rounding of its size (``rel``) counts as zero, so a
    touch counts as meeting; coplanar pairs (an edge lying in the other's plane) are left out.
    """
    V, F = np.asarray(V, dtype=float), np.asarray(F)
    T = V[F]
    lo, hi = T.min(axis=1), T.max(axis=1)

    def volume(u, v, w, x):  # 6 x the signed volume of (u, v, w, x); 0 within rounding
        e1, e2, e3 = v - u, w - u, x - u
        out = np.einsum("ij,ij->i", np.cross(e1, e2), e3)
        size = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(e3, axis=1)
        return np.where(np.abs(out) <= rel * size, 0.0, out)

    found = [np.zeros((0, 2), dtype=np.int64)]
    for start in range(0, len(F), 256):  # all pairs, a block of rows at a time
        a = np.arange(start, min(start + 256, len(F)))[:, None]
        b = np.arange(len(F))[None, :]
        ok = (b > a) & np.all((lo[a] <= hi[b]) & (lo[b] <= hi[a]), axis=2)
        ok &= ~np.any(F[a][:, :, :, None] == F[b][:, :, None, :], axis=(2, 3))
        i, j = np.nonzero(ok)
        i, j = a[i, 0], b[0, j]
        hit = np.zeros(i.size, dtype=bool)
        for P, Q in ((T[i], T[j]), (T[j], T[i])):
            x, y, z = Q[:, 0], Q[:, 1], Q[:, 2]
            for e in range(3):
                p, q = P[:, e], P[:, (e + 1) % 3]
                dp, dq = volume(x, y, z, p), volume(x, y, z, q)
                across = (dp * dq <= 0) & ~((dp == 0) & (dq == 0))
                s1, s2, s3 = volume(p, q, x, y), volume(p, q, y, z), volume(p, q, z, x)
                inside = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
                hit |= across & inside & ~((s1 == 0) & (s2 == 0) & (s3 == 0))
        found.append(np.stack([i[hit], j[hit]], axis=1))
    return np.concatenate(found)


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


def test_the_two_reference_tests_agree_on_a_bent_leaf_and_on_random_triangles(rng):
    for k in range(4):
        t = rng.uniform(0.0, 1.0, LEAF.n_joints)
        V = np.asarray(_deform(t)) + rng.normal(scale=0.02 * k, size=LEAF.vertices.shape)
        assert {tuple(p) for p in crossing_pairs(V, LEAF.faces)} == \
            {tuple(p) for p in reference_intersections(V, LEAF.faces)}
    V = rng.uniform(0, 4, size=(150, 3))
    F = rng.integers(0, 150, size=(60, 3))
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    assert {tuple(p) for p in crossing_pairs(V, F)} == {tuple(p) for p in reference_intersections(V, F)}


def test_stretched_slivers_cut_into_pieces_miss_no_pair(rng):
    # long thin triangles (like those between bands of a nearest-joint binding) among small ones
    V = rng.uniform(0, 10, size=(300, 3))
    F = rng.integers(0, 300, size=(200, 3))
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    small = rng.uniform(0, 10, size=(100, 1, 3)) + rng.normal(scale=0.3, size=(100, 3, 3))
    W = np.concatenate([V, small.reshape(-1, 3)])
    G = np.concatenate([F, 300 + np.arange(300).reshape(100, 3)])
    got = {tuple(p) for p in self_intersections(W, G)}
    assert got == {tuple(p) for p in reference_intersections(W, G)}
    assert len(got) > 20


def test_poses_checked_together_get_each_their_own_answer(rng):
    check = MeshCheck(LEAF.faces, n_vertices=LEAF.n_vertices)
    t = np.linspace(0.2, 0.9, 5)[:, None] * np.ones(LEAF.n_joints)
    Vs = np.stack([np.asarray(_deform(tk)) for tk in t])
    for V, got in zip(Vs, check.pairs_many(Vs)):
        assert {tuple(p) for p in got} == {tuple(p) for p in reference_intersections(V, LEAF.faces)}


def test_skipping_rigid_bodies_and_unmoved_triangles_changes_no_answer(rng):
    # the same exact test with and without what it may skip (rigid poses are exactly rigid, so
    # they touch where the two references above may count a touch and the exact test not)
    check = MeshCheck(LEAF.faces, n_vertices=LEAF.n_vertices, joints=LEAF.joints,
                      weights=LEAF.weights, parent=LEAF.parent, rest=LEAF.vertices)
    plain = MeshCheck(LEAF.faces, n_vertices=LEAF.n_vertices)
    assert check.rest_is_clean
    hits = 0
    for _ in range(8):
        t = rng.uniform(0.0, 1.0, LEAF.n_joints) * (rng.random(LEAF.n_joints) < 0.6)  # some t = 0
        V = np.asarray(_deform(t))
        ref = {tuple(p) for p in plain.pairs(V)}
        hits += len(ref)
        assert {tuple(p) for p in check.pairs(V, t=t)} == ref
        # against a pose that moved fewer joints: the pairs with a moved triangle, all found
        t_ref = np.where(rng.random(LEAF.n_joints) < 0.5, t, 0.0)
        changed = check.changed(t, t_ref)
        got = {tuple(p) for p in check.pairs(V, t=t, changed=changed)}
        assert got == {p for p in ref if changed[p[0]] or changed[p[1]]}
        if not changed.all():
            same = LEAF.faces[~changed]
            np.testing.assert_array_equal(V[same], np.asarray(_deform(t_ref))[same])
    assert hits > 0


def test_the_plant_as_one_check_finds_each_leafs_own_pairs(small_plant_wilt):
    plant, T, free, _ = small_plant_wilt
    part = np.concatenate([np.full(x.n_faces, i) for i, x in enumerate(plant.leaves)])
    off = np.cumsum([0] + [x.n_faces for x in plant.leaves])
    check = MeshCheck(plant.leaf_faces, n_vertices=free.vertices.shape[1], part=part)
    for k in range(15, free.n_frames, 6):
        V = free.vertices[k]
        per_leaf = [{tuple(p + off[i]) for p in self_intersections(V[s], x.faces)}
                    for i, (x, s) in enumerate(zip(plant.leaves, plant.vertex_slices))]
        assert {tuple(p) for p in check.pairs(V)} == set().union(*per_leaf)
        for i in range(len(plant.leaves)):  # one leaf active: its own pairs only
            active = part == i
            assert {tuple(p) for p in check.pairs(V, changed=active)} == per_leaf[i]


def _monotone_reference(safe, steps, masks):
    """The bisection avoid_self_intersection did before: half, then halves of what is left."""
    for k, try_start in enumerate(masks):
        lo, hi, best = 0.0, 1.0, None
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            if safe(k, mid):
                lo, best = mid, (k, mid)
            else:
                hi = mid
        if best is None and try_start and safe(k, 0.0):
            best = (k, 0.0)
        if best is not None:
            return best
    return None


def test_the_cut_back_gives_the_bisections_answer_when_the_safe_part_starts_at_zero(rng):
    asked = []
    for _ in range(500):
        steps = int(rng.integers(1, 8))
        t_target = rng.uniform(0.1, 1.0, 6)
        culprits = np.zeros(6, dtype=bool)
        culprits[rng.integers(0, 6, 2)] = True
        limit = [rng.choice([rng.uniform(0, 1), 0.0, -1.0, 1.0]) for _ in range(2)]
        start_ok = rng.random() < 0.6

        def safe(k, f):
            return (start_ok or limit[0] >= 0) if (f == 0.0 and k == 0) else f <= limit[k]

        search = CutBack(np.zeros(6), t_target, culprits, steps)
        n = 0
        while (req := search.request()) is not None:
            search.tell(safe(*req[0]))
            n += 1
        two = not np.array_equal(culprits, t_target != 0)
        assert search.result == _monotone_reference(safe, steps, [True, False] if two else [False])
        asked.append(n)
    assert np.mean(asked) < 5  # fewer poses than a bisection's steps (+ start) per mask


def test_the_cut_back_finds_a_safe_part_that_does_not_start_at_zero():
    safe = lambda k, f: k == 0 and 0.25 <= f <= 0.8  # noqa: E731
    culprits = np.array([False, True, True, False])
    search = CutBack(np.zeros(4), np.full(4, 0.9), culprits, 6)
    while (req := search.request()) is not None:
        search.tell(safe(*req[0]))
    assert search.result == _monotone_reference(safe, 6, [True, False]) == (0, 0.796875)


# The command's plant, small: three cucumber leaves of ~120 triangles each, 40 frames of the
# command's schedule and limits (droop 60 % of the 12 cm leaf, included angle 120 degrees).
@pytest.fixture(scope="module")
def small_plant_wilt():
    plant = cucumber_plant(target_vertices=450)
    T = plant_schedule(plant.leaves, 40, t_final=0.6)
    free = wilt(plant, T, max_droop_cm=7.2, min_angle_deg=120.0, avoid_collisions=False)
    held = wilt(plant, T, max_droop_cm=7.2, min_angle_deg=120.0, avoid_collisions=True)
    return plant, T, free, held


def test_without_avoidance_the_plant_animation_pierces_itself(small_plant_wilt):
    plant, _, free, _ = small_plant_wilt
    for leaf, s in zip(plant.leaves, plant.vertex_slices):
        piercing = [k for k in range(free.n_frames) if len(crossing_pairs(free.vertices[k, s], leaf.faces))]
        assert len(piercing) >= 8  # every leaf, in many frames


def test_with_avoidance_no_frame_of_the_plant_animation_pierces_itself(small_plant_wilt):
    plant, T, free, held = small_plant_wilt
    for leaf, s in zip(plant.leaves, plant.vertex_slices):
        for k in range(held.n_frames):
            assert len(crossing_pairs(held.vertices[k, s], leaf.faces)) == 0, (leaf.name, k)
    assert held.cuts.sum(axis=0).min() >= 8  # every leaf was held back
    assert np.all(held.t <= T + 1e-12)
    assert np.all(np.isfinite(held.vertices))
    # held back, not frozen: every leaf's pose keeps changing after its first cut
    for i, js in enumerate(plant.joint_slices):
        first = np.flatnonzero(held.cuts[:, i])[0]
        assert np.abs(np.diff(held.t[first:, js], axis=0)).max() > 0.01


def test_the_batched_avoidance_gives_the_frame_by_frame_answer(small_plant_wilt):
    """wilt's answer is avoid_self_intersection's, leaf by leaf, frame after frame."""
    from wiltfit.animate import _SLOTS

    plant, T, free, held = small_plant_wilt
    poses = plant.leaf_poses(max_droop_cm=7.2, min_angle_deg=120.0)  # the one wilt compiled
    for i, (leaf, js, vs) in enumerate(zip(plant.leaves, plant.joint_slices, plant.vertex_slices)):
        def deform(t, i=i, n=leaf.n_joints, nv=leaf.n_vertices):
            padded = np.zeros((_SLOTS, poses.n_joints))
            padded[:, :n] = t
            tu, V = poses(np.full(_SLOTS, i), padded)
            return np.asarray(tu)[0, :n], np.asarray(V)[0, :nv]

        t_prev = np.zeros(leaf.n_joints)
        for k in range(T.shape[0]):
            if len(self_intersections(free.vertices[k, vs], leaf.faces)):
                t_prev, V, cut = avoid_self_intersection(
                    deform, leaf.faces, t_prev, T[k, js], parent=leaf.parent,
                    vertex_joint=leaf.vertex_joint, steps=6)
                np.testing.assert_array_equal(held.vertices[k, vs], V)
            else:
                t_prev, cut = free.t[k, js], False
            np.testing.assert_array_equal(held.t[k, js], t_prev, err_msg=f"{leaf.name}, frame {k}")
            assert held.cuts[k, i] == cut
