"""Wilting constraints (paper §6.3): a maximal droop and a minimal included angle along veins.

Two constraints keep a wilting leaf plausible:

* **maximal droop** — no joint drops more than ``max_droop_cm`` below the leaf base (measured
  along gravity, so an inclined leaf passes its own ``down``); a joint that reaches the limit
  stops turning;
* **minimal included angle** — at every interior joint of a vein, the angle between the bone
  arriving and the bone leaving (180° for a straight vein) stays at least ``min_angle_deg``, so
  a curling vein never folds over onto itself.

Each comes in two forms:

* :func:`apply_constraints` (hard, for animation): per-joint ``t`` cut back, root to tip, to the
  largest value for which the constraint holds given the parent's (already corrected) pose — a
  vectorised bisection per depth level of the tree, pure JAX, ``jit``/``vmap``-able;
* :func:`constraint_residuals` (smooth, for fitting): soft-hinge penalty residuals of the posed
  joint positions, zero well inside the feasible set, differentiable everywhere.

Coordinates are centimetres in the leaf frame (+Z up, base at the origin, midvein along +X).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._errors import WiltfitError
from .kinematics import as_down, safe_norm, bone_rotation, check_tree, depth_levels

__all__ = ["apply_constraints", "constrained_pose", "constraint_residuals", "angle_triples",
           "stacked_plans", "pose_with_plan"]

# Bisection steps on t per joint: 2^-16 (1.5e-5) of the requested t, below anything visible;
# the result is safe whatever the count (only safe values are ever kept).
_BISECT_STEPS = 16
# The hard form keeps this much margin (cm, or in cos of the angle) inside the limit, so that a
# pose recomputed from the returned t (in a different order of floating-point operations) still
# satisfies the constraint.
_MARGIN = 1e-9


def angle_triples(
    parent: Int[ArrayLike, " n"], vein: Int[ArrayLike, " n"] | None = None
) -> Int[np.ndarray, "m 3"]:
    """Joint triples ``(g, p, i)`` of adjacent bones ``g→p``, ``p→i`` along one vein.

    A triple is formed wherever ``p = parent[i]`` is not the root, ``g = parent[p]`` and joints
    ``i`` and ``p`` belong to the same vein (so the first bone of a secondary vein, which leaves
    the midvein at an angle, is not treated as a fold).

    Parameters
    ----------
    parent : (n,) int
        ``parent[0] == -1``, ``0 <= parent[i] < i``.
    vein : (n,) int, optional
        Vein of each joint; by default all joints are on one vein.

    Returns
    -------
    (m, 3) int
        Triples ``(grandparent, parent, joint)``; the included angle is measured at the middle one.
    """
    parent = check_tree(parent)
    n = parent.shape[0]
    if vein is None:
        vein = np.zeros(n, dtype=np.int64)
    vein = np.asarray(vein)
    if vein.ndim != 1 or vein.shape[0] != n:
        raise WiltfitError(f"vein must have shape ({n},); got {vein.shape}")
    i = np.arange(1, n)
    p = parent[1:]
    keep = (p > 0) & (vein[i] == vein[p])
    i, p = i[keep], p[keep]
    return np.stack([parent[p], p, i], axis=1).astype(np.int64)


def _check_limits(max_droop_cm, min_angle_deg):
    if max_droop_cm is not None:
        max_droop_cm = float(max_droop_cm)
        if not (math.isfinite(max_droop_cm) and max_droop_cm >= 0):
            raise WiltfitError(f"max_droop_cm must be a finite number >= 0; got {max_droop_cm}")
    if min_angle_deg is not None:
        min_angle_deg = float(min_angle_deg)
        if not (0.0 <= min_angle_deg < 180.0):
            raise WiltfitError(f"min_angle_deg must lie in [0, 180); got {min_angle_deg}")
    return max_droop_cm, min_angle_deg


def constrained_pose(
    rest: Float[ArrayLike, "joints 3"],
    parent: Int[ArrayLike, " joints"],
    t: Float[ArrayLike, " joints"],
    *,
    vein: Int[ArrayLike, " joints"] | None = None,
    max_droop_cm: float | None = None,
    min_angle_deg: float | None = None,
    down: Float[ArrayLike, "3"] | None = None,
) -> tuple[Float[Array, " joints"], Float[Array, "joints 3"], Float[Array, "joints 3 3"]]:
    """Pose a skeleton with per-joint ``t`` cut back so that the constraints hold (hard form).

    Joints are visited root to tip (all joints of one depth together). Given its parent's
    corrected pose, joint ``i`` keeps its requested ``t_i`` when that satisfies the constraints
    and otherwise gets the largest safe value found by bisection on ``[0, t_i]``:

    * droop: neither joint ``i`` nor any joint it carries (taken rigidly, as at ``t = 0`` below
      ``i``) drops more than ``max_droop_cm`` below the leaf base along ``down``. Checking what the
      joint carries is what lets the descendants of a joint that has stopped stay within the limit
      too;
    * angle: the included angle at ``parent[i]`` between the bones ``g→p`` and ``p→i`` of one vein
      is at least ``min_angle_deg``.

    At ``t_i = 0`` a joint moves rigidly with its parent, which is safe whenever the rest pose is;
    the result therefore satisfies both constraints for any request if the rest skeleton does.
    Pure JAX (the tree is static): ``jit``, ``vmap`` over frames. A level's bisection runs only
    while one of its joints needs it (a ``while_loop``: forward-mode derivatives only — the cut
    ``t`` is piecewise constant anyway; fitting uses :func:`constraint_residuals`).

    Parameters
    ----------
    rest : (n, 3) float
        Joint rest positions, cm, leaf frame.
    parent : (n,) int
        Concrete (NumPy) parent array, ``parent[0] == -1``, ``0 <= parent[i] < i``.
    t : (n,) float
        Requested wilting parameters, normally in [0, 1]; ``t[0]`` is unused.
    vein : (n,) int, optional
        Vein of each joint (for the angle constraint); by default one vein.
    max_droop_cm : float, optional
        Largest allowed drop of a joint below the leaf base, cm. ``None``: no droop limit.
    min_angle_deg : float, optional
        Smallest allowed included angle between adjacent bones of a vein, degrees.
        ``None``: no angle limit.
    down : (3,) float, optional
        Gravity in the leaf frame; default ``(0, 0, -1)``.

    Returns
    -------
    t : (n,) float
        Corrected ``t``, each ``0 <= t_clamped[i] <= t[i]`` (or equal to ``t[i]``).
    positions : (n, 3) float
        The joints posed with the corrected ``t`` (as :func:`wiltfit.pose` gives them), cm.
    rotations : (n, 3, 3) float
        Their accumulated rotations.

    Raises
    ------
    WiltfitError
        On badly shaped input or limits out of range.
    """
    max_droop_cm, min_angle_deg = _check_limits(max_droop_cm, min_angle_deg)
    rest_np = np.asarray(rest, dtype=float)
    if rest_np.ndim != 2 or rest_np.shape[1] != 3:
        raise WiltfitError(f"rest must have shape (n, 3); got {rest_np.shape}")
    n = rest_np.shape[0]
    try:
        parent_np = check_tree(np.asarray(parent))
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        raise WiltfitError("parent must be a concrete array (not traced) to apply constraints")
    if parent_np.shape[0] != n:
        raise WiltfitError(f"parent must have shape ({n},); got {parent_np.shape}")
    t = jnp.asarray(t)
    if t.ndim != 1 or t.shape[0] != n:
        raise WiltfitError(f"t must have shape ({n},); got {t.shape}")
    if not jnp.issubdtype(t.dtype, jnp.floating):
        raise WiltfitError(f"t must be floating point; got dtype {t.dtype}")
    d = as_down(down).astype(t.dtype)

    # angle constraint: for each joint, its grandparent if (g, p, i) is a same-vein triple
    grand = np.full(n, -1, dtype=np.int64)
    if min_angle_deg is not None:
        tri = angle_triples(parent_np, vein)
        grand[tri[:, 2]] = tri[:, 0]
        cos_min = math.cos(math.radians(min_angle_deg))

    plan = _plan(rest_np, parent_np, grand, max_droop_cm is not None)
    cos_min = None if min_angle_deg is None else cos_min
    return _apply_plan(plan, t, d, max_droop_cm, cos_min)


def apply_constraints(
    rest: Float[ArrayLike, "joints 3"],
    parent: Int[ArrayLike, " joints"],
    t: Float[ArrayLike, " joints"],
    *,
    vein: Int[ArrayLike, " joints"] | None = None,
    max_droop_cm: float | None = None,
    min_angle_deg: float | None = None,
    down: Float[ArrayLike, "3"] | None = None,
) -> Float[Array, " joints"]:
    """Per-joint ``t`` cut back so that the constraints hold (hard form, for animation).

    The ``t`` of :func:`constrained_pose` (see there for the rule and the parameters); posing
    the result with :func:`wiltfit.pose` satisfies both constraints.

    Returns
    -------
    (n,) float
        Corrected ``t``, each ``0 <= t_clamped[i] <= t[i]`` (or equal to ``t[i]``).
    """
    if max_droop_cm is None and min_angle_deg is None:
        _check_limits(max_droop_cm, min_angle_deg)
        t = jnp.asarray(t)
        n = np.shape(rest)[0] if np.ndim(rest) == 2 else -1
        if t.ndim != 1 or t.shape[0] != n:
            raise WiltfitError(f"t must have shape ({n},); got {t.shape}")
        return t
    return constrained_pose(rest, parent, t, vein=vein, max_droop_cm=max_droop_cm,
                            min_angle_deg=min_angle_deg, down=down)[0]


def _plan(rest: np.ndarray, parent: np.ndarray, grand: np.ndarray, droop: bool) -> dict:
    """Per-depth-level index arrays, padded to one width so that one ``lax.scan`` visits them.

    Padding entries point at an extra dummy joint ``n`` (parent: the root, a unit bone along +X,
    ``t = 0``), whose results are written to a slot nobody reads.
    """
    n = parent.shape[0]
    levels = depth_levels(parent)[1:]
    width = max(lv.size for lv in levels) if levels else 1
    L = max(len(levels), 1)
    idx = np.full((L, width), n, dtype=np.int64)
    for k, lv in enumerate(levels):
        idx[k, : lv.size] = lv
    par_ext = np.concatenate([parent, [0]])
    par_ext[0] = 0
    grand_ext = np.concatenate([grand, [-1]])
    rest_ext = np.concatenate([rest, rest[:1] + np.array([[1.0, 0.0, 0.0]])])
    plan = dict(idx=idx, par=par_ext[idx], grand=grand_ext[idx], rest=rest_ext)
    if droop:
        desc = [[j] for j in range(n)]
        for j in range(n - 1, 0, -1):  # children have larger indices: accumulate tip to root
            desc[parent[j]].extend(desc[j])
        desc.append([n])
        S = max(len(desc[j]) for j in idx.ravel())
        off = np.zeros(idx.shape + (S, 3))
        mask = np.zeros(idx.shape + (S,), dtype=bool)
        for k in range(L):
            for r in range(width):
                j = idx[k, r]
                dj = np.asarray(desc[j])
                off[k, r, : dj.size] = rest_ext[dj] - rest_ext[j]
                mask[k, r, : dj.size] = True
        plan.update(off=off, mask=mask)
    return plan


def stacked_plans(skeletons, *, max_droop_cm=None, min_angle_deg=None):
    """The plans of several skeletons, padded to one shape and stacked on a first axis.

    ``skeletons`` are ``(rest, parent, vein)`` triples. Returns ``(plan, n, limits)``: ``plan``
    a dict of arrays with a leading skeleton axis, ``n`` the padded joint count (a skeleton's
    joints come first, then padding; ``t`` of shape ``(n,)``), and ``limits`` the
    ``(max_droop, cos_min)`` for :func:`pose_with_plan`. One traced program then poses any of the
    skeletons, e.g. all leaves of a plant under one ``vmap``.
    """
    max_droop_cm, min_angle_deg = _check_limits(max_droop_cm, min_angle_deg)
    cos_min = None if min_angle_deg is None else math.cos(math.radians(min_angle_deg))
    plans = []
    for rest, parent, vein in skeletons:
        rest = np.asarray(rest, dtype=float)
        parent = check_tree(parent)
        grand = np.full(parent.shape[0], -1, dtype=np.int64)
        if min_angle_deg is not None:
            tri = angle_triples(parent, vein)
            grand[tri[:, 2]] = tri[:, 0]
        plans.append((parent.shape[0], _plan(rest, parent, grand, max_droop_cm is not None)))
    n = max(k for k, _ in plans)
    L = max(p["idx"].shape[0] for _, p in plans)
    w = max(p["idx"].shape[1] for _, p in plans)
    out = {key: [] for key in plans[0][1]}
    for k, p in plans:
        lv, wd = p["idx"].shape
        idx = np.full((L, w), n, dtype=np.int64)
        idx[:lv, :wd] = np.where(p["idx"] == k, n, p["idx"])  # one dummy joint for all: n
        out["idx"].append(idx)
        for key, fill in (("par", 0), ("grand", -1)):
            a = np.full((L, w), fill, dtype=np.int64)
            a[:lv, :wd] = p[key]
            out[key].append(a)
        rest = np.repeat(p["rest"][:1], n + 1, axis=0)
        rest[:k] = p["rest"][:k]
        rest[n] = p["rest"][k]
        out["rest"].append(rest)
        if "off" in p:
            S = max(q["off"].shape[2] for _, q in plans)
            off = np.zeros((L, w, S, 3))
            mask = np.zeros((L, w, S), dtype=bool)
            off[:lv, :wd, : p["off"].shape[2]] = p["off"]
            mask[:lv, :wd, : p["mask"].shape[2]] = p["mask"]
            out["off"].append(off)
            out["mask"].append(mask)
    return {key: np.stack(v) for key, v in out.items()}, n, (max_droop_cm, cos_min)


def pose_with_plan(plan: dict, t, down, limits):
    """:func:`constrained_pose` from one (unstacked) plan of :func:`stacked_plans`.

    ``plan`` may be traced (e.g. one skeleton picked from the stack inside ``vmap``); ``t`` is
    ``(n,)`` padded, ``down`` a unit vector. Returns ``(t, positions, rotations)`` padded to ``n``.
    """
    return _apply_plan(plan, t, down, *limits)


def _apply_plan(plan: dict, t, d, max_droop, cos_min):
    dtype = t.dtype
    n = t.shape[0]
    rest = jnp.asarray(plan["rest"], dtype=dtype)
    t_ext = jnp.concatenate([t, jnp.zeros((1,), dtype=dtype)])
    x_axis = jnp.array([1.0, 0.0, 0.0], dtype=dtype)
    P0 = rest.at[1:].set(0.0)
    R0 = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (n + 1, 3, 3))
    base_drop = rest[0] @ d
    xs = dict(idx=plan["idx"], par=plan["par"], grand=plan["grand"])
    if max_droop is not None:
        xs.update(off=jnp.asarray(plan["off"], dtype=dtype), mask=plan["mask"])

    def level(carry, x):
        P, R, t_out = carry
        idx, par = x["idx"], x["par"]
        Rp = R[par]
        Pp = P[par]
        v = jnp.einsum("kij,kj->ki", Rp, rest[idx] - rest[par])
        fwd = Rp @ x_axis
        if cos_min is not None:
            g = x["grand"]
            has_angle = g >= 0
            a = P[jnp.maximum(g, 0)] - Pp  # bone p->g (the arriving bone, reversed)
            a_n = safe_norm(a)

        def safe(tc):
            delta = bone_rotation(v, tc, d, fwd)
            b = jnp.einsum("kij,kj->ki", delta, v)
            ok = jnp.ones(tc.shape, dtype=bool)
            if max_droop is not None:
                w = jnp.einsum("kji,j->ki", delta @ Rp, d)  # R_i^T down
                reach = jnp.einsum("ksj,kj->ks", x["off"], w)
                reach = jnp.max(jnp.where(x["mask"], reach, -jnp.inf), axis=1)
                drop = (Pp + b) @ d - base_drop + reach
                ok = ok & (drop <= max_droop - _MARGIN)
            if cos_min is not None:
                cos = jnp.sum(a * b, axis=-1) / jnp.maximum(a_n * safe_norm(b), 1e-300)
                ok = ok & (~has_angle | (cos <= cos_min - _MARGIN))
            return ok

        t_req = t_ext[idx]

        if max_droop is None and cos_min is None:
            t_i = t_req
        else:
            # step 0 tests the requested t; bisection steps follow only while some joint of the
            # level needs them (most levels of most frames meet the constraints as requested;
            # under vmap the loop runs while any pose needs it). One test in the loop body, not
            # two, keeps the program small (it compiles faster).
            def more(c):
                i, _, _, need = c
                return (i == 0) | ((i <= _BISECT_STEPS) & jnp.any(need))

            def body(c):
                i, lo, hi, need = c
                first = i == 0
                mid = 0.5 * (lo + hi)
                s = safe(jnp.where(first, t_req, mid))
                need = jnp.where(first, ~s & (idx < n), need)
                lo = jnp.where(first | ~s, lo, mid)
                hi = jnp.where(first | s, hi, mid)
                return i + 1, lo, hi, need

            start = (0, jnp.zeros_like(t_req), t_req, jnp.zeros(t_req.shape, dtype=bool))
            _, lo, _, need = jax.lax.while_loop(more, body, start)
            t_i = jnp.where(need, lo, t_req)
        delta = bone_rotation(v, t_i, d, fwd)
        P = P.at[idx].set(Pp + jnp.einsum("kij,kj->ki", delta, v))
        R = R.at[idx].set(delta @ Rp)
        return (P, R, t_out.at[idx].set(t_i)), None

    (P, R, t_out), _ = jax.lax.scan(level, (P0, R0, t_ext), xs)
    return t_out[:n], P[:n], R[:n]


def _soft_hinge(x, scale):
    """``scale * softplus(x / scale)``: ~0 for x << 0, ~x for x >> 0, smooth in between."""
    return scale * jax.nn.softplus(x / scale)


def constraint_residuals(
    positions: Float[ArrayLike, "joints 3"],
    skeleton,
    *,
    max_droop_cm: float | None = None,
    min_angle_deg: float | None = None,
    down: Float[ArrayLike, "3"] | None = None,
    softness_cm: float = 0.05,
    softness_deg: float = 1.0,
) -> Float[Array, " m"]:
    """Smooth penalty residuals of the constraints (for least-squares fitting).

    Residuals are soft hinges of the violation: about zero well inside the limit, growing
    linearly beyond it, differentiable everywhere (gradients finite also for straight veins).

    Parameters
    ----------
    positions : (n, 3) float
        Posed joint positions, cm (e.g. the first output of :func:`wiltfit.pose`).
    skeleton : Skeleton-like
        Anything with ``parent`` (and optionally ``vein``) arrays, e.g. a
        :class:`wiltfit.venation.Skeleton`.
    max_droop_cm : float, optional
        Largest allowed drop below the base (joint 0) along ``down``, cm.
    min_angle_deg : float, optional
        Smallest allowed included angle between adjacent bones of a vein, degrees.
    down : (3,) float, optional
        Gravity in the leaf frame; default ``(0, 0, -1)``.
    softness_cm, softness_deg : float
        Width of the soft hinge for the droop (cm) and the angle (degrees).

    Returns
    -------
    (m,) float
        ``n - 1`` droop residuals in cm (joints 1..n-1, when ``max_droop_cm`` is given), then one
        angle residual in radians per same-vein triple (when ``min_angle_deg`` is given).
    """
    max_droop_cm, min_angle_deg = _check_limits(max_droop_cm, min_angle_deg)
    P = jnp.asarray(positions)
    if P.ndim != 2 or P.shape[1] != 3:
        raise WiltfitError(f"positions must have shape (n, 3); got {P.shape}")
    parent = getattr(skeleton, "parent", None)
    if parent is None:
        raise WiltfitError("skeleton must have a parent array (e.g. a wiltfit Skeleton)")
    parent = check_tree(parent)
    if parent.shape[0] != P.shape[0]:
        raise WiltfitError(f"positions must have shape ({parent.shape[0]}, 3); got {P.shape}")
    if softness_cm <= 0 or softness_deg <= 0:
        raise WiltfitError("softness_cm and softness_deg must be > 0")
    out = []
    if max_droop_cm is not None:
        d = as_down(down).astype(P.dtype)
        drop = (P[1:] - P[0]) @ d
        out.append(_soft_hinge(drop - max_droop_cm, softness_cm))
    if min_angle_deg is not None:
        tri = angle_triples(parent, getattr(skeleton, "vein", None))
        a = P[tri[:, 0]] - P[tri[:, 1]]
        b = P[tri[:, 2]] - P[tri[:, 1]]
        # atan2 of |a x b| and a.b: finite gradients at 180 degrees, unlike arccos
        ang = jnp.arctan2(safe_norm(jnp.cross(a, b)), jnp.sum(a * b, axis=-1))
        out.append(_soft_hinge(math.radians(min_angle_deg) - ang, math.radians(softness_deg)))
    if not out:
        return jnp.zeros((0,), dtype=P.dtype)
    return jnp.concatenate(out)
