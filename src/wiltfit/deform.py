"""Mesh deformation (paper §6.2): vertices follow their bound joints; faces and UVs stay.

``skin`` is pure JAX (usable under ``jit``, ``vmap``, ``grad``, ``jacfwd``). A vertex bound to
joints ``j_k`` with weights ``w_k`` moves to ``Σ_k w_k (P[j_k] + R[j_k] (x - rest[j_k]))``: with
one joint (the paper's banding) it moves rigidly with that joint, keeping its distance to it.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._errors import WiltfitError

__all__ = ["skin", "edge_stretch"]


def skin(
    positions: Float[ArrayLike, "n 3"],
    rotations: Float[ArrayLike, "n 3 3"],
    rest: Float[ArrayLike, "n 3"],
    vertices: Float[ArrayLike, "V 3"],
    joints: Int[ArrayLike, "V k"],
    weights: Float[ArrayLike, "V k"],
) -> Float[Array, "V 3"]:
    """Move rest vertices with posed joints (linear blend of rigid joint motions).

    Parameters
    ----------
    positions : (n, 3) float
        Posed joint positions, cm (from :func:`wiltfit.pose`).
    rotations : (n, 3, 3) float
        Accumulated joint rotations.
    rest : (n, 3) float
        Rest joint positions, cm.
    vertices : (V, 3) float
        Rest vertex positions, cm.
    joints : (V, k) int
        Bound joints of each vertex.
    weights : (V, k) float
        Weights, rows summing to 1.

    Returns
    -------
    (V, 3) float
        Deformed vertices, cm, in the dtype of ``positions``.
    """
    P = jnp.asarray(positions)
    dt = P.dtype
    R = jnp.asarray(rotations, dtype=dt)
    X0 = jnp.asarray(rest, dtype=dt)
    X = jnp.asarray(vertices, dtype=dt)
    J = jnp.asarray(joints)
    W = jnp.asarray(weights, dtype=dt)
    if P.ndim != 2 or P.shape[-1] != 3:
        raise WiltfitError(f"positions must have shape (n, 3); got {P.shape}")
    n = P.shape[0]
    if R.shape != (n, 3, 3):
        raise WiltfitError(f"rotations must have shape ({n}, 3, 3); got {R.shape}")
    if X0.shape != (n, 3):
        raise WiltfitError(f"rest must have shape ({n}, 3); got {X0.shape}")
    if X.ndim != 2 or X.shape[1] != 3:
        raise WiltfitError(f"vertices must have shape (V, 3); got {X.shape}")
    if J.ndim != 2 or J.shape[0] != X.shape[0]:
        raise WiltfitError(f"joints must have shape ({X.shape[0]}, k); got {J.shape}")
    if W.shape != J.shape:
        raise WiltfitError(f"weights must have shape {J.shape}; got {W.shape}")
    offset = X[:, None, :] - X0[J]  # (V, k, 3)
    moved = P[J] + jnp.einsum("vkij,vkj->vki", R[J], offset)
    return jnp.einsum("vk,vki->vi", W, moved)


def edge_stretch(
    rest_vertices: Float[ArrayLike, "V 3"],
    vertices: Float[ArrayLike, "V 3"],
    faces: Int[ArrayLike, "F 3"],
) -> tuple[float, float]:
    """Edge stretch of a deformed mesh: ``(max, mean)`` over edges of ``|len' / len - 1|``.

    A measure of how far a deformation is from isometric (a leaf blade barely stretches); 0 for a
    rigid motion. NumPy, outside traced code.
    """
    import numpy as np

    from .mesh import edges_of

    X0 = np.asarray(rest_vertices, dtype=float)
    X = np.asarray(vertices, dtype=float)
    if X0.shape != X.shape or X.ndim != 2:
        raise WiltfitError(f"vertices must have shape {X0.shape}; got {X.shape}")
    e = edges_of(np.asarray(faces))
    l0 = np.linalg.norm(X0[e[:, 0]] - X0[e[:, 1]], axis=1)
    l1 = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
    s = np.abs(l1 / l0 - 1.0)
    return float(s.max()), float(s.mean())
