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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._errors import WiltfitError
from .camera import OrthographicCamera, PinholeCamera
from .silhouette import signed_distance

__all__ = ["ViewTarget", "signed_distance", "silhouette_residual", "sample_sdf", "triangle_distance", "DEFAULTS"]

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
            jnp.asarray(patch),
            jnp.asarray(origin),
            jnp.asarray(cell),
            jnp.asarray(samples),
            jnp.asarray(weights),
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
    ranking of :func:`triangle_distance` without its square roots."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    area = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])
    sgn = jnp.where(area >= 0, 1.0, -1.0)

    def seg(p, q):
        e = q - p
        w = samples - p
        ee = jnp.sum(e * e, axis=-1)
        s = jnp.clip(jnp.sum(w * e, axis=-1) / jnp.maximum(ee, 1e-12), 0.0, 1.0)
        r = w - s[..., None] * e
        side = sgn * (e[..., 0] * w[..., 1] - e[..., 1] * w[..., 0])  # > 0 on the inner side
        return jnp.sum(r * r, axis=-1), side

    d1, s1 = seg(a, b)
    d2, s2 = seg(b, c)
    d3, s3 = seg(c, a)
    inside = (s1 > 0) & (s2 > 0) & (s3 > 0) & (jnp.abs(area) > 1e-9)
    return jnp.minimum(jnp.minimum(d1, d2), d3), inside


def _argmin_rows(x):
    """``argmin(x, axis=1)`` (first of ties) by two ``min`` reductions: several times faster
    than XLA's arg-reduction on CPU."""
    m = jnp.min(x, axis=1, keepdims=True)
    idx = jnp.arange(x.shape[1], dtype=jnp.int32)[None, :]
    return jnp.min(jnp.where(x <= m, idx, x.shape[1]), axis=1)


def _near_faces(samples, vertices, vertex_faces, k: int):
    """``(K, k m)`` candidate faces of each sample: those listed for its ``k`` nearest vertices."""
    s32, v32 = samples.astype(jnp.float32), vertices.astype(jnp.float32)  # a search: single precision
    # |v|^2 - 2 s.v ranks the vertices by distance like |s - v|^2, as one matrix product
    d2 = jnp.sum(v32 * v32, axis=1)[None, :] - 2.0 * s32 @ v32.T  # (K, V)
    if k == 1:
        return vertex_faces[_argmin_rows(d2)]
    _, near = jax.lax.top_k(-d2, k)  # (K, k); on the product's ranks: cheaper than on differences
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
            cand = _near_faces(S, jax.lax.stop_gradient(pixels), jnp.asarray(vertex_faces), n_near_vertices)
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
