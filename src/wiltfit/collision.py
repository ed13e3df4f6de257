"""Self-intersection of a deformed leaf mesh, and cutting a move back to avoid it (paper §6.3).

:func:`self_intersections` finds pairs of non-adjacent triangles (sharing no vertex) that pierce
each other. Candidate pairs come from a uniform grid over the triangles' bounding boxes (each
triangle hashed into the few cells its box touches), so the cost grows with the number of
triangles, not its square; candidates are then tested exactly with a vectorised segment–triangle
test (two triangles in general position intersect iff an edge of one crosses the other).

:func:`avoid_self_intersection` takes a move from a safe per-joint ``t`` to a requested one and
returns the largest safe fraction of it, found by bisection. The joints that caused the piercing
(the joints carrying the vertices of the offending triangles, and their ancestors that moved) are
cut back first, the others keep their move; only if that cannot help is the whole move scaled.

NumPy only: this runs outside traced code, once per frame.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from jaxtyping import Float, Int

from ._errors import WiltfitError

__all__ = ["self_intersections", "has_self_intersection", "avoid_self_intersection"]

_EPS = 1e-12


def _check_mesh(vertices, faces):
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3:
        raise WiltfitError(f"vertices must have shape (V, 3); got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise WiltfitError(f"faces must have shape (F, 3); got {F.shape}")
    if not np.issubdtype(F.dtype, np.integer):
        raise WiltfitError(f"faces must be integers; got dtype {F.dtype}")
    if F.size and (F.min() < 0 or F.max() >= V.shape[0]):
        raise WiltfitError(f"faces index vertices outside [0, {V.shape[0]})")
    return V, F.astype(np.int64)


def _candidate_pairs(tri: np.ndarray) -> np.ndarray:
    """Pairs (a < b) of triangles whose bounding boxes overlap, via a uniform grid."""
    lo = tri.min(axis=1)
    hi = tri.max(axis=1)
    nf = tri.shape[0]
    if nf < 2:
        return np.zeros((0, 2), dtype=np.int64)
    # cells at least as large as the typical box: a box then touches at most 2 cells per axis
    cell = max(float(np.percentile((hi - lo).max(axis=1), 95)), 1e-9)
    c_lo = np.floor((lo - lo.min(axis=0)) / cell).astype(np.int64)
    c_hi = np.floor((hi - lo.min(axis=0)) / cell).astype(np.int64)
    span = c_hi - c_lo + 1
    # the few boxes larger than that (stretched triangles) are paired by brute force instead
    big = np.any(span > 2, axis=1)
    dims = c_hi.max(axis=0) + 1
    keys, owners = [], []
    for dx in range(2):
        for dy in range(2):
            for dz in range(2):
                off = np.array([dx, dy, dz])
                ok = np.all(off < span, axis=1) & ~big
                c = c_lo[ok] + off
                keys.append((c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2])
                owners.append(np.nonzero(ok)[0])
    keys = np.concatenate(keys)
    owners = np.concatenate(owners)
    order = np.argsort(keys, kind="stable")
    keys, owners = keys[order], owners[order]
    # every pair of entries within one cell: entry at sorted position p pairs with p+1 .. end
    new_group = np.r_[True, keys[1:] != keys[:-1]]
    group = np.cumsum(new_group) - 1
    ends = np.r_[np.nonzero(new_group)[0][1:], keys.size]
    pos = np.arange(keys.size)
    count = ends[group] - 1 - pos
    first = np.repeat(pos, count)
    step = np.arange(first.size) - np.repeat(np.cumsum(count) - count, count) + 1
    a, b = owners[first], owners[first + step]
    # a pair sharing several cells is kept only in the cell holding the low corner of the two
    # boxes' overlap, so every pair comes out once, without a sort
    home = np.floor((np.maximum(lo[a], lo[b]) - lo.min(axis=0)) / cell).astype(np.int64)
    here = keys[first]
    keep = ((home[:, 0] * dims[1] + home[:, 1]) * dims[2] + home[:, 2]) == here
    a, b = a[keep], b[keep]
    overlap = np.all((lo[a] <= hi[b]) & (lo[b] <= hi[a]), axis=1)
    pairs = [np.stack([np.minimum(a, b)[overlap], np.maximum(a, b)[overlap]], axis=1)]
    big_idx = np.nonzero(big)[0]
    for chunk in np.array_split(big_idx, max(1, big_idx.size * nf // 2_000_000 + 1)):
        if chunk.size == 0:
            continue
        hit = np.all((lo[chunk, None] <= hi[None]) & (lo[None] <= hi[chunk, None]), axis=2)
        i, j = np.nonzero(hit)
        i = chunk[i]
        keep = (i != j) & (~big[j] | (i < j))  # two big boxes: once
        pairs.append(np.stack([np.minimum(i, j)[keep], np.maximum(i, j)[keep]], axis=1))
    return np.concatenate(pairs)


def _segments_cross_triangles(p0, p1, tri) -> np.ndarray:
    """Whether segments p0→p1 cross triangles ``tri`` (Möller–Trumbore, bounded to the segment)."""
    d = p1 - p0
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    a = np.einsum("ij,ij->i", e1, h)
    scale = np.linalg.norm(d, axis=1) * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    ok = np.abs(a) > _EPS * np.maximum(scale, _EPS)  # parallel or degenerate: no crossing
    f = np.where(ok, 1.0 / np.where(ok, a, 1.0), 0.0)
    s = p0 - tri[:, 0]
    u = f * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    v = f * np.einsum("ij,ij->i", d, q)
    w = f * np.einsum("ij,ij->i", e2, q)
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (w >= 0) & (w <= 1)


def self_intersections(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> Int[np.ndarray, "k 2"]:
    """Pairs of non-adjacent triangles that pierce each other.

    Parameters
    ----------
    vertices : (V, 3) float
        Vertex positions, cm.
    faces : (F, 3) int
        Triangles.

    Returns
    -------
    (k, 2) int
        Face index pairs ``(a, b)``, ``a < b``, sharing no vertex, that intersect. Coplanar
        overlaps (measure zero for a bent leaf) are not reported.
    """
    V, F = _check_mesh(vertices, faces)
    tri = V[F]
    pairs = _candidate_pairs(tri)
    if pairs.size == 0:
        return pairs
    fa, fb = F[pairs[:, 0]], F[pairs[:, 1]]
    adjacent = np.any(fa[:, :, None] == fb[:, None, :], axis=(1, 2))
    pairs = pairs[~adjacent]
    if pairs.size == 0:
        return pairs
    A, B = tri[pairs[:, 0]], tri[pairs[:, 1]]
    hit = np.zeros(pairs.shape[0], dtype=bool)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        hit |= _segments_cross_triangles(A[:, i], A[:, j], B)
        hit |= _segments_cross_triangles(B[:, i], B[:, j], A)
    return pairs[hit]


def has_self_intersection(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> bool:
    """Whether any two non-adjacent triangles of the mesh pierce each other."""
    return bool(self_intersections(vertices, faces).shape[0])


def _ancestors(parent: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """``joints`` and every ancestor of them, as a boolean mask."""
    mask = np.zeros(parent.shape[0], dtype=bool)
    for j in np.unique(joints):
        while j >= 0 and not mask[j]:
            mask[j] = True
            j = parent[j]
    return mask


def avoid_self_intersection(
    deform: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    faces: Int[np.ndarray, "F 3"],
    t_safe: Float[np.ndarray, " n"],
    t_target: Float[np.ndarray, " n"],
    *,
    parent: Int[np.ndarray, " n"],
    vertex_joint: Int[np.ndarray, " V"],
    steps: int = 10,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """The largest safe part of the move from ``t_safe`` to ``t_target``.

    Parameters
    ----------
    deform : callable
        ``deform(t) -> (t_used, vertices)``: poses the leaf for per-joint ``t`` (applying any hard
        constraints, hence ``t_used``) and returns its mesh vertices ``(V, 3)``.
    faces : (F, 3) int
        Triangles of the mesh.
    t_safe : (n,) float
        A per-joint ``t`` whose mesh is known to be free of self-intersection (the last frame).
    t_target : (n,) float
        The requested ``t``.
    parent : (n,) int
        Skeleton tree, to find the ancestors of the offending joints.
    vertex_joint : (V,) int
        The joint each vertex mostly follows (its largest binding weight).
    steps : int
        Bisection steps; the move is resolved to ``2**-steps`` of its length.

    Returns
    -------
    t : (n,) float
        The corrected ``t`` (as returned by ``deform``).
    vertices : (V, 3) float
        Its mesh, free of self-intersection.
    cut : bool
        Whether the move had to be cut back.
    """
    faces = np.asarray(faces)
    t_safe = np.asarray(t_safe, dtype=float)
    t_target = np.asarray(t_target, dtype=float)
    if t_target.shape != t_safe.shape or t_safe.ndim != 1:
        raise WiltfitError(
            f"t_safe and t_target must have the same shape (n,); got {t_safe.shape}, {t_target.shape}"
        )
    t_used, verts = deform(t_target)
    hits = self_intersections(verts, faces)
    if hits.shape[0] == 0:
        return np.asarray(t_used), np.asarray(verts), False
    parent = np.asarray(parent)
    vertex_joint = np.asarray(vertex_joint)
    culprits = _ancestors(parent, vertex_joint[faces[hits].ravel()]) & (t_target != t_safe)
    t_safe_used, v_safe = deform(t_safe)
    for mask in (culprits, np.ones_like(culprits)):
        if not mask.any():
            continue
        move = np.where(mask, t_target - t_safe, 0.0)
        base = np.where(mask, t_safe, t_target)
        lo, hi = 0.0, 1.0
        best = None
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            tu, v = deform(base + mid * move)
            if has_self_intersection(v, faces):
                hi = mid
            else:
                lo, best = mid, (tu, v)
        if best is None:  # try the move's start itself (only the culprits held back)
            tu, v = deform(base)
            if not has_self_intersection(v, faces):
                best = (tu, v)
        if best is not None:
            return np.asarray(best[0]), np.asarray(best[1]), True
    return np.asarray(t_safe_used), np.asarray(v_safe), True
