"""The silhouette residual: how far a projected leaf is from a photo's silhouette, in pixels.

Both directions of a chamfer, differentiable and cheap enough for Levenberg–Marquardt:

- **model ⊂ silhouette**: the target's signed distance (px, negative inside) sampled bilinearly at
  every projected model point, passed through a softplus so that points inside cost ~nothing;
- **silhouette ⊂ model**: for samples of the silhouette (boundary and interior), the distance to
  the nearest projected model point, made robust (Cauchy) so that a stem or a speck of
  segmentation noise does not drag the leaf.

A :class:`ViewTarget` holds one photo's silhouette in fixed-size arrays (the signed distance on a
``grid × grid`` patch around the silhouette, a fixed number of samples), so that every photo of any
size goes through the same compiled function. It is built once with NumPy/OpenCV; the residual
itself is pure JAX. Pixels are ``(u, v) = (column, row)``.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._errors import WiltfitError
from .camera import OrthographicCamera, PinholeCamera
from .silhouette import signed_distance

__all__ = ["ViewTarget", "signed_distance", "silhouette_residual", "sample_sdf", "triangle_distance", "DEFAULTS", "PointTarget", "point_residual", "point_triangle_distance", "even_subset", "POINT_DEFAULTS", "POINT_UNIT_CM", "nearest_faces"]

#: Sizes of a :class:`ViewTarget` (fixed, so that one compiled residual serves every photo).
DEFAULTS = dict(grid=160, n_boundary=160, n_interior=96)


class ViewTarget(eqx.Module):
    """One photo's silhouette and camera, in fixed-size arrays for the residual.

    Attributes
    ----------
    sdf : (G, G) float
        Signed distance (px, negative inside) at the centres of a square grid over the
        silhouette's neighbourhood.
    origin : (2,) float
        Pixel ``(u, v)`` of grid cell ``[0, 0]``.
    cell : () float
        Grid spacing, px.
    samples : (K, 2) float
        Pixels on the silhouette (boundary first, then interior).
    weights : (K,) float
        Weight of each sample (they sum to 1 within boundary and within interior samples).
    camera : OrthographicCamera or PinholeCamera
        The photo's camera; its anchor is the first guess of the leaf base's pixel.
    shape : tuple of int
        ``(H, W)`` of the photo (a leaf, not static: photos of any size share one compiled
        residual).
    """

    sdf: Float[Array, "G G"]
    origin: Float[Array, "2"]
    cell: Float[Array, ""]
    samples: Float[Array, "K 2"]
    weights: Float[Array, " K"]
    camera: OrthographicCamera | PinholeCamera
    shape: tuple[int, int]
    offset_dim = 2  # the base offset is a pixel shift (a class constant, not a field)

    @classmethod
    def from_mask(
        cls,
        mask: Bool[np.ndarray, "H W"],
        camera,
        *,
        sdf: Float[np.ndarray, "H W"] | None = None,
        grid: int = DEFAULTS["grid"],
        n_boundary: int = DEFAULTS["n_boundary"],
        n_interior: int = DEFAULTS["n_interior"],
        seed: int = 0,
    ) -> "ViewTarget":
        """Build from a boolean silhouette (NumPy/OpenCV, outside traced code).

        Parameters
        ----------
        mask : (H, W) bool
            The leaf's silhouette in the photo.
        camera : OrthographicCamera or PinholeCamera
            The photo's camera, anchored at (a guess of) the leaf base's pixel.
        sdf : (H, W) float, optional
            Signed distance of ``mask`` in px (negative inside), e.g. ``Silhouette.sdf``;
            computed when absent.
        grid, n_boundary, n_interior : int
            Array sizes; keep the defaults to share one compiled residual across photos.
        seed : int
            Seed for the choice of interior samples.
        """
        import cv2

        from .images import check_mask

        m = check_mask(mask, "mask", min_size=4, min_pixels=10)
        if not isinstance(camera, (OrthographicCamera, PinholeCamera)):
            raise WiltfitError(f"camera must be an OrthographicCamera or PinholeCamera; got {type(camera).__name__}")
        H, W = m.shape
        if sdf is None:
            sdf = signed_distance(m)
        else:
            sdf = np.asarray(sdf, dtype=float)
            if sdf.shape != m.shape:
                raise WiltfitError(f"sdf must have the mask's shape {m.shape}; got {sdf.shape}")
        rows, cols = np.nonzero(m)
        u0, u1, v0, v1 = cols.min(), cols.max(), rows.min(), rows.max()
        span = max(u1 - u0, v1 - v0) + 1.0
        side = 1.1 * span + 16.0
        cu, cv_ = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
        cell = side / grid
        origin = np.array([cu - 0.5 * side + 0.5 * cell, cv_ - 0.5 * side + 0.5 * cell])
        gu = origin[0] + cell * np.arange(grid)
        gv = origin[1] + cell * np.arange(grid)
        mapx, mapy = np.meshgrid(gu, gv)
        # Inside the photo: bilinear resample of the exact SDF. Outside it: distance to the
        # photo's border added to the border's value (the silhouette never extends beyond).
        cx, cy = np.clip(mapx, 0, W - 1), np.clip(mapy, 0, H - 1)
        patch = cv2.remap(sdf.astype(np.float32), cx.astype(np.float32), cy.astype(np.float32), cv2.INTER_LINEAR)
        patch = patch.astype(float) + np.hypot(mapx - cx, mapy - cy)

        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        boundary = np.concatenate([c[:, 0, :] for c in contours]).astype(float)
        # evenly along the contour(s), by index
        pick = np.linspace(0, boundary.shape[0], n_boundary, endpoint=False).astype(int)
        bsamp = boundary[pick]
        rng = np.random.default_rng(seed)
        inner = np.c_[cols, rows].astype(float)
        core = sdf[rows, cols] < -1.0  # skip the rim: the boundary samples cover it
        if core.sum() >= n_interior:
            inner = inner[core]
        isamp = inner[rng.choice(inner.shape[0], n_interior, replace=inner.shape[0] < n_interior)]
        samples = np.concatenate([bsamp, isamp])
        weights = np.concatenate([np.full(n_boundary, 1.0 / n_boundary), np.full(n_interior, 1.0 / n_interior)])
        return cls(
            jax.device_put(patch),
            jax.device_put(origin),
            jax.device_put(cell),
            jax.device_put(samples),
            jax.device_put(weights),
            camera,
            shape=(int(H), int(W)),
        )

    @property
    def n_samples(self) -> int:
        return int(self.samples.shape[-2])


def sample_sdf(target: ViewTarget, pixels: Float[Array, "k 2"]) -> Float[Array, " k"]:
    """The target's signed distance (px) at arbitrary pixels, bilinear; beyond the grid, the
    grid's edge value plus the distance to it. Differentiable in ``pixels``."""
    return _per_point_jvp(_sample_sdf, 3, target.sdf, target.origin, target.cell, pixels)


def _sample_sdf(sdf, origin, cell, pixels):
    G = sdf.shape[-1]
    g = (pixels - origin) / cell  # (col, row) in grid cells
    gc = jnp.clip(g, 0.0, G - 1.0)
    val = jax.scipy.ndimage.map_coordinates(sdf, [gc[:, 1], gc[:, 0]], order=1, mode="nearest")
    beyond = g - gc
    extra = jnp.sqrt(jnp.sum(beyond * beyond, axis=-1) + 1e-12) - 1e-6
    return val + cell * extra


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _per_point_jvp(f, n_shared: int, *args):
    """``f(*args)`` for a per-point function: ``args`` are ``n_shared`` shared arrays, then
    arrays of points ``(k, ...)`` whose ``k``-th rows give the ``k``-th output alone.

    It is differentiated in the last argument only, by its per-point gradient: computed once
    and dotted with each tangent. Under ``jacfwd`` that is one small contraction per parameter
    instead of ``f`` pushed forward per parameter. The other arguments are data (their
    tangents are ignored: the residual never differentiates in them)."""
    return f(*args)


@_per_point_jvp.defjvp
def _per_point_jvp_rule(f, n_shared, primals, tangents):
    shared, rows = primals[:n_shared], primals[n_shared:]
    dx = tangents[-1]

    def one(*row):
        return f(*shared, *(r[None] for r in row))[0]

    val, grad = jax.vmap(jax.value_and_grad(one, argnums=len(rows) - 1))(*rows)
    axes = tuple(range(1, dx.ndim))
    return val, jnp.sum(grad * dx, axis=axes)


def _cauchy(r, c):
    return c * jnp.sqrt(jnp.log1p((r / c) ** 2))


def triangle_distance(samples, tri):
    """Signed distance (px) of points to triangles: the distance to the triangle's boundary,
    negative inside. Exact on both sides (outside it is the distance to the nearest edge
    segment, so a point beyond a thin triangle's corner is as far as it looks); a degenerate
    triangle (zero area) has no inside and is the distance to its segments.

    ``samples`` (..., 2) and ``tri`` (..., 3, 2) broadcast against each other. Pure JAX.
    """
    d2, inside = _triangle_distance2(samples, tri)
    d = jnp.sqrt(d2 + 1e-12)
    return jnp.where(inside, -d, d)


def _triangle_distance2(samples, tri):
    """``(squared distance to the triangle's boundary, inside)`` of points and triangles: the
    ranking of :func:`triangle_distance` without its square roots.

    Computed on each coordinate as an array of its own (``x`` and ``y`` planes): on a CPU, the
    same arithmetic on ``(..., 2)`` arrays, reduced over their last axis, is several times
    slower."""
    sx, sy = samples[..., 0], samples[..., 1]
    ax, ay, bx, by, cx, cy = (tri[..., i, d] for i in range(3) for d in range(2))
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    sgn = jnp.where(area >= 0, 1.0, -1.0)

    def seg(px, py, qx, qy):
        ex, ey = qx - px, qy - py
        wx, wy = sx - px, sy - py
        s = jnp.clip((wx * ex + wy * ey) / jnp.maximum(ex * ex + ey * ey, 1e-12), 0.0, 1.0)
        rx, ry = wx - s * ex, wy - s * ey
        side = sgn * (ex * wy - ey * wx)  # > 0 on the inner side
        return rx * rx + ry * ry, side

    d1, s1 = seg(ax, ay, bx, by)
    d2, s2 = seg(bx, by, cx, cy)
    d3, s3 = seg(cx, cy, ax, ay)
    inside = (s1 > 0) & (s2 > 0) & (s3 > 0) & (jnp.abs(area) > 1e-9)
    return jnp.minimum(jnp.minimum(d1, d2), d3), inside


def _argmin_rows(x):
    """``argmin(x, axis=1)`` (first of ties) by two ``min`` reductions: several times faster
    than XLA's arg-reduction on CPU."""
    m = jnp.min(x, axis=1, keepdims=True)
    idx = jnp.arange(x.shape[1], dtype=jnp.int32)[None, :]
    return jnp.min(jnp.where(x <= m, idx, x.shape[1]), axis=1)


#: Vertices per group in :func:`smallest_k`'s search.
NEAR_GROUP = 16


def smallest_k(d2, k: int, group: int = NEAR_GROUP):
    """``(K, k)`` indices of the ``k`` smallest entries of each row of ``d2 (K, V)``, smallest
    first and ties to the lower index: what ``lax.top_k(-d2, k)`` returns, in a fraction of
    its time on a CPU.

    The columns are taken in groups of ``group`` consecutive ones. The ``k`` smallest entries
    lie in the ``k`` groups whose smallest entries are smallest (a group ranked below ``k``
    others holds nothing smaller than ``k`` entries), so ``top_k`` runs on the groups' minima
    and then on those groups' ``k * group`` columns instead of on all ``V``."""
    K, V = d2.shape
    if V <= 2 * k * group:
        return jax.lax.top_k(-d2, k)[1]
    pad = (-V) % group
    if pad:
        d2 = jnp.pad(d2, ((0, 0), (0, pad)), constant_values=jnp.inf)
    gmin = jnp.min(d2.reshape(K, -1, group), axis=2)
    # in column order, so that a tie between two groups' columns goes to the lower index
    g = jnp.sort(jax.lax.top_k(-gmin, k)[1], axis=1)
    cols = (g[:, :, None] * group + jnp.arange(group, dtype=g.dtype)).reshape(K, k * group)
    j = jax.lax.top_k(-jnp.take_along_axis(d2, cols, axis=1), k)[1]
    return jnp.minimum(jnp.take_along_axis(cols, j, axis=1), V - 1)


def nearest_faces(samples, vertices, vertex_faces, k: int):
    """``(K, k m)`` candidate faces of each sample: those listed for its ``k`` nearest vertices."""
    s32, v32 = samples.astype(jnp.float32), vertices.astype(jnp.float32)  # a search: single precision
    # |v|^2 - 2 s.v ranks the vertices by distance like |s - v|^2, as one matrix product
    d2 = jnp.sum(v32 * v32, axis=1)[None, :] - 2.0 * s32 @ v32.T  # (K, V)
    if k == 1:
        return vertex_faces[_argmin_rows(d2)]
    near = smallest_k(d2, k)  # (K, k); on the product's ranks: cheaper than on differences
    return vertex_faces[near].reshape(samples.shape[0], -1)


def silhouette_residual(
    pixels: Float[Array, "V 2"],
    target: ViewTarget,
    *,
    faces=None,
    points=None,
    centroids=None,
    sharpness: float = 1.0,
    robust_px: Float[ArrayLike, ""] = 40.0,
    floor_px: float = 1.0,
    margin_px: float = 0.0,
    face_valid=None,
    point_weights=None,
    vertex_faces=None,
    n_near_vertices: int = 4,
) -> Float[Array, " r"]:
    """Residual vector (px) between a projected mesh (or point set) and one silhouette.

    **model ⊂ silhouette**: ``softplus(sharpness (sdf(p) - margin_px)) / sharpness / sqrt(n)`` for the ``n``
    model points ``p`` (the vertices ``points`` and the centroids of the faces ``centroids``);
    ~0 inside the silhouette, the distance outside.

    **silhouette ⊂ model**: ``sqrt(w_k / 2) · ρ(d_k)`` for each silhouette sample ``k``, where
    ``d_k`` is its signed distance to the nearest projected triangle (negative when a triangle
    covers it) — or, without ``faces``, its distance to the nearest point minus ``floor_px`` —
    through a softplus and a Cauchy function ``ρ`` of scale ``robust_px`` (a stem or a speck of
    segmentation noise does not drag the leaf). The nearest triangle is chosen without
    derivatives; the derivative of a hard min is the nearest one's anyway.

    The sum of squares is a mean-square distance, px². Pure JAX.

    Parameters
    ----------
    pixels : (V, 2) float
        Projected mesh vertices, px.
    target : ViewTarget
        The silhouette.
    faces : (F, 3) int, optional
        Triangles of the mesh (static NumPy array); the coverage uses them when given.
    points : (m,) int, optional
        Vertices used for the inside term (default: all).
    centroids : (f, 3) int, optional
        Triangles whose centroids are added to the inside term.
    sharpness : float
        1/px; how quickly the penalties vanish on the right side of an edge.
    robust_px : float
        Scale of the robust loss on the coverage distances, px.
    floor_px : float
        Without ``faces``: point distances below about this count as covered, px.
    margin_px : float
        Points up to about this far outside count as on the edge, px.
    face_valid : (F,) bool, optional
        Which of ``faces`` are real (padded templates carry placeholder faces).
    point_weights : (n,) float, optional
        Weights of the inside-term points (vertices, then centroids), summing to 1; default
        ``1/n`` each. Zero for placeholders.
    vertex_faces : (V, m) int, optional
        The faces around each vertex (padded with an invalid face). When given, each silhouette
        sample is measured against the faces around its ``n_near_vertices`` nearest vertices
        only, instead of against every face: the same nearest face in practice, at a fraction
        of the cost.
    n_near_vertices : int
        How many nearest vertices' faces each sample is measured against.
    """
    pts = pixels if points is None else pixels[jnp.asarray(points)]
    if centroids is not None:
        pts = jnp.concatenate([pts, jnp.mean(pixels[jnp.asarray(centroids)], axis=1)])
    n = pts.shape[0]
    sd = sample_sdf(target, pts)
    # pixel-centre sdf is +-0.5 px at the rim: a point up to half a pixel out is on the edge
    pw = jnp.full((n,), 1.0 / n) if point_weights is None else jnp.asarray(point_weights)
    r_in = jax.nn.softplus(sharpness * (sd - margin_px)) / sharpness * jnp.sqrt(pw)
    S = target.samples
    if faces is not None:
        faces = jnp.asarray(faces)
        tri = pixels[faces]  # (F, 3, 2)
        tri_ng = jax.lax.stop_gradient(tri)
        if vertex_faces is None:
            cand = jnp.broadcast_to(jnp.arange(faces.shape[0]), (S.shape[0], faces.shape[0]))
        else:
            # the faces around each sample's few nearest vertices: a triangle that covers a
            # sample, or is nearest to it, has a vertex among them (one edge length away)
            cand = nearest_faces(S, jax.lax.stop_gradient(pixels), jnp.asarray(vertex_faces), n_near_vertices)
        d2, inside = _triangle_distance2(S[:, None, :].astype(jnp.float32), tri_ng[cand].astype(jnp.float32))
        rank = jnp.where(inside, -d2, d2)  # (K, c): signed squared distance
        if face_valid is not None:
            rank = jnp.where(jnp.asarray(face_valid)[cand], rank, jnp.inf)
        k = jnp.take_along_axis(cand, _argmin_rows(rank)[:, None], axis=1)[:, 0]
        d = _per_point_jvp(triangle_distance, 0, S, tri[k])
    else:
        p_ng = jax.lax.stop_gradient(pts)
        d2 = jnp.sum((S[:, None, :] - p_ng[None, :, :]) ** 2, axis=-1)
        near = pts[jnp.argmin(d2, axis=1)]
        d = jnp.sqrt(jnp.sum((S - near) ** 2, axis=-1) + 0.25) - floor_px
    d = jax.nn.softplus(sharpness * d) / sharpness + 1e-3
    r_cov = jnp.sqrt(0.5 * target.weights) * _cauchy(d, robust_px)
    return jnp.concatenate([r_in, r_cov])


# ----------------------------------------------------------------------------- point clouds
#: Sizes of a :class:`PointTarget` (fixed, so that one compiled residual serves every cloud).
POINT_DEFAULTS = dict(n_points=2048)
#: Length of the point residual's unit, cm: distances are counted in these (a photo's pixel at
#: 40 px/cm), so that the fit's priors weigh the same against a cloud as against a photo.
POINT_UNIT_CM = 0.025


class PointTarget(eqx.Module):
    """A point cloud of one leaf, in fixed-size arrays for the residual.

    The points are stored relative to ``anchor`` (a guess of the leaf base, cm) and in units of
    ``POINT_UNIT_CM``; the fit's base offset for this target is a 3D translation in those units.

    Attributes
    ----------
    points : (N, 3) float
        Up to ``n_points`` of the cloud's points (a spatially even subset of a larger cloud),
        relative to ``anchor``, in units of ``POINT_UNIT_CM``; placeholders repeat a point.
    weights : (N,) float
        Weight of each point, summing to 1 (0 for placeholders).
    anchor : (3,) float
        World position (cm) the points are relative to.
    """

    points: Float[Array, "N 3"]
    weights: Float[Array, " N"]
    anchor: Float[Array, "3"]
    offset_dim = 3  # the base offset is a 3D translation (a class constant, not a field)

    @classmethod
    def from_points(
        cls, xyz, *, anchor, weights=None, n_points: int = POINT_DEFAULTS["n_points"], seed: int = 0
    ) -> "PointTarget":
        """Build from (M, 3) points in cm (NumPy, outside traced code): a larger cloud is thinned
        to ``n_points`` spread evenly over the leaf (one point per cell of a voxel grid sized to
        keep about that many, then at random), a smaller one padded with weight-0 copies."""
        xyz = np.asarray(xyz, dtype=float)
        w = np.ones(len(xyz)) if weights is None else np.asarray(weights, dtype=float)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) < 3:
            raise WiltfitError(f"points must be an array (N, 3) with N >= 3; got shape {xyz.shape}")
        if w.shape != (len(xyz),) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise WiltfitError("point weights must be one finite number >= 0 per point, not all 0")
        keep = w > 0
        xyz, w = xyz[keep], w[keep]
        if len(xyz) > n_points:
            pick = even_subset(xyz, n_points, seed=seed)
            xyz, w = xyz[pick], w[pick]
        n = len(xyz)
        P = np.repeat(xyz[:1], n_points, axis=0)
        P[:n] = xyz
        W = np.zeros(n_points)
        W[:n] = w / w.sum()
        a = np.asarray(anchor, dtype=float).reshape(3)
        return cls(jnp.asarray((P - a) / POINT_UNIT_CM), jnp.asarray(W), jnp.asarray(a))

    @property
    def n_samples(self) -> int:
        return int(self.points.shape[-2])


def even_subset(xyz: np.ndarray, k: int, *, seed: int = 0) -> np.ndarray:
    """Indices of ``k`` of the points ``(M, 3)``, spread evenly in space: a voxel grid whose
    cells hold about one of them each, one point per occupied cell (the cells in random order,
    so a dense patch does not outvote a sparse one), topped up at random."""
    xyz = np.asarray(xyz, dtype=float)
    M = len(xyz)
    rng = np.random.default_rng(seed)
    if M <= k:
        return np.arange(M)
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    ext = np.maximum(hi - lo, 1e-9)
    # a surface of area ~ the two largest extents' product: cells of side sqrt(area / k)
    a, b = np.sort(ext)[-2:]
    side = math.sqrt(a * b / k)
    for _ in range(8):
        cell = np.floor((xyz - lo) / side).astype(np.int64)
        # one integer per cell, in the cells' lexicographic order: np.unique's rows (axis=0)
        # in the same order, several times faster
        span = cell.max(axis=0) + 1
        key = (cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2]
        _, first = np.unique(key, return_index=True)
        if len(first) >= k:
            break
        side *= 0.8
    order = rng.permutation(len(first))
    pick = first[order][:k]
    if len(pick) < k:
        rest = np.setdiff1d(np.arange(M), pick)
        pick = np.concatenate([pick, rng.choice(rest, k - len(pick), replace=False)])
    return np.sort(pick)


def point_triangle_distance(points, tri):
    """Distance (in the points' unit) of 3D points to 3D triangles (exact: to the plane inside
    the triangle, to the nearest edge outside; a degenerate triangle is its edges).

    ``points`` (..., 3) and ``tri`` (..., 3, 3) broadcast against each other. Pure JAX."""
    return jnp.sqrt(_point_triangle_distance2(points, tri) + 1e-12)


def _point_triangle_distance2(p, tri):
    """Squared :func:`point_triangle_distance`, on each coordinate as an array of its own (as
    :func:`_triangle_distance2`)."""
    P = tuple(p[..., d] for d in range(3))
    A, B, C = (tuple(tri[..., i, d] for d in range(3)) for i in range(3))

    def sub(u, v):
        return tuple(x - y for x, y in zip(u, v))

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    def cross(u, v):
        return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])

    n = cross(sub(B, A), sub(C, A))
    nn = dot(n, n)
    h = dot(sub(P, A), n)

    def side(u, v):  # > 0 where p projects on the inner side of edge u -> v
        return dot(cross(sub(v, u), sub(P, u)), n)

    inside = (side(A, B) >= 0) & (side(B, C) >= 0) & (side(C, A) >= 0) & (nn > 1e-18)

    def seg(u, v):
        e, w = sub(v, u), sub(P, u)
        s = jnp.clip(dot(w, e) / jnp.maximum(dot(e, e), 1e-18), 0.0, 1.0)
        r = tuple(wi - s * ei for wi, ei in zip(w, e))
        return dot(r, r)

    edge = jnp.minimum(jnp.minimum(seg(A, B), seg(B, C)), seg(C, A))
    return jnp.where(inside, h * h / jnp.maximum(nn, 1e-18), edge)


def point_residual(
    vertices: Float[Array, "V 3"],
    target: PointTarget,
    *,
    faces,
    vertex_faces,
    face_valid,
    samples,
    sample_weights,
    robust: Float[ArrayLike, ""] = 20.0,
    surface_weight: float = 1.0,
    n_near_vertices: int = 1,
) -> Float[Array, " r"]:
    """Residual vector (in ``POINT_UNIT_CM``) between a 3D mesh and a point cloud, both ways.

    **points on the leaf**: ``sqrt(w_k) · ρ(d_k)`` for each point ``k``, ``d_k`` its distance
    to the nearest triangle (among the faces around its ``n_near_vertices`` nearest vertices),
    ``ρ`` a Cauchy function of scale ``robust``: outliers, a stem and a neighbouring leaf cost
    little and pull little.

    **leaf on the points**: ``sqrt(surface_weight · w_j) · ρ(e_j)`` for each leaf sample ``j``
    (the mesh points ``samples`` of weights ``sample_weights``: vertices, then face centroids),
    ``e_j`` its distance to the nearest point: a leaf reaching where there are no points costs,
    but a hole in the scan (steep parts a scanner misses) no more than ``ρ`` allows.

    ``vertices`` are in the target's frame and unit (relative to its anchor). Pure JAX.
    """
    P, w = target.points, target.weights
    faces = jnp.asarray(faces)
    v_ng = jax.lax.stop_gradient(vertices)
    tri_ng = v_ng[faces]
    cand = nearest_faces(P, v_ng, jnp.asarray(vertex_faces), n_near_vertices)  # (N, c)
    d2 = _point_triangle_distance2(P[:, None, :].astype(jnp.float32), tri_ng[cand].astype(jnp.float32))
    d2 = jnp.where(jnp.asarray(face_valid)[cand], d2, jnp.inf)
    k = jnp.take_along_axis(cand, _argmin_rows(d2)[:, None], axis=1)[:, 0]
    d = _per_point_jvp(point_triangle_distance, 0, P, vertices[faces[k]])
    r_pts = jnp.sqrt(w) * _cauchy(d, robust)

    S = samples
    s32, p32 = jax.lax.stop_gradient(S).astype(jnp.float32), P.astype(jnp.float32)
    # placeholders repeat a real point, so they never change which point is nearest
    e2 = jnp.sum(p32 * p32, axis=1)[None, :] - 2.0 * s32 @ p32.T
    near = P[_argmin_rows(e2)]
    e = jnp.sqrt(jnp.sum((S - near) ** 2, axis=-1) + 1e-6)
    r_surf = jnp.sqrt(surface_weight * sample_weights) * _cauchy(e, robust)
    return jnp.concatenate([r_pts, r_surf])
