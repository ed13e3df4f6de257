"""Leaf surface meshing (paper §5.1): triangulate the outline, keep the vein joints, subdivide.

The blade is triangulated by a *conforming* Delaunay triangulation: the outline's boundary
points, every venation joint (so each joint is a mesh vertex and can be bound exactly) and a
hexagonal fill of interior points are triangulated with :class:`scipy.spatial.Delaunay`; any
boundary segment missing from the result is split at its midpoint (the midpoint lies on the
outline) and the triangulation redone, until every boundary segment is a mesh edge. Then every
triangle lies wholly inside or wholly outside the blade, and those whose centroid is outside are
dropped, so no triangle bridges a sinus between lobes. (``shapely.constrained_delaunay_triangles``
cannot take interior points, which the joints need; this route needs no extra dependency.)

Subdivision is the paper's 1→4 midpoint split with two parameters, iterations and a minimal
edge length, and creates no edge shorter than that minimum: an edge may be split only if it is
longer than ``2 * min_edge_cm`` (so both halves are longer than the minimum); a triangle with
three split edges becomes four, with two becomes three, with one becomes two, so the mesh stays
conforming (no T-junctions). The new interior edges of a partly split triangle (the median to a
lone midpoint; the midpoint-to-midpoint edge and trapezoid diagonal of a 1→3 split) can be
short, so marks are dropped (in a failing triangle, the shortest marked edge whose removal mends
it, else its shortest) until every triangle's split creates only edges of at least the minimum;
marks only go, so this ends. A 1→3 split takes the valid diagonal giving better-shaped
triangles. Where all edges are long every triangle splits 1→4. Old vertices keep their indices.

Coordinates are centimetres in the leaf frame (flat, z = 0, base at the origin, midvein on +X).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

from ._errors import WiltfitError
from .images import check_int, check_number
from .outline import Outline
from .venation import Skeleton

__all__ = ["LeafMesh", "triangulate", "subdivide", "edges_of", "boundary_edges"]


@dataclass(frozen=True, eq=False)
class LeafMesh:
    """A flat triangulated leaf blade.

    Attributes
    ----------
    vertices : (V, 2) float
        Vertex positions, cm, leaf frame.
    faces : (F, 3) int
        Counter-clockwise triangles.
    joint_vertex : (n,) int
        For each skeleton joint, the vertex placed exactly on it.
    """

    vertices: Float[np.ndarray, "V 2"]
    faces: Int[np.ndarray, "F 3"]
    joint_vertex: Int[np.ndarray, " n"]

    @property
    def vertices3(self) -> Float[np.ndarray, "V 3"]:
        """Vertices with z = 0, cm."""
        return np.column_stack([self.vertices, np.zeros(len(self.vertices))])

    @property
    def area(self) -> float:
        """Total triangle area, cm²."""
        return float(_areas(self.vertices, self.faces).sum())


def edges_of(faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "E 2"]:
    """Unique undirected edges ``(a < b)`` of a triangle list."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def boundary_edges(faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "E 2"]:
    """Edges used by exactly one triangle, ``(a < b)``."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    return u[c == 1]


def _areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def _hex_fill(poly, spacing: float, keep_away: np.ndarray) -> np.ndarray:
    import shapely

    x0, y0, x1, y1 = poly.bounds
    dy = spacing * np.sqrt(3.0) / 2.0
    rows = np.arange(y0, y1 + dy, dy)
    pts = []
    for r, y in enumerate(rows):
        xs = np.arange(x0 + (spacing / 2 if r % 2 else 0.0), x1 + spacing, spacing)
        pts.append(np.column_stack([xs, np.full(xs.shape, y)]))
    pts = np.concatenate(pts)
    # centre the grid on the midvein so the fill is symmetric about it
    pts[:, 1] -= pts[np.argmin(np.abs(pts[:, 1])), 1]
    inside = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
    pts = pts[inside]
    if not len(pts):
        return pts.reshape(0, 2)
    d_edge = shapely.distance(poly.exterior, shapely.points(pts))
    pts = pts[d_edge > 0.5 * spacing]
    if len(keep_away) and len(pts):
        d = np.min(np.linalg.norm(pts[:, None, :] - keep_away[None, :, :], axis=2), axis=1)
        pts = pts[d > 0.6 * spacing]
    return pts


def triangulate(
    outline: Outline,
    skeleton: Skeleton | None = None,
    *,
    spacing_cm: float | None = None,
    max_refinements: int = 40,
) -> LeafMesh:
    """Conforming Delaunay triangulation of a leaf blade that keeps the skeleton joints.

    Parameters
    ----------
    outline : Outline
        The blade; its boundary points become mesh vertices (plus any midpoints needed to make
        each boundary segment an edge).
    skeleton : Skeleton, optional
        Venation joints to include as vertices (all inside or on the outline).
    spacing_cm : float, optional
        Spacing of the hexagonal fill of interior points, cm; default: no fill points when a
        skeleton is given (the paper's vertices are its feature points), else ``length / 10``.
        ``0`` means no fill.
    max_refinements : int
        Bound on boundary-splitting rounds.

    Returns
    -------
    LeafMesh

    Raises
    ------
    WiltfitError
        If the outline is invalid, a joint lies outside the blade, or the parameters are bad.
    """
    import shapely
    from scipy.spatial import Delaunay

    if not isinstance(outline, Outline):
        raise WiltfitError(f"outline must be an Outline; got {type(outline).__name__}")
    outline.validate()
    if skeleton is not None and not isinstance(skeleton, Skeleton):
        raise WiltfitError(f"skeleton must be a Skeleton; got {type(skeleton).__name__}")
    if spacing_cm is None:
        h = 0.0 if skeleton is not None else outline.length / 10.0
    else:
        h = check_number(spacing_cm, "spacing_cm", 0.0)
    nref = check_int(max_refinements, "max_refinements", 0)

    scale = float(np.ptp(outline.polygon(), axis=0).max())
    tol = 1e-7 * scale
    ring = [p for p in outline.polygon()]
    # drop consecutive duplicates
    ring = [p for i, p in enumerate(ring) if np.linalg.norm(p - ring[i - 1]) > tol]
    ring_joint = [-1] * len(ring)
    poly = shapely.Polygon(np.asarray(ring))
    interior: list[np.ndarray] = []
    interior_joint: list[int] = []
    joints = np.zeros((0, 2)) if skeleton is None else skeleton.rest[:, :2]
    seen: dict[tuple, int] = {}
    joint_alias = np.arange(len(joints))
    for j, p in enumerate(joints):
        key = tuple(np.round(p / tol).astype(np.int64))
        if key in seen:
            joint_alias[j] = seen[key]
            continue
        seen[key] = j
        R = np.asarray(ring)
        d = np.linalg.norm(R - p, axis=1)
        i = int(np.argmin(d))
        if d[i] <= tol:
            ring_joint[i] = j
            continue
        # on a boundary segment?
        a, b = R, np.roll(R, -1, axis=0)
        ab = b - a
        s = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
        ds = np.linalg.norm(a + s[:, None] * ab - p, axis=1)
        k = int(np.argmin(ds))
        if ds[k] <= tol:
            ring.insert(k + 1, p.copy())
            ring_joint.insert(k + 1, j)
            continue
        if not shapely.contains_xy(poly, p[0], p[1]):
            raise WiltfitError(f"skeleton joint {j} at {np.round(p, 3).tolist()} cm lies outside the outline")
        interior.append(p.copy())
        interior_joint.append(j)
    fill = _hex_fill(poly, h, np.asarray(interior).reshape(-1, 2)) if h > 0 else np.zeros((0, 2))

    for _ in range(nref + 1):
        B = len(ring)
        pts = np.concatenate([np.asarray(ring), np.asarray(interior).reshape(-1, 2), fill])
        tri = Delaunay(pts)
        if len(tri.coplanar):
            raise WiltfitError("outline has coincident points; cannot triangulate")
        simp = tri.simplices
        have = set(map(tuple, np.sort(np.concatenate([simp[:, [0, 1]], simp[:, [1, 2]], simp[:, [2, 0]]]), axis=1).tolist()))
        missing = [i for i in range(B) if tuple(sorted((i, (i + 1) % B))) not in have]
        if not missing:
            break
        for i in sorted(missing, reverse=True):
            m = 0.5 * (ring[i] + ring[(i + 1) % B])
            ring.insert(i + 1, m)
            ring_joint.insert(i + 1, -1)
    else:
        raise WiltfitError(
            "outline could not be triangulated conformingly (boundary points too close to "
            "each other or to vein joints); resample the outline"
        )
    cen = pts[simp].mean(axis=1)
    inside = shapely.contains_xy(poly, cen[:, 0], cen[:, 1])
    faces = simp[inside]
    ar = _areas(pts, faces)
    flip = ar < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    faces = faces[np.abs(ar) > 1e-12 * scale * scale]
    used = np.zeros(len(pts), bool)
    used[faces.ravel()] = True
    if not used.all():
        # only points outside the blade can be unused; renumber without them
        new = -np.ones(len(pts), np.int64)
        new[used] = np.arange(used.sum())
        faces = new[faces]
    else:
        new = np.arange(len(pts))
    jv = np.full(len(joints), -1, np.int64)
    for i, j in enumerate(ring_joint):
        if j >= 0:
            jv[j] = new[i]
    for i, j in enumerate(interior_joint):
        jv[j] = new[len(ring) + i]
    jv = jv[joint_alias]
    if np.any(jv < 0):
        raise WiltfitError("a skeleton joint did not become a mesh vertex; check the outline")
    return LeafMesh(pts[used], faces.astype(np.int64), jv)


def subdivide(
    mesh: LeafMesh,
    iterations: int = 1,
    min_edge_cm: float = 0.0,
) -> LeafMesh:
    """The paper's 1→4 subdivision, limited by a minimal edge length, kept conforming.

    Parameters
    ----------
    mesh : LeafMesh
    iterations : int
        Rounds of subdivision (>= 0).
    min_edge_cm : float
        Minimal edge length, cm: subdivision creates no edge shorter than this. An edge is split
        only if it is longer than twice this, and not if a triangle beside it would then need an
        interior edge (median, midpoint-to-midpoint edge or diagonal) below it; triangles with
        two or one split edges are cut into three or two. Edges of the input shorter than the
        minimum are kept as they are.

    Returns
    -------
    LeafMesh
        Old vertices first with their indices (so ``joint_vertex`` is unchanged), new midpoints
        after; faces counter-clockwise.
    """
    if not isinstance(mesh, LeafMesh):
        raise WiltfitError(f"mesh must be a LeafMesh; got {type(mesh).__name__}")
    it = check_int(iterations, "iterations", 0)
    me = check_number(min_edge_cm, "min_edge_cm", 0.0)
    v, f = mesh.vertices, mesh.faces
    for _ in range(it):
        v, f, changed = _subdivide_once(v, f, me)
        if not changed:
            break
    return LeafMesh(v, f, mesh.joint_vertex)


# Split patterns of one triangle, in local labels: corners 0, 1, 2, midpoints 3 (of edge 0-1),
# 4 (of 1-2), 5 (of 2-0). Keyed by which of the edges (0-1, 1-2, 2-0) are split; each value lists
# the options as (triangles, edges created inside the parent). A parent edge and its halves are
# not "created" edges: a half is longer than the minimum because only edges longer than twice
# it are split.
_RAW_PATTERNS = {
    (False, False, False): [[(0, 1, 2)]],
    (True, True, True): [[(0, 3, 5), (3, 1, 4), (5, 4, 2), (3, 4, 5)]],
    (True, False, False): [[(0, 3, 2), (3, 1, 2)]],
    (False, True, False): [[(0, 1, 4), (0, 4, 2)]],
    (False, False, True): [[(0, 1, 5), (5, 1, 2)]],
    # two split edges: the cut-off corner plus either diagonal of the remaining trapezoid
    (True, True, False): [[(3, 1, 4), (0, 3, 4), (0, 4, 2)], [(3, 1, 4), (0, 3, 2), (3, 4, 2)]],
    (False, True, True): [[(4, 2, 5), (1, 4, 5), (1, 5, 0)], [(4, 2, 5), (1, 4, 0), (4, 5, 0)]],
    (True, False, True): [[(5, 0, 3), (2, 5, 3), (2, 3, 1)], [(5, 0, 3), (2, 5, 1), (5, 3, 1)]],
}
_OUTER = {frozenset(e) for e in [(0, 1), (1, 2), (2, 0), (0, 3), (3, 1), (1, 4), (4, 2), (2, 5), (5, 0)]}


def _inner_edges(tris):
    es = {frozenset((t[i], t[(i + 1) % 3])) for t in tris for i in range(3)} - _OUTER
    return sorted(tuple(sorted(e)) for e in es)


_PATTERNS = {k: [(tris, _inner_edges(tris)) for tris in opts] for k, opts in _RAW_PATTERNS.items()}


def _plan(P, marks: tuple[bool, bool, bool], min_edge: float):
    """Best split of one triangle for a split pattern, or ``None`` if every option creates an
    interior edge shorter than ``min_edge``.

    ``P`` holds the corners and the three edge midpoints (local labels 0..5) as ``(x, y)``.
    Among the valid options (for two split edges, the two diagonals of the trapezoid) the one
    whose worst triangle is best shaped wins (shape ``4√3·area / Σ edge²``: 1 for an
    equilateral triangle, 0 for a degenerate one), so no needless slivers are cut.
    """
    options = _PATTERNS[marks]
    if all(marks):
        # the three new edges join midpoints: each is half a split edge, so above the minimum
        return options[0][0]
    best, best_q = None, -1.0
    for tris, inner in options:
        if any(_dist(P[a], P[b]) < min_edge for a, b in inner):
            continue
        q = min(_quality(P[a], P[b], P[c]) for a, b, c in tris)
        if q > best_q:
            best, best_q = tris, q
    return best


def _dist(p, q) -> float:
    return math.hypot(p[0] - q[0], p[1] - q[1])


def _quality(a, b, c) -> float:
    area = 0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    s = _dist(a, b) ** 2 + _dist(b, c) ** 2 + _dist(c, a) ** 2
    return 4.0 * math.sqrt(3.0) * area / s if s > 0 else 0.0


def _subdivide_once(v: np.ndarray, f: np.ndarray, min_edge: float):
    e_all = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    edges, inv = np.unique(e_all, axis=0, return_inverse=True)
    inv = inv.reshape(3, -1).T  # (F, 3): edge id of (v0v1, v1v2, v2v0)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    mark = length > 2.0 * min_edge  # every half edge is then longer than the minimum
    if not mark.any():
        return v, f, False
    mids = 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])
    F = len(f)
    faces_of_edge: list[list[int]] = [[] for _ in range(len(edges))]
    for t in range(F):
        for e in inv[t]:
            faces_of_edge[e].append(t)
    P = np.concatenate([v[f], mids[inv]], axis=1).tolist()  # (F, 6, 2): corners, midpoints
    plan: list = [None] * F
    # Drop marks until every triangle has a split that creates no edge below the minimum.
    # Marks are only ever removed, so this ends; a triangle with no marks is always valid.
    queue = deque(t for t in range(F) if mark[inv[t]].any())
    queued = np.zeros(F, bool)
    queued[list(queue)] = True
    while queue:
        t = queue.popleft()
        queued[t] = False
        m = tuple(mark[inv[t]].tolist())
        plan[t] = _plan(P[t], m, min_edge)
        if plan[t] is not None:
            continue
        # unmark one of this triangle's split edges: the shortest of those that leave it a
        # valid split, else the shortest
        best = None
        for k in range(3):
            if not m[k]:
                continue
            fixed = _plan(P[t], tuple(m[i] and i != k for i in range(3)), min_edge) is not None
            key = (not fixed, length[inv[t, k]])
            if best is None or key < best[0]:
                best = (key, k)
        e = inv[t, best[1]]
        mark[e] = False
        for u in faces_of_edge[e]:
            if not queued[u]:
                queued[u] = True
                queue.append(u)
    if not mark.any():
        return v, f, False
    mid_id = -np.ones(len(edges), np.int64)
    mid_id[mark] = len(v) + np.arange(mark.sum())
    v = np.concatenate([v, mids[mark]])
    out = []
    for t in range(F):
        tris = plan[t] if mark[inv[t]].any() else _RAW_PATTERNS[(False, False, False)][0]
        ids = np.concatenate([f[t], mid_id[inv[t]]])
        out += [tuple(ids[list(tri)]) for tri in tris]
    return v, np.asarray(out, dtype=np.int64), True
