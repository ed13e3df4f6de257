"""Self-intersection of a deformed leaf mesh, and cutting a move back to avoid it (paper §6.3).

Detection. :func:`self_intersections` finds pairs of non-adjacent triangles (sharing no vertex)
that pierce each other. :class:`MeshCheck` does the same for one mesh in many poses, with what can
be prepared once done once:

* candidate pairs come from a uniform grid over the triangles' bounding boxes, fully vectorised
  (each box hashed into every cell it touches, every pair reported once, in the cell holding the
  low corner of the two boxes' overlap). The longest slivers — the stretched triangles where two
  bands of a nearest-joint binding meet — are cut into pieces along their longest edge first, so
  that no box covers many cells. Poses close to each other (consecutive frames) share one grid;
* pairs that can never pierce are dropped before any geometry: pairs sharing a vertex; pairs of
  different parts (the leaves of a plant are one mesh whose parts are checked each on its own);
  and, when the binding is known, pairs moving as one rigid body — both triangles carried by
  joints that turn together (one joint, or a chain whose ``t`` is 0, since ``t = 0`` moves a joint
  rigidly with its parent; a rigid body keeps its rest shape, checked once to be clean) — and
  pairs of triangles that did not move since a pose known to be safe;
* the exact test: two triangles intersect iff an edge of one crosses the other (vectorised
  segment–triangle tests, Möller–Trumbore bounded to the segment, both directions), after a
  plane-side rejection of pairs clearly apart;
* :meth:`MeshCheck.pierce` tests given pairs only: a pose near one known to pierce usually
  pierces through the same pairs, which proves it unsafe at almost no cost.

Avoidance. :func:`avoid_self_intersection` takes a move from a safe per-joint ``t`` to a requested
one and returns the largest safe fraction of it on a dyadic grid. The joints that caused the
piercing (the joints carrying the vertices of the offending triangles, and their ancestors that
moved, :func:`culprit_joints`) are cut back first, the others keep their move; only if that cannot
help is the whole move scaled. The search is :class:`CutBack`, which gives a bisection's answer
with fewer poses, named one at a time, so that a caller can evaluate several at once
(:func:`wiltfit.animate.wilt` batches them over leaves and guesses ahead from the last frame).

NumPy only: this runs outside traced code.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from jaxtyping import Float, Int

from ._errors import WiltfitError

__all__ = [
    "self_intersections",
    "has_self_intersection",
    "avoid_self_intersection",
    "MeshCheck",
    "CutBack",
    "culprit_joints",
    "ancestors",
]

_EPS = 1e-12
# Plane-side rejection margin, relative to the mesh's size: far beyond rounding, so that it only
# rejects pairs the exact edge test would find apart too.
_SIDE_MARGIN = 1e-7
# Above this many triangles the table of vertex-sharing pairs is not kept as a dense matrix.
_DENSE_LIMIT = 6000
# Grid cells are _CELL times the median triangle size; triangles longer than _PIECE cells are cut
# into pieces first; a box still wider than _BIG cells (a triangle that moved far between the
# poses checked together) is paired by brute force.
_CELL = 2.0
_PIECE = 4.0
_BIG = 6.0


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


# ----------------------------------------------------------------------------- broad phase


def _grid_pairs(
    lo: np.ndarray,
    hi: np.ndarray,
    cell: float,
    *,
    keep: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    active: np.ndarray | None = None,
    group: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i, j)``, ``i != j``, of overlapping closed boxes, each pair once.

    Every box is hashed into every grid cell it touches; a pair sharing several cells is kept only
    in the cell holding the low corner of the two boxes' overlap. The caller keeps boxes small
    against ``cell`` (a box spanning ``s`` cells per axis costs ``s³`` entries). ``keep(i, j)``
    filters the raw pairs of a cell before any geometry; with ``active`` only pairs with at least
    one active box are returned (cells holding no active box are skipped at once); boxes of
    different ``group`` never pair (each group has its own grid).
    """
    n = lo.shape[0]
    empty = np.zeros(0, dtype=np.int64)
    if n < 2:
        return empty, empty
    origin = lo.min(axis=0)
    inv = 1.0 / cell
    c_lo = np.floor((lo - origin) * inv).astype(np.int64)
    c_hi = np.floor((hi - origin) * inv).astype(np.int64)
    span = c_hi - c_lo + 1
    count = span[:, 0] * span[:, 1] * span[:, 2]
    dims = c_hi.max(axis=0) + 1
    box = np.repeat(np.arange(n), count)
    local = np.arange(box.size) - np.repeat(np.cumsum(count) - count, count)
    sp = span[box]
    ix = local % sp[:, 0]
    rest = local // sp[:, 0]
    cl = c_lo[box]
    key = ((cl[:, 0] + ix) * dims[1] + cl[:, 1] + rest % sp[:, 1]) * dims[2] + cl[:, 2] + rest // sp[:, 1]
    cells = int(dims[0] * dims[1] * dims[2])
    if group is not None:
        key = key + group[box] * cells
    order = np.argsort(key)
    key, box = key[order], box[order]
    new = np.empty(key.size, dtype=bool)
    new[0] = True
    np.not_equal(key[1:], key[:-1], out=new[1:])
    if active is not None:  # drop the cells without an active box
        start = np.flatnonzero(new)
        live = np.maximum.reduceat(active[box], start)
        sel = np.repeat(live, np.diff(np.append(start, key.size)))
        key, box = key[sel], box[sel]
        if key.size < 2:
            return empty, empty
        new = np.empty(key.size, dtype=bool)
        new[0] = True
        np.not_equal(key[1:], key[:-1], out=new[1:])
    start = np.flatnonzero(new)
    end = np.append(start[1:], key.size)
    pos = np.arange(key.size)
    after = end[np.cumsum(new) - 1] - 1 - pos  # entries after this one in its cell
    first = np.repeat(pos, after)
    second = first + np.arange(first.size) - np.repeat(np.cumsum(after) - after, after) + 1
    i, j = box[first], box[second]
    sel = None
    if active is not None:
        sel = active[i] | active[j]
    if keep is not None:
        sel = keep(i, j) if sel is None else sel & keep(i, j)
    if sel is not None:
        i, j, first = i[sel], j[sel], first[sel]
    # keep a pair only in the cell of its overlap's low corner: floor is monotone, so that cell
    # is, axis by axis, the larger of the two boxes' low cells
    cx, cy, cz = c_lo[:, 0], c_lo[:, 1], c_lo[:, 2]
    code = (np.maximum(cx[i], cx[j]) * dims[1] + np.maximum(cy[i], cy[j])) * dims[2] \
        + np.maximum(cz[i], cz[j])
    if group is not None:
        code = code + group[i] * cells
    home = code == key[first]
    i, j = i[home], j[home]
    overlap = np.ones(i.size, dtype=bool)
    for d in range(3):  # axis by axis: reductions over an axis of 3 are slow
        lo_d, hi_d = lo[:, d], hi[:, d]
        overlap &= (lo_d[i] <= hi_d[j]) & (lo_d[j] <= hi_d[i])
    return i[overlap], j[overlap]


def _brute_pairs(lo, hi, idx, others_lo, others_hi) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(idx[k], j)`` of boxes ``idx`` overlapping boxes ``others``, in chunks."""
    out_i, out_j = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)]
    n = others_lo.shape[0]
    for chunk in np.array_split(idx, max(1, idx.size * n // 2_000_000 + 1)):
        if chunk.size == 0:
            continue
        hit = np.ones((chunk.size, n), dtype=bool)
        for d in range(3):
            hit &= (lo[chunk, d, None] <= others_hi[None, :, d]) & (others_lo[None, :, d] <= hi[chunk, d, None])
        a, b = np.nonzero(hit)
        out_i.append(chunk[a])
        out_j.append(b)
    return np.concatenate(out_i), np.concatenate(out_j)


def _candidate_pairs(tri: np.ndarray) -> np.ndarray:
    """Pairs (a < b) of triangles ``tri (n, 3, 3)`` whose bounding boxes overlap, each once."""
    lo = tri.min(axis=1)
    hi = tri.max(axis=1)
    if tri.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.int64)
    cell = max(float(np.median((hi - lo).max(axis=1))), float((hi.max(0) - lo.min(0)).max()) / 2048.0, 1e-9)
    # the few boxes much larger than a cell (stretched triangles) are paired by brute force
    big = ((hi - lo) > 3.0 * cell).any(axis=1)
    small = np.flatnonzero(~big)
    i, j = _grid_pairs(lo[small], hi[small], cell)
    pairs = [np.stack([small[np.minimum(i, j)], small[np.maximum(i, j)]], axis=1)]
    a, b = _brute_pairs(lo, hi, np.flatnonzero(big), lo, hi)
    keep = (a != b) & (~big[b] | (a < b))  # two big boxes: once
    pairs.append(np.stack([np.minimum(a, b)[keep], np.maximum(a, b)[keep]], axis=1))
    return np.concatenate(pairs)


def _pieces(tri: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """Cut triangles ``tri (n, s, 3, 3)`` (``s`` poses each) into pieces no longer than ``limit``.

    Pieces are halved across their longest edge (measured over the poses) until every side is at
    most ``limit``; a piece is the same sub-triangle (fixed barycentric corners) in every pose, so
    that the pieces of a triangle cover it in each pose. Returns the pieces ``(m, s, 3, 3)`` and
    the triangle each comes from.
    """
    owner = np.arange(tri.shape[0])
    done_t, done_o = [], []
    for _ in range(12):  # 2^12 pieces at most per triangle
        edge = np.stack([tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 1],
                         tri[:, :, 0] - tri[:, :, 2]], axis=2)  # (n, s, 3 edges, 3)
        length = np.sqrt((edge * edge).sum(axis=3)).max(axis=1)  # (n, 3)
        split = length.max(axis=1) > limit
        done_t.append(tri[~split])
        done_o.append(owner[~split])
        tri, owner, k = tri[split], owner[split], length[split].argmax(axis=1)
        if tri.shape[0] == 0:
            break
        # corners (k, k+1, k+2), the longest edge from k to k+1: halve it at its midpoint m
        r = np.arange(tri.shape[0])
        a, b, c = tri[r, :, k], tri[r, :, (k + 1) % 3], tri[r, :, (k + 2) % 3]
        m = 0.5 * (a + b)
        tri = np.concatenate([np.stack([a, m, c], axis=2), np.stack([m, b, c], axis=2)])
        owner = np.concatenate([owner, owner])
    done_t.append(tri)
    done_o.append(owner)
    return np.concatenate(done_t), np.concatenate(done_o)


# ----------------------------------------------------------------------------- exact test


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of ``(..., 3)`` arrays, without its per-call overhead."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _segments_cross_triangles(p0, p1, tri) -> np.ndarray:
    """Whether segments p0→p1 cross triangles ``tri`` (Möller–Trumbore, bounded to the segment).

    Written operation for operation as it always was, so that touching pairs (an edge through
    an edge: barycentric 0 up to rounding) get the same answer as before.
    """
    d = p1 - p0
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    h = _cross(d, e2)
    a = np.einsum("ij,ij->i", e1, h)
    scale = np.linalg.norm(d, axis=1) * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    ok = np.abs(a) > _EPS * np.maximum(scale, _EPS)  # parallel or degenerate: no crossing
    f = np.where(ok, 1.0 / np.where(ok, a, 1.0), 0.0)
    s = p0 - tri[:, 0]
    u = f * np.einsum("ij,ij->i", s, h)
    q = _cross(s, e1)
    v = f * np.einsum("ij,ij->i", d, q)
    w = f * np.einsum("ij,ij->i", e2, q)
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (w >= 0) & (w <= 1)


def _one_side(A: np.ndarray, B: np.ndarray, margin: float) -> np.ndarray:
    """Whether all of B's vertices lie strictly (by ``margin`` cm) on one side of A's plane."""
    n = _cross(A[:, 1] - A[:, 0], A[:, 2] - A[:, 0])
    tol = margin * np.sqrt(_dot(n, n))
    s0, s1, s2 = (_dot(B[:, k] - A[:, 0], n) for k in range(3))
    return ((s0 > tol) & (s1 > tol) & (s2 > tol)) | ((s0 < -tol) & (s1 < -tol) & (s2 < -tol))


def _pierce(A: np.ndarray, B: np.ndarray, margin: float) -> np.ndarray:
    """Whether triangles ``A[k]`` and ``B[k]`` (``(n, 3, 3)``) intersect (an edge crosses)."""
    hit = np.zeros(A.shape[0], dtype=bool)
    near = slice(None)
    if A.shape[0] > 256:  # on few pairs the rejection costs more calls than it saves
        near = ~(_one_side(A, B, margin) | _one_side(B, A, margin))
        if not near.any():
            return hit
        A, B = A[near], B[near]
    m = A.shape[0]
    if m == 0:
        return hit
    # the six edge tests at once: A's edges against B, then B's against A
    p0 = np.concatenate([A[:, 0], A[:, 1], A[:, 2], B[:, 0], B[:, 1], B[:, 2]])
    p1 = np.concatenate([A[:, 1], A[:, 2], A[:, 0], B[:, 1], B[:, 2], B[:, 0]])
    tri = np.concatenate([B, B, B, A, A, A])
    hit[near] = _segments_cross_triangles(p0, p1, tri).reshape(6, m).any(axis=0)
    return hit


# ----------------------------------------------------------------------------- mesh check


class MeshCheck:
    """Exact self-intersection tests of one triangle mesh (fixed faces) in many poses.

    Parameters
    ----------
    faces : (F, 3) int
        Triangles.
    n_vertices : int, optional
        Number of vertices (default: ``faces.max() + 1``).
    joints, weights : (V, k) int, (V, k) float, optional
        The binding of the vertices to skeleton joints (as in :func:`wiltfit.deform.skin`). With
        ``parent`` it lets the check skip pairs of triangles that move as one rigid body (see
        :meth:`bodies`) or that did not move since a pose known to be safe (:meth:`changed`).
    parent : (n,) int, optional
        The skeleton (``parent[i] < i``; -1 for a root: a forest, e.g. all leaves of a plant).
    rest : (V, 3) float, optional
        The rest mesh; rigid bodies are skipped only if it is given and free of
        self-intersection (checked here, :attr:`rest_is_clean`), since a rigid body keeps its
        rest shape.
    part : (F,) int, optional
        Triangles of different parts are never tested against each other (each leaf of a plant
        is checked against itself only, as one mesh); one check then serves all parts at once.
    """

    def __init__(self, faces, *, n_vertices=None, joints=None, weights=None, parent=None,
                 rest=None, part=None):
        F = np.asarray(faces)
        if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
            raise WiltfitError(f"faces must be an integer array of shape (F, 3); got {F.shape}")
        F = F.astype(np.int64)
        nv = int(F.max()) + 1 if n_vertices is None else int(n_vertices)
        if F.size and (F.min() < 0 or F.max() >= nv):
            raise WiltfitError(f"faces index vertices outside [0, {nv})")
        nf = F.shape[0]
        part = np.zeros(nf, dtype=np.int64) if part is None else np.asarray(part, dtype=np.int64)
        if part.shape != (nf,):
            raise WiltfitError(f"part must have shape ({nf},); got {part.shape}")
        self.faces = F
        self.n_vertices = nv
        self.part = part
        self._parts = bool(nf and part.min() != part.max())
        # the triangles of each part (index arrays; slices when a part is one run)
        runs = np.flatnonzero(np.diff(part)) + 1
        starts, stops = np.concatenate([[0], runs]), np.concatenate([runs, [nf]])
        if np.unique(part[starts]).size == starts.size:
            self._part_runs = [slice(int(a), int(b)) for a, b in zip(starts, stops)]
        else:
            self._part_runs = [np.flatnonzero(part == p) for p in np.unique(part)]
        self._size = None if rest is None else max(float(np.ptp(np.asarray(rest, dtype=float), axis=0).max()), 1e-12)
        # the pairs sharing a vertex, as one table per part (parts of consecutive triangles)
        self._flat = None
        bounds = np.flatnonzero(np.diff(part)) + 1
        starts = np.concatenate([[0], bounds])
        counts = np.diff(np.append(starts, nf))
        ordered = np.unique(part[starts]).size == starts.size  # each part in one run
        if ordered and (counts.max(initial=0) <= _DENSE_LIMIT):
            n_part = int(part.max(initial=-1)) + 1
            self._off = np.zeros(n_part, dtype=np.int64)
            self._nfp = np.zeros(n_part, dtype=np.int64)
            self._base = np.zeros(n_part, dtype=np.int64)
            self._off[part[starts]] = starts
            self._nfp[part[starts]] = counts
            self._base[part[starts]] = np.cumsum(counts * counts) - counts * counts
            flat = np.zeros(int((counts * counts).sum()), dtype=bool)
            order = np.argsort(F.ravel(), kind="stable")
            vert, face = F.ravel()[order], order // 3
            start = np.searchsorted(vert, np.arange(nv))
            deg = np.searchsorted(vert, np.arange(nv), side="right") - start
            d = deg[vert]
            a = np.repeat(np.arange(vert.size), d)
            b = np.repeat(start[vert], d) + np.arange(a.size) - np.repeat(np.cumsum(d) - d, d)
            fa, fb = face[a], face[b]
            same = part[fa] == part[fb]
            flat[self._index(fa[same], fb[same])] = True
            self._flat = flat
        self._joints = None  # (V, k) joints of each vertex, -1 where its weight is 0
        self._parent = None
        self._rigid = False
        #: Whether the rest mesh (if given) is free of self-intersection.
        self.rest_is_clean = None if rest is None else bool(
            self.pairs(np.asarray(rest, dtype=float)).shape[0] == 0)
        if joints is not None and parent is not None:
            J = np.asarray(joints, dtype=np.int64)
            W = np.ones(J.shape) if weights is None else np.asarray(weights, dtype=float)
            if J.ndim == 1:
                J, W = J[:, None], W[:, None]
            if J.shape[0] != nv or W.shape != J.shape:
                raise WiltfitError(
                    f"joints and weights must have shape ({nv}, k); got {J.shape}, {W.shape}")
            parent = np.asarray(parent, dtype=np.int64)
            if J.size and (J.min() < 0 or J.max() >= parent.shape[0]):
                raise WiltfitError(f"joints must index the {parent.shape[0]} skeleton joints")
            self._joints = np.where(W != 0, J, -1)
            self._parent = parent
            # a rigid body keeps its rest shape: skip such pairs only if the rest mesh is clean
            self._rigid = bool(self.rest_is_clean)
            if self._rigid and self._flat is not None:
                # triangles whose three vertices follow one joint with weight 1: rigid together
                one = ((W != 0).sum(axis=1) == 1) & (W.max(axis=1) == 1.0)
                vj = np.where(one, J[np.arange(nv), (W != 0).argmax(axis=1)], -1)[F]
                pure = np.where((vj[:, 0] == vj[:, 1]) & (vj[:, 1] == vj[:, 2]), vj[:, 0], -1)
                for p in np.unique(part):
                    tri = np.flatnonzero(part == p)
                    pp = pure[tri]
                    ia, ib = np.nonzero((pp[:, None] == pp[None, :]) & (pp[:, None] >= 0))
                    self._flat[self._index(tri[ia], tri[ib])] = True

    # -- what can be skipped

    def _index(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        p = self.part[a]
        off = self._off[p]
        return self._base[p] + (a - off) * self._nfp[p] + (b - off)

    def _excluded(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Pairs (of one part) that need no test: sharing a vertex, or rigid with one joint."""
        if self._flat is not None:
            return self._flat[self._index(a, b)]
        fa, fb = self.faces[a], self.faces[b]
        return np.any(fa[:, :, None] == fb[:, None, :], axis=(1, 2))

    def _per_triangle(self, joint_value: np.ndarray, unique: bool) -> np.ndarray:
        """A joint property carried to the triangles: the common value of their joints, else -1."""
        J = self._joints
        g = np.where(J >= 0, joint_value[np.maximum(J, 0)], -1)
        hi = g.max(axis=1)
        lo = np.where(J >= 0, g, hi[:, None]).min(axis=1)
        gv = np.where(lo == hi, hi, -1)  # (V,)
        if unique:  # a vertex of mixed joints matches nothing
            gv = np.where(gv >= 0, gv, -2 - np.arange(gv.size))
        gt = gv[self.faces]
        return np.where((gt[:, 0] == gt[:, 1]) & (gt[:, 1] == gt[:, 2]), gt[:, 0], -1)

    def bodies(self, t: Float[np.ndarray, " n"]) -> Int[np.ndarray, " F"]:
        """The rigid body each triangle belongs to for per-joint ``t`` (-1: none known).

        ``t = 0`` turns a joint rigidly with its parent (eq. (1) at ``t = 0`` is the identity),
        so joints linked by such bones form one body; a vertex moves with a body when all its
        joints do, a triangle when its three vertices do. Two triangles of one body cannot
        pierce each other (they keep their rest shape).
        """
        nf = self.faces.shape[0]
        if self._joints is None or not self._rigid:
            return np.full(nf, -1)
        parent = self._parent
        zero = np.asarray(t) == 0
        g = np.arange(parent.shape[0])
        for j in np.flatnonzero(zero & (parent >= 0)):  # parents come first
            g[j] = g[parent[j]]
        return self._per_triangle(g, unique=True)

    def changed(self, t: Float[np.ndarray, " n"], t_ref: Float[np.ndarray, " n"]) -> np.ndarray:
        """Triangles that may differ from the pose of ``t_ref`` in the pose of request ``t``.

        A joint is posed exactly as before when its requested ``t`` equals the ``t`` it had
        (``t_ref``, after constraints) and so do all its ancestors'; a triangle is unchanged when
        all the joints of its vertices are. Without a binding every triangle may have changed.
        """
        nf = self.faces.shape[0]
        if self._joints is None:
            return np.ones(nf, dtype=bool)
        parent = self._parent
        same = (np.asarray(t) == np.asarray(t_ref)) | (parent < 0)  # a root never moves
        for j in np.flatnonzero(parent >= 0):
            same[j] &= same[parent[j]]
        return self._per_triangle(same.astype(np.int64), unique=False) != 1

    # -- the test

    def candidates(self, tri: np.ndarray, *, bodies: np.ndarray | None = None,
                   active: np.ndarray | None = None, index: np.ndarray | None = None) -> np.ndarray:
        """Pairs (a < b) that may pierce in some of ``s`` poses: ``tri`` is ``(m, s, 3, 3)``.

        The rows of ``tri`` are triangles ``index`` (default: all ``F``, in order). A pair is a
        candidate if it shares no vertex, is not one rigid body in every pose (``bodies (s,
        F)``), has at least one ``active`` triangle (``(m,)``, default: all), and the boxes of
        two of its pieces overlap in their union over the poses.
        """
        nf = self.faces.shape[0]
        # boxes (over the poses) and each triangle's largest side in one pose, with elementwise
        # operations only: reductions over short axes are slow
        lo = hi = size = None
        for k in range(tri.shape[1]):
            a, b, c = tri[:, k, 0], tri[:, k, 1], tri[:, k, 2]
            lo_k = np.minimum(np.minimum(a, b), c)
            hi_k = np.maximum(np.maximum(a, b), c)
            ext = hi_k - lo_k
            size_k = np.maximum(np.maximum(ext[:, 0], ext[:, 1]), ext[:, 2])
            if lo is None:
                lo, hi, size = lo_k, hi_k, size_k
            else:
                lo, hi, size = np.minimum(lo, lo_k), np.maximum(hi, hi_k), np.maximum(size, size_k)
        idx = np.arange(nf) if index is None else np.asarray(index)
        if active is not None:  # only triangles reaching the region of the active ones can pair
            active = np.asarray(active, dtype=bool)
            a_lo, a_hi = lo[active].min(axis=0), hi[active].max(axis=0)
            near = np.ones(idx.size, dtype=bool)
            if self._parts:  # ... in a part with an active triangle
                near = np.isin(self.part[idx], np.unique(self.part[idx[active]]))
            for d in range(3):
                near &= (lo[:, d] <= a_hi[d]) & (hi[:, d] >= a_lo[d])
            rows = np.flatnonzero(near)
            idx = idx[rows]
            tri, lo, hi, size, active = tri[rows], lo[rows], hi[rows], size[rows], active[rows]
        extent = float((hi.max(axis=0) - lo.min(axis=0)).max())
        cell = max(_CELL * float(np.median(size)), extent / 2048.0, 1e-9)
        long_ = size > _PIECE * cell
        n_plain = idx.size - int(long_.sum())
        if n_plain < idx.size:
            pt, po = _pieces(tri[long_], _PIECE * cell)
            pf = pt.reshape(pt.shape[0], -1, 3)
            plain = np.flatnonzero(~long_)
            lo = np.concatenate([lo[plain], pf.min(axis=1)])
            hi = np.concatenate([hi[plain], pf.max(axis=1)])
            owner = idx[np.concatenate([plain, np.flatnonzero(long_)[po]])]
            act = None if active is None else np.concatenate([active[plain], active[long_][po]])
        else:
            owner = idx
            act = active

        group = self.part[owner] if self._parts else None

        def keep(i, j):
            a, b = owner[i], owner[j]
            return (a != b) & ~self._excluded(a, b)

        # a box larger than a few cells moved a lot over the poses: paired by brute force
        ext = hi - lo
        big = (ext[:, 0] > _BIG * cell) | (ext[:, 1] > _BIG * cell) | (ext[:, 2] > _BIG * cell)
        if big.any():
            small = np.flatnonzero(~big)
            i, j = _grid_pairs(lo[small], hi[small], cell,
                               keep=lambda x, y: keep(small[x], small[y]),
                               active=None if act is None else act[small],
                               group=None if group is None else group[small])
            i, j = small[i], small[j]
            x, y = _brute_pairs(lo, hi, np.flatnonzero(big), lo, hi)
            sel = (x != y) & (~big[y] | (x < y))
            x, y, sel = x[sel], y[sel], self.part[owner[x[sel]]] == self.part[owner[y[sel]]]
            x, y = x[sel], y[sel]
            sel = keep(x, y)
            if act is not None:
                sel &= act[x] | act[y]
            i, j = np.concatenate([i, x[sel]]), np.concatenate([j, y[sel]])
        else:
            i, j = _grid_pairs(lo, hi, cell, keep=keep, active=act, group=group)
        a, b = owner[i], owner[j]
        a, b = np.minimum(a, b), np.maximum(a, b)
        if n_plain < idx.size or big.any():  # pieces of one triangle meet another several times
            code = np.unique(a * nf + b)
            a, b = code // nf, code % nf
        if bodies is not None:
            ga, gb = bodies[:, a], bodies[:, b]
            sel = ~np.all((ga == gb) & (ga >= 0), axis=0)
            a, b = a[sel], b[sel]
        return np.stack([a, b], axis=1)

    def pairs(self, vertices: Float[np.ndarray, "V 3"], *, t: Float[np.ndarray, " n"] | None = None,
              changed: np.ndarray | None = None) -> Int[np.ndarray, "k 2"]:
        """Pairs (a < b) of non-adjacent triangles that pierce each other in pose ``vertices``.

        ``t``, the per-joint ``t`` that gave the pose, lets the check skip rigid bodies;
        ``changed`` (see :meth:`changed`) restricts it to pairs with a changed triangle, when the
        others are as in a pose known to be free of self-intersection.
        """
        V = np.asarray(vertices, dtype=float)
        if V.shape != (self.n_vertices, 3):
            raise WiltfitError(f"vertices must have shape ({self.n_vertices}, 3); got {V.shape}")
        return self.pairs_many(V[None], None if t is None else np.asarray(t)[None], changed)[0]

    def pairs_many(self, vertices: Float[np.ndarray, "s V 3"],
                   t: Float[np.ndarray, "s n"] | None = None,
                   changed: np.ndarray | None = None) -> list[np.ndarray]:
        """:meth:`pairs` of ``s`` poses, with one broad phase over all of them.

        Cheaper than ``s`` calls for poses close to each other (consecutive frames). ``t`` and
        ``changed`` as in :meth:`pairs`; ``changed (F,)`` holds for every pose.
        """
        Vs = np.asarray(vertices, dtype=float)
        if Vs.ndim != 3 or Vs.shape[1:] != (self.n_vertices, 3):
            raise WiltfitError(f"vertices must have shape (s, {self.n_vertices}, 3); got {Vs.shape}")
        s, nf = Vs.shape[0], self.faces.shape[0]
        empty = [np.zeros((0, 2), dtype=np.int64) for _ in range(s)]
        bodies = active = None
        if t is not None and self._joints is not None and self._rigid:
            bodies = np.stack([self.bodies(tk) for tk in np.asarray(t)])
            active = np.any([self._outside_largest(b) for b in bodies], axis=0)
        if changed is not None:
            active = np.asarray(changed, dtype=bool)
        if active is not None and not active.any():
            return empty
        sub = None  # the triangles of the parts with an active one
        if active is not None and self._parts:
            sub = np.flatnonzero(np.isin(self.part, np.unique(self.part[active])))
        faces = self.faces if sub is None else self.faces[sub]
        tri = Vs[:, faces]  # (s, m, 3, 3)
        cand = self.candidates(np.moveaxis(tri, 0, 1), bodies=bodies,
                               active=None if active is None else (active if sub is None else active[sub]),
                               index=sub)
        if sub is not None:  # rows of tri
            row = np.full(nf, -1)
            row[sub] = np.arange(sub.size)
            a, b = row[cand[:, 0]], row[cand[:, 1]]
        else:
            a, b = cand[:, 0], cand[:, 1]
        out = []
        for k in range(s):
            sel = slice(None)
            if s > 1:  # the pairs whose boxes overlap in this pose, not one rigid body in it
                T = tri[k]
                lo = np.minimum(np.minimum(T[:, 0], T[:, 1]), T[:, 2])
                hi = np.maximum(np.maximum(T[:, 0], T[:, 1]), T[:, 2])
                sel = np.ones(a.size, dtype=bool)
                for d in range(3):
                    lo_d, hi_d = lo[:, d], hi[:, d]
                    sel &= (lo_d[a] <= hi_d[b]) & (lo_d[b] <= hi_d[a])
                if bodies is not None:
                    ga, gb = bodies[k, cand[:, 0]], bodies[k, cand[:, 1]]
                    sel &= ~((ga == gb) & (ga >= 0))
            ak, bk, ck = a[sel], b[sel], cand[sel]
            out.append(ck[_pierce(tri[k, ak], tri[k, bk], self._margin(Vs[k]))])
        return out

    def _outside_largest(self, bodies: np.ndarray) -> np.ndarray:
        """Triangles not in their part's largest rigid body (pairs inside it need no test)."""
        out = np.ones(bodies.shape, dtype=bool)
        rigid = bodies >= 0
        if not rigid.any():
            return out
        size = np.zeros(bodies.shape, dtype=np.int64)  # each triangle's body's triangle count
        size[rigid] = np.bincount(bodies[rigid])[bodies[rigid]]
        for seg in self._part_runs:
            j = int(size[seg].argmax())
            if size[seg][j] > 0:
                out[seg] &= bodies[seg] != bodies[seg][j]
        return out

    def pierce(self, vertices: Float[np.ndarray, "V 3"], pairs: Int[np.ndarray, "k 2"]) -> np.ndarray:
        """Which of the given triangle pairs pierce each other in pose ``vertices`` (exact)."""
        V = np.asarray(vertices, dtype=float)
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if pairs.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        A, B = V[self.faces[pairs[:, 0]]], V[self.faces[pairs[:, 1]]]
        return _pierce(A, B, self._margin(V))

    def pierce_triangles(self, A: Float[np.ndarray, "k 3 3"], B: Float[np.ndarray, "k 3 3"],
                         vertices: Float[np.ndarray, "V 3"]) -> np.ndarray:
        """Whether triangles ``A[i]`` and ``B[i]`` (cm) pierce each other (exact), with this
        mesh's rejection margin (measured once, on ``vertices``)."""
        return _pierce(np.asarray(A, dtype=float), np.asarray(B, dtype=float), self._margin(vertices))

    def _margin(self, V: np.ndarray) -> float:
        # relative to the mesh's size, which deformation barely changes: measured once
        if self._size is None:
            self._size = max(float(np.ptp(V, axis=0).max()), 1e-12)
        return _SIDE_MARGIN * self._size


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
    if F.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.int64)
    return MeshCheck(F, n_vertices=V.shape[0]).pairs(V)


def has_self_intersection(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> bool:
    """Whether any two non-adjacent triangles of the mesh pierce each other."""
    return bool(self_intersections(vertices, faces).shape[0])


# ----------------------------------------------------------------------------- avoidance


def ancestors(parent: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """``joints`` and every ancestor of them, as a boolean mask."""
    mask = np.zeros(parent.shape[0], dtype=bool)
    for j in np.unique(joints):
        while j >= 0 and not mask[j]:
            mask[j] = True
            j = parent[j]
    return mask


def culprit_joints(
    hits: Int[np.ndarray, "k 2"],
    faces: Int[np.ndarray, "F 3"],
    parent: Int[np.ndarray, " n"],
    vertex_joint: Int[np.ndarray, " V"],
    t_safe: Float[np.ndarray, " n"],
    t_target: Float[np.ndarray, " n"],
) -> np.ndarray:
    """The joints to cut back first: those carrying the offending triangles, and their ancestors,
    that move between ``t_safe`` and ``t_target`` (boolean mask over the joints)."""
    joints = np.asarray(vertex_joint)[np.asarray(faces)[np.asarray(hits)].ravel()]
    return ancestors(np.asarray(parent), joints) & (np.asarray(t_target) != np.asarray(t_safe))


class CutBack:
    """The search of :func:`avoid_self_intersection`, one pose at a time.

    The move from ``t_safe`` (known free of self-intersection) to ``t_target`` (known to pierce)
    is cut back to a safe fraction on a grid of ``2**-steps``, as a bisection of the move would:
    half of it is tried first; if safe, the upper half is bisected. If not, the search climbs
    from the smallest step instead (one step, two, four… while safe) and bisects the last
    interval. Wherever the safe part of the lower half is an interval starting at 0 (the usual
    case) the answer is the bisection's, with far fewer poses when the cut is deep — the usual
    case again, since a collision holds the same joints back frame after frame.

    First only the culprit joints' part of the move is cut (the other joints keep their whole
    move); when not even their smallest step is safe, the move's start is tried (the culprits
    held where they were), and when that pierces too, the whole move is cut the same way; if
    none of it is safe the result is ``t_safe`` itself.

    Each :meth:`request` names the next pose as ``(key, t)``; :meth:`tell` says whether it was
    safe. When :attr:`done`, :attr:`result` is the key of the pose to use, or ``None`` for
    ``t_safe``. Fractions are dyadic, so one key always means bit for bit the same ``t``.
    :meth:`copy` lets a caller guess ahead: run a copy on guessed answers to list the poses it
    will probably need, and evaluate them together.

    Parameters
    ----------
    t_safe, t_target : (n,) float
        The move.
    culprits : (n,) bool
        The joints to cut back first (:func:`culprit_joints`).
    steps : int
        The grid: fractions of the move are multiples of ``2**-steps``.
    """

    def __init__(self, t_safe, t_target, culprits, steps: int):
        self.t_safe = np.asarray(t_safe, dtype=float)
        self.t_target = np.asarray(t_target, dtype=float)
        if int(steps) < 1:
            raise WiltfitError(f"steps must be >= 1; got {steps}")
        self.step = 2.0 ** -int(steps)
        moving = self.t_target != self.t_safe
        culprits = np.asarray(culprits, dtype=bool) & moving
        # (joints cut, whether the move's start is worth a try: for the whole move it is t_safe)
        self._masks = []
        if culprits.any() and not np.array_equal(culprits, moving):
            self._masks.append((culprits, True))
        if moving.any():
            self._masks.append((moving, False))
        self._k = -1
        self.result = None
        self.done = False
        self._next_mask()

    def _next_mask(self):
        self._k += 1
        if self._k >= len(self._masks):
            self.result, self.done = None, True
            return
        self._phase, self._lo, self._hi, self._frac = "half", 0.0, 1.0, 0.5

    def _bottom(self):
        """Not even the smallest step is safe."""
        if self._masks[self._k][1]:
            self._phase, self._frac = "start", 0.0
        else:
            self._next_mask()

    def copy(self) -> "CutBack":
        new = object.__new__(CutBack)
        new.__dict__.update(self.__dict__)
        return new

    def request(self) -> tuple[tuple[int, float], np.ndarray] | None:
        """The next pose to try, ``((mask, fraction), t)``, or ``None`` when done."""
        if self.done:
            return None
        mask = self._masks[self._k][0]
        base = np.where(mask, self.t_safe, self.t_target)
        move = np.where(mask, self.t_target - self.t_safe, 0.0)
        return (self._k, self._frac), base + self._frac * move

    def tell(self, safe: bool) -> None:
        """Whether the pose of the last :meth:`request` was free of self-intersection."""
        if self.done:
            raise RuntimeError("the search is over")
        frac, phase = self._frac, self._phase
        if phase == "start":  # the culprits held where they were
            if safe:
                self.result, self.done = (self._k, 0.0), True
            else:
                self._next_mask()
            return
        if safe:
            self._lo = frac
        else:
            self._hi = frac
        if phase == "half" and not safe:  # climb from the smallest step
            if self.step >= self._hi:
                return self._bottom()
            self._phase, self._frac = "up", self.step
            return
        if phase == "up":
            if not safe and self._lo == 0.0:
                return self._bottom()
            if safe and 2.0 * frac < self._hi:
                self._frac = 2.0 * frac
                return
        self._phase = "halve"
        if self._hi - self._lo > self.step:
            self._frac = 0.5 * (self._lo + self._hi)
            return
        self.result, self.done = (self._k, self._lo), True


def avoid_self_intersection(
    deform: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    faces: Int[np.ndarray, "F 3"],
    t_safe: Float[np.ndarray, " n"],
    t_target: Float[np.ndarray, " n"],
    *,
    parent: Int[np.ndarray, " n"],
    vertex_joint: Int[np.ndarray, " V"],
    steps: int = 10,
    check: MeshCheck | None = None,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """The largest safe part of the move from ``t_safe`` to ``t_target``.

    If the requested pose pierces itself, the culprit joints' part of the move is cut back first,
    then, if need be, the whole move (:class:`CutBack`); the result is checked free of
    self-intersection (or is ``t_safe``'s own pose).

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
        The move is resolved to ``2**-steps`` of its length.
    check : MeshCheck, optional
        A prepared check of this mesh (reused across calls).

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
    verts = np.asarray(verts)
    if check is None:
        check = MeshCheck(faces, n_vertices=verts.shape[0])
    hits = check.pairs(verts)
    if hits.shape[0] == 0:
        return np.asarray(t_used), verts, False
    culprits = culprit_joints(hits, faces, parent, vertex_joint, t_safe, t_target)
    search = CutBack(t_safe, t_target, culprits, steps)
    suspects = hits
    tried = {}
    while (req := search.request()) is not None:
        key, t = req
        tu, v = deform(t)
        v = np.asarray(v)
        tried[key] = (np.asarray(tu), v)
        safe, found = _is_safe(check, v, suspects)
        if found is not None:
            suspects = np.concatenate([suspects, found])
        search.tell(safe)
    if search.result is None:
        tu, v = deform(t_safe)
        return np.asarray(tu), np.asarray(v), True
    tu, v = tried[search.result]
    return tu, v, True


def _is_safe(check: MeshCheck, vertices: np.ndarray, suspects: np.ndarray, t=None
            ) -> tuple[bool, np.ndarray | None]:
    """Whether a pose is free of self-intersection, trying the ``suspects`` pairs first.

    Returns ``(safe, new)``: ``new`` are piercing pairs found by a full check (``None`` when the
    suspects already settled it or none were found).
    """
    if suspects.shape[0] and check.pierce(vertices, suspects).any():
        return False, None
    hits = check.pairs(vertices, t=t)
    return (True, None) if hits.shape[0] == 0 else (False, hits)
