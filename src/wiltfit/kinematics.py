"""Venation-skeleton kinematics: eq. (1) of Lu, Zhao & Guo (2009), in JAX.

Each joint of the skeleton is rotated toward "down" by the paper's parametric equation

    V(t) = k(t) (v + t (V_N - v)),   k(t) = |v| / |v + t (V_N - v)|,

where ``v`` is the joint's current bone (from its parent, after the parent has moved) and
``V_N = |v| d`` points straight down. Children inherit their parent's displacement and rotation,
so joints are processed root to tip. Everything here is pure JAX: usable under ``jit``, ``vmap``,
``grad`` and ``jacfwd``.

Coordinates are centimetres in the leaf frame (+Z up, base at the origin, midvein along +X).
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._errors import WiltfitError

__all__ = ["pose", "bone_rotation", "depth_levels", "check_tree", "as_down", "safe_norm"]

# Bones within this much of straight "up" (in 1 + cos(angle to down)) blend eq. (1) into a
# uniform-angle interpolation, so the motion stays continuous where eq. (1) passes through zero
# (at t = 1/2 for a bone pointing exactly up). 1e-3 is about 2.6 degrees from vertical; the blend
# is complete at half that.
_UP_BLEND = 1e-3
_TINY = 1e-12


def safe_norm(x: Float[Array, "... 3"], axis: int = -1) -> Float[Array, "..."]:
    """|x| whose gradient is finite (zero) at x = 0."""
    sq = jnp.sum(x * x, axis=axis)
    positive = sq > _TINY
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def _skew(k: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    z = jnp.zeros_like(k[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -k[..., 2], k[..., 1]], -1),
            jnp.stack([k[..., 2], z, -k[..., 0]], -1),
            jnp.stack([-k[..., 1], k[..., 0], z], -1),
        ],
        -2,
    )


def _rodrigues(axis: Float[Array, "... 3"], angle: Float[Array, "..."]) -> Float[Array, "... 3 3"]:
    """Rotation matrix about a unit axis by an angle (radians)."""
    K = _skew(axis)
    eye = jnp.eye(3, dtype=axis.dtype)
    s = jnp.sin(angle)[..., None, None]
    c = jnp.cos(angle)[..., None, None]
    return eye + s * K + (1.0 - c) * (K @ K)


def bone_rotation(
    v: Float[Array, "... 3"],
    t: Float[Array, "..."],
    down: Float[Array, "3"],
    forward: Float[Array, "... 3"],
) -> Float[Array, "... 3 3"]:
    """The rotation Δ that takes bone ``v`` to eq. (1)'s ``V(t)``.

    Δ turns ``v`` about the axis perpendicular to ``v`` and ``down`` by the angle that eq. (1)
    sweeps at ``t``: ``θ(t) = atan2(t sin α, (1 - t) + t cos α)`` with α the angle from ``v`` to
    ``down`` (for unit vectors of equal length, ``normalize((1-t) v + t V_N)`` lies at that angle).
    Bones within ~2.6° of straight up use ``θ = α t`` instead, blended smoothly, and turn toward
    ``forward`` (the parent's +X), because there the plane of eq. (1) is undefined.

    Parameters
    ----------
    v : (..., 3) float
        Current bone vectors, non-zero.
    t : (...,) float
        Wilting parameters; 0 is no motion, 1 points the bone along ``down``.
    down : (3,) float
        Unit vector of gravity in the same frame.
    forward : (..., 3) float
        Fallback direction to fall toward when ``v`` points straight up.
    """
    u = v / safe_norm(v)[..., None]
    cos_a = jnp.clip(u @ down, -1.0, 1.0)
    cross = jnp.cross(u, down)  # rotation axis, |cross| = sin(alpha)
    sin_a = safe_norm(cross)
    alpha = jnp.arctan2(sin_a, cos_a)

    q = 1.0 + cos_a  # 0 for a bone straight up
    s = jnp.clip((2.0 * _UP_BLEND - q) / _UP_BLEND, 0.0, 1.0)
    w = s * s * (3.0 - 2.0 * s)  # smoothstep: 1 near straight up, 0 beyond 2 * _UP_BLEND
    # eq. (1)'s angle; evaluated only off vertical, where atan2's arguments never both vanish
    # (a NaN there would leak into gradients even with zero weight).
    off = w < 1.0
    num = jnp.where(off, t * sin_a, 0.0)
    den = jnp.where(off, (1.0 - t) + t * cos_a, 1.0)
    theta_eq1 = jnp.arctan2(num, den)
    theta_lin = alpha * t
    theta = (1.0 - w) * theta_eq1 + w * theta_lin

    # Axis: u x down where defined; near vertical, the axis that tips u toward `forward`.
    fb = jnp.cross(forward, down)
    fb_n = safe_norm(fb)
    # If `forward` itself is vertical, any horizontal axis will do.
    alt = jnp.cross(jnp.where(jnp.abs(down[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0])), down)
    alt = alt / safe_norm(alt)
    fb = jnp.where((fb_n > 1e-6)[..., None], fb / jnp.where(fb_n > 1e-6, fb_n, 1.0)[..., None], alt)
    # Off vertical the bone falls the way it already leans; exactly vertical, toward `forward`.
    good = sin_a > 0.0
    axis = jnp.where(good[..., None], cross / jnp.where(good, sin_a, 1.0)[..., None], fb)
    return _rodrigues(axis, theta)


def check_tree(parent: ArrayLike) -> np.ndarray:
    """Validate a parent array (root first, topological order) and return it as int numpy.

    Raises
    ------
    WiltfitError
        If ``parent[0] != -1`` or some ``parent[i]`` is not in ``[0, i)``.
    """
    p = np.asarray(parent)
    if p.ndim != 1 or p.shape[0] < 1:
        raise WiltfitError(f"parent must have shape (n,) with n >= 1; got {p.shape}")
    if not np.issubdtype(p.dtype, np.integer):
        raise WiltfitError(f"parent must be integers; got dtype {p.dtype}")
    if p[0] != -1:
        raise WiltfitError(f"parent[0] must be -1 (the root); got {p[0]}")
    idx = np.arange(p.shape[0])
    bad = np.nonzero((p[1:] < 0) | (p[1:] >= idx[1:]))[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise WiltfitError(
            f"parent must list joints root to tip (0 <= parent[i] < i); parent[{i}] = {p[i]}"
        )
    return p.astype(np.int64)


def depth_levels(parent: np.ndarray) -> list[np.ndarray]:
    """Joints grouped by depth below the root (level 0 is the root itself)."""
    depth = np.zeros(parent.shape[0], dtype=np.int64)
    for i in range(1, parent.shape[0]):
        depth[i] = depth[parent[i]] + 1
    return [np.nonzero(depth == d)[0] for d in range(int(depth.max()) + 1)]


def as_down(down) -> Float[Array, "3"]:
    """The unit "down" direction: ``down`` normalised, or -Z when ``None``."""
    if down is None:
        return jnp.array([0.0, 0.0, -1.0])
    d = jnp.asarray(down, dtype=float)
    if d.shape != (3,):
        raise WiltfitError(f"down must have shape (3,); got {d.shape}")
    return d / jnp.linalg.norm(d)


def pose(
    rest: Float[ArrayLike, "joints 3"],
    parent: Int[ArrayLike, " joints"],
    t: Float[ArrayLike, " joints"],
    *,
    down: Float[ArrayLike, "3"] | None = None,
) -> tuple[Float[Array, "joints 3"], Float[Array, "joints 3 3"]]:
    """Pose a venation skeleton by eq. (1): every joint turned toward down by its own ``t``.

    For joint ``i`` with parent ``p``: ``v = R[p] @ (rest[i] - rest[p])``, ``V_N = -|v| ẑ``,
    ``V(t_i) = k(t_i) (v + t_i (V_N - v))``; ``P[i] = P[p] + V(t_i)`` and ``R[i] = Δ_i R[p]`` where
    ``Δ_i`` is the rotation about the axis ⟂ to ``v`` and ``V_N`` that takes ``v`` to ``V(t_i)``.
    Joints are processed root to tip, so every child inherits its parent's displacement and
    rotation. Bone lengths are preserved exactly; ``t = 0`` is the identity; ``t = 1`` points the
    bone straight down. ``t[0]`` (the root) is unused.

    Parameters
    ----------
    rest : (n, 3) float
        Rest positions of the joints, cm, leaf frame.
    parent : (n,) int
        ``parent[0] == -1`` and ``0 <= parent[i] < i``. A concrete (NumPy) array gives the fastest
        code: joints at the same depth are then posed together.
    t : (n,) float
        Per-joint wilting parameter, normally in [0, 1].
    down : (3,) float, optional
        Direction of gravity in the leaf frame; default ``(0, 0, -1)``. A leaf inclined in a
        plant or a photo passes the world's down expressed in its own frame.

    Returns
    -------
    positions : (n, 3) float
        Posed joint positions, cm.
    rotations : (n, 3, 3) float
        Accumulated rotation of each joint; a point rigidly attached to joint ``i`` at rest
        offset ``x - rest[i]`` moves to ``positions[i] + rotations[i] @ (x - rest[i])``.

    Examples
    --------
    >>> import numpy as np, wiltfit
    >>> rest = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    >>> P, R = wiltfit.pose(rest, np.array([-1, 0, 1]), np.array([0.0, 1.0, 0.0]))
    >>> np.round(np.asarray(P), 6).tolist()
    [[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, -2.0]]
    """
    rest = jnp.asarray(rest)
    if not jnp.issubdtype(rest.dtype, jnp.floating):
        rest = rest.astype(float)
    t = jnp.asarray(t, dtype=rest.dtype)
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise WiltfitError(f"rest must have shape (n, 3); got {rest.shape}")
    n = rest.shape[0]
    if t.shape != (n,):
        raise WiltfitError(f"t must have shape ({n},); got {t.shape}")
    d = as_down(down).astype(rest.dtype)

    try:
        parent_np = np.asarray(parent)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        parent_np = None
    if parent_np is not None:
        parent_np = check_tree(parent_np)
        if parent_np.shape[0] != n:
            raise WiltfitError(f"parent must have shape ({n},); got {parent_np.shape}")
        return _pose_levels(rest, parent_np, t, d)
    parent = jnp.asarray(parent)
    if parent.shape != (n,):
        raise WiltfitError(f"parent must have shape ({n},); got {parent.shape}")
    return _pose_scan(rest, parent, t, d)


def _pose_levels(rest, parent: np.ndarray, t, d):
    """Pose with a static tree: all joints of one depth at once."""
    n = rest.shape[0]
    P = jnp.zeros_like(rest).at[0].set(rest[0])
    R = jnp.broadcast_to(jnp.eye(3, dtype=rest.dtype), (n, 3, 3))
    x_axis = jnp.array([1.0, 0.0, 0.0], dtype=rest.dtype)
    for idx in depth_levels(parent)[1:]:
        par = parent[idx]
        Rp = R[par]
        v = jnp.einsum("kij,kj->ki", Rp, rest[idx] - rest[par])
        delta = bone_rotation(v, t[idx], d, Rp @ x_axis)
        P = P.at[idx].set(P[par] + jnp.einsum("kij,kj->ki", delta, v))
        R = R.at[idx].set(delta @ Rp)
    return P, R


def _pose_scan_plain(rest, parent, t, d):
    """Pose with a traced tree: one joint per step, in index order."""
    n = rest.shape[0]
    x_axis = jnp.array([1.0, 0.0, 0.0], dtype=rest.dtype)

    def step(carry, i):
        P, R = carry
        p = parent[i]
        Rp = R[p]
        v = Rp @ (rest[i] - rest[p])
        delta = bone_rotation(v, t[i], d, Rp @ x_axis)
        P = P.at[i].set(P[p] + delta @ v)
        R = R.at[i].set(delta @ Rp)
        return (P, R), None

    P0 = jnp.zeros_like(rest).at[0].set(rest[0])
    R0 = jnp.broadcast_to(jnp.eye(3, dtype=rest.dtype), (n, 3, 3))
    (P, R), _ = jax.lax.scan(step, (P0, R0), jnp.arange(1, n))
    return P, R


@jax.custom_jvp
def _pose_scan(rest, parent, t, d):
    """:func:`_pose_scan_plain`, differentiated through its Jacobian in ``t`` and ``d``.

    A fit pushes one tangent per parameter (pose, offsets, profile coefficients and every
    joint's correction) through the pose; the scan, a small step per joint, costs about the
    same per tangent. Its Jacobian in ``t`` and ``d`` alone (``n + 3`` tangents) is computed
    once instead, and every tangent is then a matrix product: the same derivatives, and the
    fit's solve program (32 joints) compiles in 25-27 s instead of 29-35 s (three runs) and
    runs a few percent faster."""
    return _pose_scan_plain(rest, parent, t, d)


def _pose_scan_jvp(primals, tangents):
    from jax.custom_derivatives import SymbolicZero

    rest, parent, t, d = primals
    d_rest, _, dt, dd = tangents
    wrt = [(k, x) for k, x in ((0, dt), (1, dd)) if not isinstance(x, SymbolicZero)]
    if wrt:

        def f(*a):  # the pose, and the pose again as the primal (one pass for both)
            o = _pose_scan_plain(rest, parent, *a)
            return o, o

        jac, out = jax.jacfwd(f, argnums=tuple(k for k, _ in wrt), has_aux=True)(t, d)
        tan = [sum(jnp.tensordot(j, x, axes=x.ndim) for (_, x), j in zip(wrt, jo)) for jo in jac]
    else:
        out = _pose_scan_plain(rest, parent, t, d)
        tan = [jnp.zeros_like(x) for x in out]
    if not isinstance(d_rest, SymbolicZero):  # the rest joints: data in a fit, pushed forward when not
        _, tr = jax.jvp(lambda r: _pose_scan_plain(r, parent, t, d), (rest,), (d_rest,))
        tan = [a + b for a, b in zip(tan, tr)]
    return out, tuple(tan)


_pose_scan.defjvp(_pose_scan_jvp, symbolic_zeros=True)
