"""Hard and smooth forms of the maximal-droop and minimal-included-angle constraints (§6.3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wiltfit
from wiltfit import WiltfitError
from wiltfit.constraints import angle_triples, apply_constraints, constraint_residuals
from wiltfit.schedule import wilting_schedule
from wiltfit.venation import Skeleton


def leaf_skeleton():
    """A midvein of 10 bones (10 cm) and one secondary of 4 bones leaving joint 3 toward +Y."""
    mid = np.column_stack([np.linspace(0, 10, 11), np.zeros(11), np.zeros(11)])
    sec = mid[3] + np.outer(np.arange(1, 5), [0.6, 0.8, 0.0])
    rest = np.concatenate([mid, sec])
    parent = np.concatenate([np.arange(-1, 10), [3, 11, 12, 13]])
    vein = np.array([0] * 11 + [1] * 4)
    return Skeleton(rest, parent, vein, ("midvein", "secondary"))


SK = leaf_skeleton()
DROOP = 3.0
ANGLE = 165.0
T = wilting_schedule(SK.rest, SK.parent, 12, t_final=0.9, spread=0.5)

# Compiled once per module; every test reuses them. The tree goes into pose traced (its scan
# path), which compiles much faster than the level-unrolled one, also for derivatives.
PARENT = jnp.asarray(SK.parent)
pose_down = jax.jit(lambda t, d: wiltfit.pose(SK.rest, PARENT, t, down=d)[0])
pose_frames = jax.jit(jax.vmap(lambda t: wiltfit.pose(SK.rest, PARENT, t)[0]))
droop_frames = jax.jit(jax.vmap(lambda t: apply_constraints(SK.rest, SK.parent, t, max_droop_cm=DROOP)))
angle_frames = jax.jit(jax.vmap(
    lambda t: apply_constraints(SK.rest, SK.parent, t, vein=SK.vein, min_angle_deg=ANGLE)))


def drops(P, origin=0):
    """Drop of every joint below joint 0, cm (frames, n)."""
    P = np.asarray(P)
    return P[..., origin : origin + 1, 2] - P[..., :, 2]


def included_angles(P, skeleton):
    """Angle at the middle joint of every same-vein bone pair, degrees, computed directly."""
    P = np.asarray(P)
    out = []
    for i in range(1, skeleton.n_joints):
        p = skeleton.parent[i]
        if p <= 0 or skeleton.vein[i] != skeleton.vein[p]:
            continue
        g = skeleton.parent[p]
        a = P[..., g, :] - P[..., p, :]
        b = P[..., i, :] - P[..., p, :]
        c = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        out.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return np.stack(out, -1)


def test_max_droop_holds_at_every_frame_and_is_violated_without_it():
    free = drops(pose_frames(T))
    assert free.max() > DROOP + 1.0  # the schedule alone droops well past the limit
    tc = np.asarray(droop_frames(T))
    held = drops(pose_frames(tc))
    assert held.max() <= DROOP + 1e-7
    # the limit is reached, not avoided by freezing everything
    assert held.max() > DROOP - 0.05


def test_min_included_angle_holds_at_every_frame_and_is_violated_without_it():
    free = included_angles(pose_frames(T), SK)
    assert free.min() < ANGLE - 10.0  # the schedule alone bends veins past the limit
    tc = np.asarray(angle_frames(T))
    held = included_angles(pose_frames(tc), SK)
    assert held.min() >= ANGLE - 1e-6
    assert held.min() < ANGLE + 2.0


def _bone_rotation(v, t, d):
    """Eq. (1)'s turn of bone v toward d at t (bones off vertical), as a matrix."""
    u = v / np.linalg.norm(v)
    c = float(np.clip(u @ d, -1.0, 1.0))
    k = np.cross(u, d)
    s = float(np.linalg.norm(k))
    if s == 0.0:
        return np.eye(3)
    k /= s
    theta = np.arctan2(t * s, (1.0 - t) + t * c)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def reference_constrained_t(t, *, droop=None, angle=None, d=np.array([0.0, 0.0, -1.0])):
    """The hard constraints joint by joint, root to tip: a joint keeps its t when safe, else the
    bisection of [0, t] (16 steps); written apart from wiltfit.constraints."""
    rest, parent, vein = SK.rest, SK.parent, SK.vein
    n = len(parent)
    desc = [[j] for j in range(n)]
    for j in range(n - 1, 0, -1):
        desc[parent[j]].extend(desc[j])
    P, R, out = np.zeros((n, 3)), np.repeat(np.eye(3)[None], n, axis=0), np.array(t, dtype=float)
    cos_min = None if angle is None else np.cos(np.radians(angle))
    for i in range(1, n):  # parents come first
        p = parent[i]
        v = R[p] @ (rest[i] - rest[p])

        def safe(tc):
            D = _bone_rotation(v, tc, d)
            ok = True
            if droop is not None:
                reach = np.max((rest[desc[i]] - rest[i]) @ ((D @ R[p]).T @ d))
                ok &= (P[p] + D @ v - P[0]) @ d + reach <= droop - 1e-9
            g = parent[p]
            if cos_min is not None and p > 0 and vein[i] == vein[p]:
                a, b = P[g] - P[p], D @ v
                ok &= a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) <= cos_min - 1e-9
            return ok

        ti = out[i]
        if not safe(ti):
            lo, hi = 0.0, ti
            for _ in range(16):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if safe(mid) else (lo, mid)
            ti = lo
        out[i] = ti
        D = _bone_rotation(v, ti, d)
        P[i], R[i] = P[p] + D @ v, D @ R[p]
    return out


def test_hard_constraints_give_a_joint_by_joint_bisections_t(rng):
    both = jax.jit(jax.vmap(lambda t: apply_constraints(
        SK.rest, SK.parent, t, vein=SK.vein, max_droop_cm=DROOP, min_angle_deg=ANGLE)))
    for frames, kw in ((droop_frames, dict(droop=DROOP)), (angle_frames, dict(angle=ANGLE)),
                       (both, dict(droop=DROOP, angle=ANGLE))):
        got = np.asarray(frames(T))
        ref = np.stack([reference_constrained_t(t, **kw) for t in T])
        np.testing.assert_allclose(got, ref, atol=1e-12)
        assert np.any(ref < T - 1e-3)  # the limits were met and cut


def test_hard_constraints_only_cut_t_back_and_leave_safe_requests_alone():
    tc = np.asarray(droop_frames(T))
    assert np.all(tc >= -1e-15) and np.all(tc <= T + 1e-15)
    small = T * 0.05  # barely wilted: nothing near either limit
    np.testing.assert_allclose(np.asarray(droop_frames(small)), small, atol=1e-15)
    np.testing.assert_allclose(np.asarray(angle_frames(small)), small, atol=1e-15)


droop_down = jax.jit(lambda t, d: apply_constraints(SK.rest, SK.parent, t, max_droop_cm=DROOP, down=d))


def test_droop_of_an_inclined_leaf_is_measured_along_its_own_down():
    # a leaf raised 30 degrees: gravity in its frame has a -X part (R^T (0, 0, -1))
    inc = np.radians(30.0)
    down = np.array([-np.sin(inc), 0.0, -np.cos(inc)])
    t = np.full(SK.n_joints, 0.9)
    tc = droop_down(t, down)
    P = np.asarray(pose_down(tc, down))
    along = (P - P[0]) @ down
    assert along.max() <= DROOP + 1e-7
    Pf = np.asarray(pose_down(t, down))
    assert ((Pf - Pf[0]) @ down).max() > DROOP + 1.0


def test_angle_triples_skip_the_branching_of_a_secondary_vein():
    tri = angle_triples(SK.parent, SK.vein)
    # at joint 3 the secondary leaves the midvein at an angle: no triple (3's parent, 3, 11)
    assert not np.any((tri[:, 1] == 3) & (tri[:, 2] == 11))
    assert np.any((tri[:, 0] == 3) & (tri[:, 1] == 11) & (tri[:, 2] == 12))
    assert len(tri) == 9 + 3  # interior midvein joints + interior secondary joints (incl. 11)


# Derivatives are taken with respect to the joint positions: pose's own derivatives are
# tested with the kinematics.
res_fn = jax.jit(lambda P: constraint_residuals(P, SK, max_droop_cm=DROOP, min_angle_deg=ANGLE))
res_jac = jax.jit(jax.jacfwd(res_fn))


def test_smooth_residuals_vanish_inside_grow_outside_and_have_true_gradients(rng):
    P_in, P_out = np.asarray(pose_frames(np.stack([T[1] * 0.05, T[-1]])))
    assert np.all(np.asarray(res_fn(P_in)) < 1e-3)
    r_out = np.asarray(res_fn(P_out))
    assert r_out.max() > 1.0
    # the residual tracks the violation: the worst droop residual ≈ drop − limit
    np.testing.assert_allclose(r_out[: SK.n_joints - 1].max(), drops(P_out).max() - DROOP, atol=0.05)
    P0 = P_out + rng.normal(scale=0.3, size=P_out.shape)
    J = np.asarray(res_jac(P0))  # (m, n, 3)
    h = 1e-6
    for k, c in ((2, 2), (7, 0), (12, 1), (13, 2)):
        e = np.zeros_like(P0)
        e[k, c] = h
        fd = (np.asarray(res_fn(P0 + e)) - np.asarray(res_fn(P0 - e))) / (2 * h)
        np.testing.assert_allclose(J[:, k, c], fd, atol=1e-6)


def test_smooth_residual_gradient_is_finite_on_a_straight_vein():
    J = np.asarray(res_jac(SK.rest))  # every vein straight: angles exactly 180 degrees
    assert np.all(np.isfinite(J))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(max_droop_cm=-1.0), "max_droop_cm"),
        (dict(min_angle_deg=190.0), "min_angle_deg"),
        (dict(max_droop_cm=1.0, t=np.zeros(3)), r"t must have shape \(15,\)"),
        (dict(max_droop_cm=1.0, rest=np.zeros((15, 2))), "rest must have shape"),
        (dict(max_droop_cm=1.0, t=np.zeros(15, dtype=np.int64)), "floating point"),
    ],
)
def test_bad_input_raises_a_named_error(kwargs, match):
    args = dict(rest=SK.rest, parent=SK.parent, t=np.zeros(15))
    for k in ("rest", "t"):
        if k in kwargs:
            args[k] = kwargs.pop(k)
    with pytest.raises(WiltfitError, match=match):
        apply_constraints(args["rest"], SK.parent, args["t"], **kwargs)


def test_residuals_reject_bad_positions():
    with pytest.raises(WiltfitError, match="positions must have shape"):
        constraint_residuals(np.zeros((4, 3)), SK, max_droop_cm=1.0)
