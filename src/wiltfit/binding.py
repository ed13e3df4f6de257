"""Binding ("banding", paper §5.2): which skeleton joints each mesh vertex follows.

``"nearest"`` is the paper's rule: every vertex follows the one joint nearest to it. ``"smooth"``
spreads each vertex over its few nearest joints with weights that fall smoothly to zero, which
removes the steps where bands meet. Both measure distance *inside the leaf*: shortest paths
along mesh edges (Dijkstra from each joint's vertex), so a vertex is never bound across a sinus
to a joint on another lobe. On an open, convex stretch of blade this is the straight-line
distance up to the mesh's zig-zag.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

from ._errors import WiltfitError
from .images import check_int
from .mesh import LeafMesh, edges_of

__all__ = ["Binding", "bind", "geodesic_distances", "MODES"]

MODES = ("nearest", "smooth")


@dataclass(frozen=True, eq=False)
class Binding:
    """Vertex → joint weights.

    Attributes
    ----------
    joints : (V, k) int
        Joints each vertex follows (k = 1 for ``"nearest"``).
    weights : (V, k) float
        Non-negative weights, each row summing to 1.
    mode : str
        ``"nearest"`` or ``"smooth"``.
    """

    joints: Int[np.ndarray, "V k"]
    weights: Float[np.ndarray, "V k"]
    mode: str = "nearest"

    def __post_init__(self):
        j = np.asarray(self.joints)
        w = np.asarray(self.weights, dtype=float)
        if j.ndim != 2:
            raise WiltfitError(f"binding joints must have shape (V, k); got ndim {j.ndim}")
        if w.shape != j.shape:
            raise WiltfitError(f"binding weights must have shape {j.shape}; got {w.shape}")
        if not np.issubdtype(j.dtype, np.integer):
            raise WiltfitError(f"binding joints must be integers; got dtype {j.dtype}")
        if w.size and (np.any(w < 0) or not np.allclose(w.sum(axis=1), 1.0, atol=1e-9)):
            raise WiltfitError("binding weights must be non-negative with rows summing to 1")
        j = j.astype(np.int64)
        for a in (j, w):
            a.setflags(write=False)
        object.__setattr__(self, "joints", j)
        object.__setattr__(self, "weights", w)


def geodesic_distances(mesh: LeafMesh) -> Float[np.ndarray, "n V"]:
    """Shortest-path distance along mesh edges from each joint's vertex to every vertex, cm."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    e = edges_of(mesh.faces)
    w = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    V = len(mesh.vertices)
    g = coo_matrix((w, (e[:, 0], e[:, 1])), shape=(V, V)).tocsr()
    src, inv = np.unique(mesh.joint_vertex, return_inverse=True)
    d = dijkstra(g, directed=False, indices=src)
    return d[inv]


def bind(mesh: LeafMesh, mode: str = "nearest", *, k: int = 6) -> Binding:
    """Bind every mesh vertex to skeleton joints.

    Parameters
    ----------
    mesh : LeafMesh
        The mesh, with ``joint_vertex`` giving each joint's vertex.
    mode : {"nearest", "smooth"}
        ``"nearest"``: the joint with the smallest in-leaf distance (paper §5.2).
        ``"smooth"``: the ``k`` nearest joints, weight ``(1 - d_i / d_{k+1})²`` normalised,
        where ``d_{k+1}`` is the distance to the next joint, so weights are continuous over
        the mesh.
    k : int
        Joints per vertex for ``"smooth"`` (>= 2).

    Returns
    -------
    Binding
    """
    if not isinstance(mesh, LeafMesh):
        raise WiltfitError(f"mesh must be a LeafMesh; got {type(mesh).__name__}")
    if mode not in MODES:
        raise WiltfitError(f"binding must be one of {MODES}; got {mode!r}")
    d = geodesic_distances(mesh).T  # (V, n)
    if not np.all(np.isfinite(d)):
        raise WiltfitError("mesh is not connected: some vertices cannot reach any joint")
    V, n = d.shape
    if mode == "nearest":
        j = np.argmin(d, axis=1)[:, None]
        return Binding(j, np.ones((V, 1)), "nearest")
    k = check_int(k, "k", 2)
    k = min(k, n)
    order = np.argsort(d, axis=1, kind="stable")
    j = order[:, :k]
    dk = np.take_along_axis(d, j, axis=1)
    if n > k:
        dref = np.take_along_axis(d, order[:, k : k + 1], axis=1)
    else:
        dref = dk[:, -1:] * 1.5
    dref = np.maximum(dref, 1e-12)
    w = np.clip(1.0 - dk / dref, 0.0, None) ** 2
    s = w.sum(axis=1, keepdims=True)
    w = np.where(s > 0, w / np.where(s > 0, s, 1.0), 1.0 / k)
    return Binding(j, w, "smooth")
