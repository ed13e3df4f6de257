"""Wilting schedules (paper §7): the ``t`` of every joint as a function of time.

The paper wilts its cucumber plant "from the boundary to the root of the leaf", the upper leaves
"start wilting later than the lower leaves do", and "the speed of wilting can be adjusted". Here
animation time ``τ`` runs from 0 (first frame) to 1 (last frame). Joint ``i`` of leaf ``k`` starts
to move at

    onset_i = leaf_lag * rank_k + spread * (1 - r_i),

where ``r_i`` is the joint's relative position between the root (0) and the farthest tip below
it (1) — so every vein tip starts first and the base last — and ``rank_k`` is the leaf's rank
from the bottom of the plant (0 for the lowest). It then rises smoothly (smoothstep) from 0 to
``t_final`` over a ramp of length ``(1 - max onset) / speed``: at ``speed = 1`` the last joint
arrives exactly at the last frame, at ``speed = 2`` twice as early. ``t`` never decreases.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from jaxtyping import Float, Int

from ._errors import WiltfitError
from .kinematics import check_tree

__all__ = ["relative_position", "wilting_schedule", "plant_schedule"]


def relative_position(
    rest: Float[np.ndarray, "n 3"], parent: Int[np.ndarray, " n"]
) -> Float[np.ndarray, " n"]:
    """Each joint's place between the root (0) and the farthest tip it carries (1).

    ``r_i = a_i / (a_i + b_i)`` with ``a_i`` the path length from the root to joint ``i`` along
    the bones and ``b_i`` the longest path from ``i`` down to a tip. Every tip has ``r = 1``.
    """
    rest = np.asarray(rest, dtype=float)
    parent = check_tree(parent)
    if rest.ndim != 2 or rest.shape != (parent.shape[0], 3):
        raise WiltfitError(f"rest must have shape ({parent.shape[0]}, 3); got {rest.shape}")
    n = parent.shape[0]
    bone = np.zeros(n)
    bone[1:] = np.linalg.norm(rest[1:] - rest[parent[1:]], axis=1)
    a = np.zeros(n)
    for i in range(1, n):
        a[i] = a[parent[i]] + bone[i]
    b = np.zeros(n)
    for i in range(n - 1, 0, -1):
        b[parent[i]] = max(b[parent[i]], b[i] + bone[i])
    total = a + b
    return np.where(total > 0, a / np.where(total > 0, total, 1.0), 0.0)


def _check(n_frames, speed, t_final, spread, leaf_lag=0.0):
    if not isinstance(n_frames, (int, np.integer)) or isinstance(n_frames, bool) or n_frames < 2:
        raise WiltfitError(f"n_frames must be an integer >= 2; got {n_frames!r}")
    if not (np.isfinite(speed) and speed > 0):
        raise WiltfitError(f"speed must be > 0; got {speed}")
    if not (np.isfinite(t_final) and 0.0 <= t_final <= 1.0):
        raise WiltfitError(f"t_final must lie in [0, 1]; got {t_final}")
    if not (0.0 <= spread < 1.0):
        raise WiltfitError(f"spread must lie in [0, 1); got {spread}")
    if not (leaf_lag >= 0.0):
        raise WiltfitError(f"leaf_lag must be >= 0; got {leaf_lag}")


def _ramp(onset: np.ndarray, n_frames: int, speed: float, t_final: float) -> np.ndarray:
    last = float(onset.max()) if onset.size else 0.0
    if last >= 1.0:
        raise WiltfitError(
            f"the last joint would start at animation time {last:.2f} >= 1: lower spread or leaf_lag"
        )
    tau = np.linspace(0.0, 1.0, n_frames)[:, None]
    x = np.clip((tau - onset[None, :]) * speed / (1.0 - last), 0.0, 1.0)
    return t_final * x * x * (3.0 - 2.0 * x)


def wilting_schedule(
    rest: Float[np.ndarray, "joints 3"],
    parent: Int[np.ndarray, " joints"],
    n_frames: int,
    *,
    speed: float = 1.0,
    t_final: float = 0.6,
    spread: float = 0.5,
) -> Float[np.ndarray, "frames joints"]:
    """``t`` of every joint of one leaf at each frame, tips first.

    Parameters
    ----------
    rest : (n, 3) float
        Joint rest positions, cm.
    parent : (n,) int
        Skeleton tree.
    n_frames : int
        Number of frames (>= 2); frame 0 is the rest pose.
    speed : float
        Wilting speed; 1 lets the base joint arrive at ``t_final`` on the last frame.
    t_final : float
        Final ``t`` of every joint, in [0, 1].
    spread : float
        Delay, in animation time [0, 1), between the tips starting and the root starting.

    Returns
    -------
    (frames, n) float
        Non-decreasing in time; ``t[:, 0]`` (the root) is unused by :func:`wiltfit.pose`.
    """
    _check(n_frames, speed, t_final, spread)
    r = relative_position(rest, parent)
    return _ramp(spread * (1.0 - r), int(n_frames), float(speed), float(t_final))


def plant_schedule(
    leaves: Sequence,
    n_frames: int,
    *,
    heights: Sequence[float] | None = None,
    speed: float = 1.0,
    t_final: float = 0.6,
    spread: float = 0.4,
    leaf_lag: float = 0.15,
) -> Float[np.ndarray, "frames joints"]:
    """``t`` of every joint of every leaf of a plant, lower leaves first.

    Parameters
    ----------
    leaves : sequence
        Leaf instances with ``rest`` and ``parent`` (e.g. :class:`wiltfit.plant.LeafInstance`,
        or a :class:`wiltfit.plant.Plant`'s ``leaves``).
    n_frames : int
        Number of frames (>= 2).
    heights : sequence of float, optional
        Height of each leaf's attachment on the stem, cm; by default each leaf's
        ``position[2]``. The lowest leaf starts first; equal heights start together.
    speed, t_final, spread : float
        As in :func:`wilting_schedule`.
    leaf_lag : float
        Delay in animation time between one leaf and the next one up.

    Returns
    -------
    (frames, total joints) float
        The leaves' joints concatenated in order.
    """
    leaves = list(leaves)
    if not leaves:
        raise WiltfitError("leaves must not be empty")
    _check(n_frames, speed, t_final, spread, leaf_lag)
    if heights is None:
        heights = [float(np.asarray(leaf.position)[2]) for leaf in leaves]
    heights = np.asarray(heights, dtype=float)
    if heights.shape != (len(leaves),):
        raise WiltfitError(f"heights must have shape ({len(leaves)},); got {heights.shape}")
    rank = np.unique(heights, return_inverse=True)[1]
    onsets = [
        leaf_lag * rank[k] + spread * (1.0 - relative_position(leaf.rest, leaf.parent))
        for k, leaf in enumerate(leaves)
    ]
    return _ramp(np.concatenate(onsets), int(n_frames), float(speed), float(t_final))
