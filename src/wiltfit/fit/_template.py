"""A template as padded arrays, and how the fit's flat parameter vector maps onto it.

The solver never closes over a template: its mesh, skeleton, binding and profile basis travel
as a :class:`TemplateArrays` pytree through ``args``, padded up to a few fixed size buckets, so
that one compiled solver serves every leaf of a bucket (any scan, any preset, any length).
Padding is inert: placeholder joints hang off the root with no vertex bound to them and no
prior on them, placeholder faces are never nearest to anything, placeholder points weigh 0.

The parameter vector ``y`` is, in order: the pose (azimuth, inclination, roll in radians, log
scale), the base pixel's offset in each view (in units of ``OFFSET_PX`` px), the profile
coefficients and the per-joint corrections ``delta``. Per-joint wilting is
``t = sigmoid(z) - t_up * sigmoid(-z - UP_SHIFT)`` of ``z = basis @ coef + delta``: the basis is
a quadratic in the arc position along the midvein, one shared quadratic for every other vein
plus an offset per vein. With ``t_up = 0`` (every joint of a photo's fit) ``t`` is eq. (1)'s, in
[0, 1] by construction. A point cloud's side-vein joints have ``t_up > 0``: ``t`` goes down to
``-t_up``, which turns the joint away from straight down, a half-blade folded up along the
midrib (a V-fold, as a wilting leaf often shows), which eq. (1) alone cannot bend. From
``z = -2`` (``t`` = 0.12) up the second term is below 3 % of the first, so a start's ``t`` means
what it did; a side vein started at ``sigmoid(z) = 0.05`` starts at ``t`` = 0.04.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Bool, Float, Int

__all__ = ["TemplateArrays", "Layout", "N_POSE", "OFFSET_PX", "UP_SHIFT", "bucket_sizes", "t_of_z", "dt_dz"]

#: Where the upward turn of a joint with ``t_up > 0`` sets in, in ``z`` (see the module docstring).
UP_SHIFT = 7.0


def t_of_z(z, t_up, xp=None):
    """Per-joint ``t`` of ``z``: ``sigmoid(z) - t_up * sigmoid(-z - UP_SHIFT)`` (``xp``: the
    array module, ``jax.numpy`` by default; NumPy for the result's arithmetic)."""
    if xp is None:
        import jax

        return jax.nn.sigmoid(z) - t_up * jax.nn.sigmoid(-z - UP_SHIFT)
    sig = lambda x: 1.0 / (1.0 + xp.exp(-x))  # noqa: E731
    with np.errstate(over="ignore"):  # exp(-x) = inf far out: the sigmoid is 0 there, exactly
        return sig(z) - t_up * sig(-z - UP_SHIFT)


def dt_dz(z, t_up) -> np.ndarray:
    """``d t / d z`` of :func:`t_of_z` (NumPy)."""
    with np.errstate(over="ignore"):  # far out exp = inf, and the sigmoid 0 or 1, exactly
        a = 1.0 / (1.0 + np.exp(-z))
        b = 1.0 / (1.0 + np.exp(z + UP_SHIFT))
    return a * (1.0 - a) + t_up * b * (1.0 - b)

N_POSE = 4  # azimuth, inclination, roll (rad), log scale
OFFSET_PX = 10.0  # px per unit of the base-offset parameters
#: Points of the inside term: up to this many vertices and as many face centroids.
N_INSIDE = 200

# Few, coarse buckets: each is one compile (tens of seconds), each fit costs the bucket's size
# (the skeleton's most: the pose is a chain; the mesh's little: its search is one product).
_JOINT_BUCKETS = (32, 80, 160, 320, 640)
_MESH_BUCKETS = (512, 1024, 2048, 4096, 8192)
_COEF_BUCKETS = (16, 32, 64)


def _ceil_bucket(n: int, buckets, step: int) -> int:
    for b in buckets:
        if n <= b:
            return b
    return int(step * np.ceil(n / step))


def bucket_sizes(n_joints: int, n_vertices: int, n_faces: int, n_coef: int) -> dict:
    """The padded sizes a template of these sizes compiles at."""
    return dict(
        joints=_ceil_bucket(n_joints, _JOINT_BUCKETS, 128),
        vertices=_ceil_bucket(n_vertices, _MESH_BUCKETS, 4096),
        faces=_ceil_bucket(n_faces, tuple(2 * b for b in _MESH_BUCKETS), 8192),
        coef=_ceil_bucket(n_coef, _COEF_BUCKETS, 64),
    )


#: Faces listed around each vertex of a padded template (one shape for every template: a hub
#: vertex with more keeps its largest; its smaller ones are also around their other corners).
VALENCE = 16


def _faces_near_vertices(
    faces: np.ndarray, n_vertices: int, V: int, fill: int, pad: bool, vertices: np.ndarray | None = None
) -> np.ndarray:
    """``(V, m)`` faces around each vertex, filled with face ``fill``; ``m`` is ``VALENCE`` when
    padded (the largest faces of a vertex with more, by area when ``vertices`` are given)."""
    around = [[] for _ in range(n_vertices)]
    for fi, f in enumerate(faces):
        for vi in f:
            around[vi].append(fi)
    M = VALENCE if pad else max(max((len(x) for x in around), default=1), 1)
    if vertices is not None and len(faces):
        a, b, c = (vertices[faces[:, k], :2] for k in range(3))
        area = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    else:
        area = np.zeros(len(faces))
    out = np.full((V, M), fill, dtype=np.int64)
    for v, fs in enumerate(around):
        if len(fs) > M:
            fs = sorted(fs, key=lambda fi: -area[fi])[:M]
        out[v, : len(fs)] = fs
    return out


class TemplateArrays(eqx.Module):
    """A template's arrays for the traced residual, padded to a size bucket.

    Attributes
    ----------
    rest : (J, 3) float
        Rest joints, cm (placeholders: the root plus a unit step along +X).
    parent : (J,) int
        Parents (placeholders hang off the root).
    vertices : (V, 3) float
        Rest mesh vertices, cm.
    bind_joints, bind_weights : (V, k)
        Binding (placeholder vertices follow the root).
    faces : (F, 3) int
        Triangles (placeholders: ``(0, 0, 0)``).
    face_valid : (F,) bool
    inside_idx : (N_INSIDE,) int
        Vertices of the inside term.
    inside_faces : (N_INSIDE, 3) int
        Triangles whose centroids join the inside term.
    inside_w : (2 N_INSIDE,) float
        Weights of those points (vertices, then centroids), summing to 1.
    basis : (J, C) float
        Profile basis: ``z = basis @ coef + delta``.
    coef_valid : (C,) bool
    d2 : (R, J) float
        Second differences along each vein (rows of placeholders are zero).
    joint_valid : (J,) bool
        Real joints other than the root.
    t_up : (J,) float
        How far below 0 each joint's ``t`` may go (0: eq. (1)'s range; see the module docstring).
    restart_from : (J,) int
        For stage 4: the joint whose ``z`` each joint takes (the branching joint for side-vein
        joints, itself otherwise).
    vertex_faces : (V, m) int
        The faces around each vertex, padded with a placeholder face: with those of a sample's
        four nearest vertices, the candidates for its nearest triangle.
    length : () float
        The template's base-to-tip length, cm.
    """

    rest: Float[Array, "J 3"]
    parent: Int[Array, " J"]
    vertices: Float[Array, "V 3"]
    bind_joints: Int[Array, "V k"]
    bind_weights: Float[Array, "V k"]
    faces: Int[Array, "F 3"]
    face_valid: Bool[Array, " F"]
    inside_idx: Int[Array, " P"]
    inside_faces: Int[Array, "P 3"]
    inside_w: Float[Array, " Q"]
    basis: Float[Array, "J C"]
    coef_valid: Bool[Array, " C"]
    d2: Float[Array, "R J"]
    joint_valid: Bool[Array, " J"]
    t_up: Float[Array, " J"]
    restart_from: Int[Array, " J"]
    vertex_faces: Int[Array, "V m"]
    length: Float[Array, ""]


class Layout:
    """One template's layout (NumPy, built once): its veins, profile basis, padded arrays and
    the slices of the parameter vector.

    Parameters
    ----------
    model : LeafModel
        The template.
    n_views : int
        Views fitted jointly (or 1 for a point cloud).
    offset_dim : int
        Base-offset parameters per view: 2 (a pixel shift, photos) or 3 (a translation,
        point clouds).
    fold_up : float
        ``t_up`` of every side-vein joint (the midvein's is 0): how far a half-blade may fold up
        (see the module docstring). 0, eq. (1) alone, for photos.
    pad : bool
        Pad to the size bucket (the default); ``False`` keeps the template's own sizes (one
        compiled solver for this template alone).
    """

    def __init__(self, model, n_views: int, *, pad: bool = True, offset_dim: int = 2, fold_up: float = 0.0):
        skel = model.skeleton
        n = skel.n_joints
        rest = np.asarray(skel.rest, dtype=float)
        parent = np.asarray(skel.parent)
        veins = [skel.vein_joints(k) for k in range(len(skel.vein_names))]
        veins = [v for v in veins if v.size >= 2]
        self.veins = veins
        self.n_joints = n
        self.n_views = n_views
        self.offset_dim = int(offset_dim)
        s = np.zeros(n)  # arc position along the joint's own vein, 0 at its start, 1 at its end
        own = np.zeros(n, dtype=int)
        for k, idx in enumerate(veins):
            seg = np.linalg.norm(np.diff(rest[idx], axis=0), axis=1)
            cum = np.concatenate([[0.0], np.cumsum(seg)]) / max(seg.sum(), 1e-9)
            s[idx[1:]] = cum[1:]
            own[idx[1:]] = k
        self.arc = s
        self.vein_of_joint = own
        n_other = len(veins) - 1
        n_coef = 3 + (3 + n_other if n_other > 0 else 0)
        self.n_coef_used = n_coef
        verts = np.asarray(model.vertices, dtype=float)
        faces = np.asarray(model.faces, dtype=np.int64)
        b = model.binding
        if pad:
            size = bucket_sizes(n, verts.shape[0], faces.shape[0], n_coef)
        else:
            size = dict(joints=n, vertices=verts.shape[0], faces=faces.shape[0] + 1, coef=n_coef)
        J, V, F, C = size["joints"], size["vertices"], size["faces"], size["coef"]
        self.size = size
        self.n_coef = C

        basis = np.zeros((J, C))
        for j in range(1, n):
            k = own[j]
            q = np.array([1.0, s[j] - 0.5, (s[j] - 0.5) ** 2 - 1.0 / 12.0])
            if k == 0:
                basis[j, 0:3] = q
            else:
                basis[j, 3:6] = q
                basis[j, 6 + (k - 1)] = 1.0
        self.basis = basis
        rows = []
        for idx in veins:
            for a, bb, c in zip(idx[:-2], idx[1:-1], idx[2:]):
                r = np.zeros(J)
                r[[a, bb, c]] = [1.0, -2.0, 1.0]
                rows.append(r)
        R = max(len(rows), 1)
        R_pad = max(J, R) if pad else R  # a vein of n joints has n - 2 rows: never more than J
        d2 = np.zeros((R_pad, J))
        if rows:
            d2[: len(rows)] = np.array(rows)
        self.n_smooth = len(rows)

        rest_p = np.zeros((J, 3))
        rest_p[:n] = rest
        rest_p[n:] = rest[0] + np.array([1.0, 0.0, 0.0])
        parent_p = np.zeros(J, dtype=np.int64)
        parent_p[:n] = parent
        parent_p[0] = -1
        verts_p = np.zeros((V, 3))
        verts_p[: verts.shape[0]] = verts
        # placeholder vertices far away (bound to the root): never a sample's nearest vertex
        verts_p[verts.shape[0] :] = verts[0] + np.array([1e4, 1e4, 0.0])
        k = b.joints.shape[1]
        bj = np.zeros((V, k), dtype=np.int64)
        bj[: verts.shape[0]] = b.joints
        bw = np.zeros((V, k))
        bw[: verts.shape[0]] = b.weights
        bw[verts.shape[0] :, 0] = 1.0
        faces_p = np.zeros((F, 3), dtype=np.int64)
        faces_p[: faces.shape[0]] = faces
        fvalid = np.zeros(F, dtype=bool)
        fvalid[: faces.shape[0]] = True
        # inside-term points: vertices and face centroids, evenly spread (farthest points)
        nv = min(verts.shape[0], N_INSIDE)
        pts = _farthest_points(verts[:, :2], nv) if nv < verts.shape[0] else np.arange(verts.shape[0])
        cen = verts[faces].mean(axis=1)
        nf = min(faces.shape[0], N_INSIDE)
        pick = _farthest_points(cen[:, :2], nf) if nf < faces.shape[0] else np.arange(faces.shape[0])
        P = N_INSIDE if pad else max(pts.size, pick.size)
        in_idx = np.zeros(P, dtype=np.int64)
        in_idx[: pts.size] = pts
        in_faces = np.zeros((P, 3), dtype=np.int64)
        in_faces[: pick.size] = faces[pick]
        w = np.zeros(2 * P)
        w[: pts.size] = 1.0
        w[P : P + pick.size] = 1.0
        w /= w.sum()
        jvalid = np.zeros(J, dtype=bool)
        jvalid[1:n] = True
        cvalid = np.zeros(C, dtype=bool)
        cvalid[:n_coef] = True
        # faces around each vertex, padded with the (invalid) placeholder face F - 1: a
        # silhouette sample's nearest triangle is among those of its few nearest vertices
        vf = _faces_near_vertices(faces, verts.shape[0], V, F - 1 if F > faces.shape[0] else 0, pad, verts)
        restart = np.arange(J)
        for v in veins[1:]:
            restart[v[1:]] = v[0]
        t_up = np.zeros(J)
        for v in veins[1:]:
            t_up[v[1:]] = float(fold_up)
        self.arrays = TemplateArrays(
            rest=jax.device_put(rest_p), parent=jax.device_put(parent_p), vertices=jax.device_put(verts_p),
            bind_joints=jax.device_put(bj), bind_weights=jax.device_put(bw), faces=jax.device_put(faces_p),
            face_valid=jax.device_put(fvalid), inside_idx=jax.device_put(in_idx), inside_faces=jax.device_put(in_faces),
            inside_w=jax.device_put(w), basis=jax.device_put(basis), coef_valid=jax.device_put(cvalid), d2=jax.device_put(d2),
            joint_valid=jax.device_put(jvalid), t_up=jax.device_put(t_up), restart_from=jax.device_put(restart), vertex_faces=jax.device_put(vf),
            length=jax.device_put(float(model.length_cm)),
        )
        self.n_params = N_POSE + self.offset_dim * n_views + C + J
        self.symmetric = _mirror_symmetric(verts, rest, float(model.length_cm))

    # slices of the flat parameter vector
    @property
    def coef_start(self) -> int:
        return N_POSE + self.offset_dim * self.n_views

    def split(self, y):
        p = y[..., :N_POSE]
        off = y[..., N_POSE : self.coef_start] * OFFSET_PX
        off = off.reshape(off.shape[:-1] + (self.n_views, self.offset_dim))
        coef = y[..., self.coef_start : self.coef_start + self.n_coef]
        delta = y[..., self.coef_start + self.n_coef :]
        return p, off, coef, delta

    def pack(self, az, inc, roll, log_scale, offsets, coef, delta) -> np.ndarray:
        coef = np.asarray(coef, dtype=float)
        delta = np.asarray(delta, dtype=float)
        c = np.zeros(self.n_coef)
        c[: coef.size] = coef
        d = np.zeros(self.size["joints"])
        d[: delta.size] = delta
        return np.concatenate([[az, inc, roll, log_scale], np.ravel(offsets) / OFFSET_PX, c, d])

    def z_of(self, y) -> np.ndarray:
        """Per-joint ``z`` (NumPy) of a parameter vector."""
        _, _, coef, delta = self.split(np.asarray(y, dtype=float))
        return self.basis @ coef + delta

    def with_z(self, y, z) -> np.ndarray:
        """``y`` with its profile folded into per-joint corrections equal to ``z``."""
        p, off, _, _ = self.split(np.asarray(y, dtype=float))
        return self.pack(*p, off, np.zeros(self.n_coef), z)

    def profile(self, mid: tuple[float, float, float], other: tuple[float, float, float] | None = None) -> np.ndarray:
        """Profile coefficients: the midvein's and the other veins' quadratics (constant,
        slope, curvature in the arc position), no per-vein offsets."""
        c = np.zeros(self.n_coef)
        c[0:3] = mid
        if self.n_coef_used > 3:
            c[3:6] = mid if other is None else other
        return c


def _mirror_symmetric(verts: np.ndarray, rest: np.ndarray, length: float) -> bool:
    """Whether the flat leaf (mesh vertices and joints) is its own mirror image in Y, as the
    presets are: then a side view's two mirror-image fits are the same fit."""
    from scipy.spatial import cKDTree

    tol = 1e-6 * max(length, 1e-9)
    for pts in (verts[:, :2], rest[:, :2]):
        if cKDTree(pts).query(pts * np.array([1.0, -1.0]))[0].max() > tol:
            return False
    return True


def _farthest_points(xy: np.ndarray, k: int) -> np.ndarray:
    chosen = [0]
    d = np.linalg.norm(xy - xy[0], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(xy - xy[i], axis=1))
    return np.sort(np.array(chosen))
