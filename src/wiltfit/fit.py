"""Fitting the wilting model to photographs: per-joint t and the leaf's pose from silhouettes.

The unknowns are the leaf's pose in the photo (azimuth, inclination, roll, a scale, and per view
the pixel of the leaf base) and the per-joint wilting parameter ``t = sigmoid(z)``, in [0, 1] by
construction. ``z`` is a low-dimensional profile along each vein (a quadratic in the arc
position for the midvein; one shared quadratic plus an offset per vein for the others) plus a
per-joint correction. The fit is coarse-to-fine and uses one compiled solver throughout:

1. from a flat leaf and a few starting poses (three inclinations), pose + profiles (the
   per-joint corrections pinned at zero by a stiff prior); a side view cannot tell a leaf from
   its mirror image in Y: for a leaf that is its own mirror image (the presets) the best
   result's mirror image is weighed by one residual evaluation, otherwise (a scan) both mirror
   images of every start are solved;
2. from the best of those, everything, with a weak prior and smoothness along each vein;
3. from there, the same with a sharper residual (the softplus of the chamfer at 4/px instead
   of 1/px) and priors a hundred times weaker, to place the leaf's edge to a fraction of a
   pixel;
4. once more from there with every vein but the midvein restarted from the t of the joint it
   branches from; the lower cost wins. A side vein's tip is often caught wilted far more than
   the rest of the vein (its lamina hides inside the silhouette, where nothing pulls it back),
   and the restart frees it.

The residual (:mod:`wiltfit.residual`) is a two-sided chamfer between the projected mesh
vertices and each view's silhouette, in px, minimised with ``optimistix.least_squares``
(Levenberg–Marquardt unless told otherwise, its damped normal equations solved by Cholesky).
Changing data — the silhouettes, the stage weights and sharpness, a warm start — travel through
``args``, so a template compiles once for all photos and stages.

Results carry the fitted t and pose, the rms residual (px), the IoU between the rendered fit
and each silhouette, standard errors from the Jacobian, the deformed mesh (world frame: +Z up,
leaf base at the origin) and the traits of :func:`wiltfit.traits.leaf_traits`. A fit that does
not explain the silhouette comes back with ``converged=False`` and a message, never NaN traits.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Bool, Float

from ._errors import WiltfitError
from .camera import OrthographicCamera, PinholeCamera, gravity_in_leaf, leaf_rotation, side_camera, top_camera
from .residual import ViewTarget, silhouette_residual

__all__ = ["FitResult", "View", "fit_views", "fit_photo", "fit_series", "fit_batch", "render_mask", "iou"]

#: A fit whose rendered leaf overlaps its silhouette less than this (IoU) is not converged.
#: Measured on synthetic side views: right fits 0.86-0.99 (0.80-0.92 with a template from a
#: scan), fits in a wrong pose (a segmentation that lost the thin tip) 0.53-0.73.
MIN_IOU = 0.8
_N_POSE = 4  # azimuth, inclination, roll (rad), log scale
_OFF = 10.0  # px per unit of the image-offset parameters


# ----------------------------------------------------------------------------- template data
class _Layout:
    """How the flat parameter vector maps to pose and per-joint z (NumPy, built once)."""

    def __init__(self, model, n_views: int, max_points: int):
        skel = model.skeleton
        n = skel.n_joints
        self.n_joints = n
        self.n_views = n_views
        names = skel.vein_names
        rest = np.asarray(skel.rest, dtype=float)
        veins = [skel.vein_joints(k) for k in range(len(names))]
        veins = [v for v in veins if v.size >= 2]
        self.veins = veins
        # arc position of each joint along its own vein, 0 at the vein's start, 1 at its end
        s = np.zeros(n)
        own = np.zeros(n, dtype=int)
        for k, idx in enumerate(veins):
            seg = np.linalg.norm(np.diff(rest[idx], axis=0), axis=1)
            cum = np.concatenate([[0.0], np.cumsum(seg)]) / max(seg.sum(), 1e-9)
            s[idx[1:]] = cum[1:]
            own[idx[1:]] = k
        n_other = len(veins) - 1
        # coefficients: midvein (a, b, c), shared other veins (a, b, c), one offset per other vein
        self.n_coef = 3 + (3 + n_other if n_other > 0 else 0)
        B = np.zeros((n, self.n_coef))
        for j in range(1, n):
            k = own[j]
            q = np.array([1.0, s[j] - 0.5, (s[j] - 0.5) ** 2 - 1.0 / 12.0])
            if k == 0:
                B[j, 0:3] = q
            else:
                B[j, 3:6] = q
                B[j, 6 + (k - 1)] = 1.0
        self.B = B
        # second differences of the per-joint corrections along every vein (start joint included)
        rows = []
        for idx in veins:
            for a, b, c in zip(idx[:-2], idx[1:-1], idx[2:]):
                r = np.zeros(n)
                r[[a, b, c]] = [1.0, -2.0, 1.0]
                rows.append(r)
        self.D2 = np.array(rows) if rows else np.zeros((0, n))
        self.n_params = _N_POSE + 2 * n_views + self.n_coef + n
        # model points used in the residual: vertices and face centroids (or even subsets of a
        # dense mesh), so that the coverage distance has a small floor
        verts = np.asarray(model.mesh.vertices, dtype=float)
        faces = np.asarray(model.mesh.faces)
        nv = min(verts.shape[0], max_points // 2)
        self.points = _farthest_points(verts[:, :2], nv) if nv < verts.shape[0] else np.arange(verts.shape[0])
        cen = verts[faces].mean(axis=1)
        nf = min(faces.shape[0], max_points - nv)
        pick = _farthest_points(cen[:, :2], nf) if nf < faces.shape[0] else np.arange(faces.shape[0])
        self.faces = faces[pick]
        self.n_points = self.points.size + self.faces.shape[0]
        self.vein_of_joint = own
        self.symmetric = _mirror_symmetric(verts, rest, float(model.length_cm))

    # slices of the flat parameter vector
    def split(self, y):
        p = y[:_N_POSE]
        off = y[_N_POSE : _N_POSE + 2 * self.n_views].reshape(self.n_views, 2) * _OFF
        c0 = _N_POSE + 2 * self.n_views
        coef = y[c0 : c0 + self.n_coef]
        delta = y[c0 + self.n_coef :]
        return p, off, coef, delta

    def z(self, coef, delta):
        return jnp.asarray(self.B) @ coef + delta

    def pack(self, az, inc, roll, log_scale, offsets, coef, delta) -> np.ndarray:
        return np.concatenate([[az, inc, roll, log_scale], np.ravel(offsets) / _OFF, coef, delta])

    def start(self, az, inc) -> np.ndarray:
        """Stage 1's start: azimuth and inclination (rad), no roll, the template's scale, the
        base at each camera's anchor and a flat profile, t = sigmoid(-2) ~ 0.12 on every vein."""
        coef = np.zeros(self.n_coef)
        coef[0] = -2.0
        if self.n_coef > 3:
            coef[3] = -2.0
        return self.pack(az, inc, 0.0, 0.0, np.zeros((self.n_views, 2)), coef, np.zeros(self.n_joints))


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


# ----------------------------------------------------------------------------- the residual
def _pose_from_params(p):
    R = leaf_rotation(jnp.rad2deg(p[0]), jnp.rad2deg(p[1]), jnp.rad2deg(p[2]))
    return R, jnp.exp(p[3])


def _make_residual(model, layout: _Layout):
    """Residual ``fn(ys, args)`` of the scaled parameters, and ``world_points(y)``."""
    pts = np.asarray(layout.points)
    fcs = np.asarray(layout.faces)
    all_faces = np.asarray(model.mesh.faces)
    D2 = jnp.asarray(layout.D2)
    n = layout.n_joints

    def world_points(y):
        p, off, coef, delta = layout.split(y)
        R, scale = _pose_from_params(p)
        t = jax.nn.sigmoid(layout.z(coef, delta))
        verts = model.deform_vertices(t, down=gravity_in_leaf(R))
        return scale * (verts @ R.T), off

    def fn(ys, args):
        # the solver works on ys = y * colscale (Jacobian columns of similar size: LM damps
        # every parameter alike)
        y = ys / args["colscale"]
        targets, w = args["targets"], args["weights"]
        world, off = world_points(y)
        res = []
        for k, tg in enumerate(targets):
            px = tg.camera.project(world) + off[k]
            res.append(
                silhouette_residual(
                    px, tg, faces=all_faces, points=pts, centroids=fcs, robust_px=args["robust_px"][k],
                    sharpness=args["sharpness"],
                )
                * args["view_weight"][k]
            )
        p, _, coef, delta = layout.split(y)
        z = layout.z(coef, delta)[1:]
        res += [
            jnp.sqrt(w["delta"] / n) * delta[1:],
            jnp.sqrt(w["smooth"] / max(D2.shape[0], 1)) * (D2 @ delta),
            jnp.sqrt(w["z"] / n) * (z - w["z_center"]),
            jnp.sqrt(w["shape"]) * coef[jnp.array([1, 2])],
            jnp.array([w["roll"] * p[2], w["scale"] * p[3]]),
            # a base pixel the user gave stays near where they put it (px)
            jnp.sqrt(w["offset"]) * jnp.ravel(off) * args["base_known"],
            jnp.sqrt(w["ref"] / n) * (y[_N_POSE + 2 * layout.n_views :] - args["y_ref"][_N_POSE + 2 * layout.n_views :]),
        ]
        return jnp.concatenate(res)

    return fn, world_points


_SOLVERS = {
    # The damped normal equations (n_params x n_params, SPD for any damping > 0) by Cholesky:
    # half the time per step of a QR of the tall damped Jacobian, same iterates here.
    "levenberg-marquardt": lambda rtol, atol: optx.LevenbergMarquardt(
        rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky())
    ),
    "dogleg": lambda rtol, atol: optx.Dogleg(rtol=rtol, atol=atol),
    "gauss-newton": lambda rtol, atol: optx.GaussNewton(rtol=rtol, atol=atol),
    "bfgs": lambda rtol, atol: optx.BFGS(rtol=rtol, atol=atol),
}


class _Compiled:
    """One template's compiled residual and solver, shared by every fit with it."""

    def __init__(self, model, n_views, solver, max_steps, max_points, rtol, atol):
        self.layout = _Layout(model, n_views, max_points)
        fn, world = _make_residual(model, self.layout)
        if isinstance(solver, str):
            if solver not in _SOLVERS:
                raise WiltfitError(f"solver must be one of {sorted(_SOLVERS)} or an optimistix solver; got {solver!r}")
            solver = _SOLVERS[solver](rtol, atol)
        self.fn = jax.jit(fn)

        def solve(y0, args):
            sol = optx.least_squares(fn, solver, y0, args=args, max_steps=max_steps, throw=False)
            r = fn(sol.value, args)
            return sol.value, sol.result._value, sol.stats["num_steps"], jnp.sum(r * r)

        self.solve = jax.jit(solve)
        self.solve_batch = jax.jit(jax.vmap(solve))
        self.loss = jax.jit(lambda y, a: jnp.sum(fn(y, a) ** 2))
        self.jac = jax.jit(jax.jacfwd(fn))
        self.world = jax.jit(world)
        t_of = lambda y: jax.nn.sigmoid(self.layout.z(*self.layout.split(y)[2:]))  # noqa: E731
        self.t_of = jax.jit(t_of)
        self.t_jac = jax.jit(jax.jacfwd(t_of))


_CACHE: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()
_ID_CACHE: dict[int, tuple[Any, dict]] = {}


def _compiled(model, n_views, solver, max_steps, max_points=400, rtol=1e-4, atol=1e-4) -> _Compiled:
    key = (n_views, solver if isinstance(solver, str) else id(solver), max_steps, max_points, rtol, atol)
    try:
        per_model = _CACHE.setdefault(model, {})
    except TypeError:  # not weak-referenceable: keep it alive by identity
        ent = _ID_CACHE.get(id(model))
        if ent is None or ent[0] is not model:
            ent = (model, {})
            _ID_CACHE[id(model)] = ent
        per_model = ent[1]
    if key not in per_model:
        per_model[key] = _Compiled(model, n_views, solver, max_steps, max_points, rtol, atol)
    return per_model[key]


# ----------------------------------------------------------------------------- views & results
@dataclass(frozen=True, eq=False)
class View:
    """One photo's silhouette and camera.

    Attributes
    ----------
    mask : (H, W) bool
        The leaf's silhouette.
    camera : OrthographicCamera or PinholeCamera
        Its camera; an orthographic camera's anchor is (a guess of) the leaf base's pixel.
    sdf : (H, W) float, optional
        Signed distance of ``mask``, px, negative inside (computed when absent).
    base_known : bool
        Whether the anchor is the user's base pixel (else a guess from the silhouette).
    """

    mask: Bool[np.ndarray, "H W"]
    camera: OrthographicCamera | PinholeCamera
    sdf: np.ndarray | None = None
    base_known: bool = True

    @classmethod
    def orthographic(cls, mask, *, px_per_cm: float, view: str = "side", base=None, sdf=None) -> "View":
        """A side or top view with a scale (px/cm) and the base pixel (guessed when ``None``)."""
        m = _check_mask(mask)
        if view not in ("side", "top"):
            raise WiltfitError(f"view must be 'side' or 'top'; got {view!r}")
        known = base is not None
        b = guess_base(m, view) if base is None else np.asarray(base, dtype=float)
        make = side_camera if view == "side" else top_camera
        return cls(m, make(px_per_cm, b), sdf, known)

    @property
    def view(self) -> str:
        return self.camera.view if isinstance(self.camera, OrthographicCamera) else "pinhole"


def _check_mask(mask) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim != 2:
        raise WiltfitError(f"mask must have shape (H, W); got ndim {m.ndim}")
    if m.dtype != bool:
        raise WiltfitError(f"mask must be a bool array; got dtype {m.dtype}")
    if m.sum() < 10:
        raise WiltfitError("the silhouette is empty: no leaf was found in the photo")
    return m


def guess_base(mask: Bool[np.ndarray, "H W"], view: str = "side") -> np.ndarray:
    """A first guess of the leaf base's pixel: the silhouette's end nearest the image's left
    (leaves are photographed tip to the right, +X), at the middle of that end's rows."""
    rows, cols = np.nonzero(mask)
    u0 = cols.min()
    width = cols.max() - u0 + 1
    near = cols <= u0 + max(2, 0.03 * width)
    return np.array([float(u0), float(np.mean(rows[near]))])


def render_mask(pixels: Float[np.ndarray, "V 2"], faces, shape: tuple[int, int], *, supersample: int = 4) -> np.ndarray:
    """Rasterise projected triangles (px) into an ``(H, W)`` bool mask (OpenCV).

    A pixel is on when at least half of it is covered, measured on a ``supersample``-times finer
    grid; pixel centres sit at integer ``(u, v)``.
    """
    import cv2

    H, W = shape
    S = int(supersample)
    img = np.zeros((H * S, W * S), dtype=np.uint8)
    q = (np.asarray(pixels, dtype=float) + 0.5) * S - 0.5
    if not np.all(np.isfinite(q)):
        return np.zeros(shape, dtype=bool)
    q = np.round(np.clip(q, -4 * W * S, 4 * W * S + 4 * H * S) * 16).astype(np.int32)
    for f in np.asarray(faces):
        cv2.fillConvexPoly(img, q[f], 1, lineType=cv2.LINE_8, shift=4)
    cov = cv2.resize(img.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    return cov >= 0.5


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks."""
    u = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / u) if u else 0.0


@dataclass(eq=False)
class FitResult:
    """The outcome of a fit.

    Attributes
    ----------
    t : (n,) float
        Fitted per-joint wilting parameter, in [0, 1] (``t[0]``, the base, is unused).
    t_se : (n,) float
        Standard errors of ``t`` from the Jacobian at the solution.
    pose : dict
        ``azimuth_deg``, ``inclination_deg``, ``roll_deg``, ``scale`` and ``base_px`` (the leaf
        base's pixel in each view). From a side view alone the inclination trades off against
        the wilting of the first midvein joint (nearly the same shape): read the shape and the
        traits rather than the inclination alone.
    pose_se : dict
        Standard errors of the pose entries (degrees, scale, px).
    residual_px : float
        Root-mean-square silhouette residual, px.
    iou : float
        Smallest IoU between the rendered fit and a view's silhouette.
    iou_per_view : list of float
    converged : bool
        The solver succeeded and the fit explains the silhouette (IoU ≥ ``MIN_IOU``).
    result : optimistix.RESULTS
        The solver's own verdict on the final stage.
    message : str
        Why a fit is not converged ("" when it is).
    steps : int
        Solver steps over all stages and starts.
    vertices : (V, 3) float
        Deformed mesh vertices in the world frame (cm, +Z up, leaf base at the origin).
    joints : (n, 3) float
        Deformed joint positions, world frame.
    mesh : trimesh.Trimesh
        The deformed mesh (same faces and UVs as the template).
    traits : LeafTraits or None
        Traits of the fitted leaf (``None`` only if the fit produced no finite shape).
    masks : list of (H, W) bool
        The rendered fit in each view.
    params : (p,) float
        The raw parameter vector (for warm starts).
    """

    t: np.ndarray
    t_se: np.ndarray
    pose: dict
    pose_se: dict
    residual_px: float
    iou: float
    iou_per_view: list
    converged: bool
    result: Any
    message: str
    steps: int
    vertices: np.ndarray
    joints: np.ndarray
    mesh: Any
    traits: Any
    masks: list = field(repr=False, default_factory=list)
    params: np.ndarray = field(repr=False, default=None)
    pixels: list = field(repr=False, default_factory=list)

    def as_dict(self) -> dict:
        """JSON-ready summary (plain floats and lists)."""
        traits = self.traits.as_dict() if self.traits is not None else None
        return {
            "traits": traits,
            "iou": float(self.iou),
            "iou_per_view": [float(x) for x in self.iou_per_view],
            "t": [float(x) for x in self.t],
            "t_se": [float(x) for x in self.t_se],
            "pose": _jsonable(self.pose),
            "pose_se": _jsonable(self.pose_se),
            "residual_px": float(self.residual_px),
            "converged": bool(self.converged),
            "result": _result_text(self.result),
            "message": self.message,
            "steps": int(self.steps),
        }


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in d]
    return float(d)


# ----------------------------------------------------------------------------- fitting
# stage 1 pins roll and scale harder: on a nearly edge-on side view a smaller, rolled leaf can
# mimic the silhouette of a wrongly turned one (a wrong-pose local minimum)
_STAGE1 = dict(delta=100.0, smooth=1.0, z=0.02, z_center=0.0, shape=0.002, roll=5.0, scale=30.0, ref=0.0, offset=0.02)
_STAGE2 = dict(delta=0.02, smooth=0.5, z=0.02, z_center=0.0, shape=0.002, roll=0.5, scale=10.0, ref=0.0, offset=0.02)
# stage 3 sharpens the residual's softplus (1/px; stages 1 and 2 use 1) so that points on the
# right side of an edge cost ~nothing, and weakens the shape priors (x this factor): from the
# true state, this residual's minimum keeps the rendered leaf at IoU 0.97-0.99 with its mask.
# Scale is held to the template's length (a 5 % change costs 0.25 px^2) and a base pixel the
# user gave to within a few px (``offset``, per px^2).
_REFINE_SHARPNESS = 4.0  # 1/px (a further stage at 8/px measured no better)
_REFINE_PRIOR = 0.01


def _args(targets, weights, y_ref, robust, view_weight, colscale=None, sharpness=1.0, base_known=None):
    y_ref = np.asarray(y_ref, dtype=float)
    return dict(
        sharpness=jnp.asarray(sharpness, dtype=float),
        colscale=jnp.ones_like(jnp.asarray(y_ref)) if colscale is None else jnp.asarray(colscale),
        targets=tuple(targets),
        weights={k: jnp.asarray(v, dtype=float) for k, v in weights.items()},
        y_ref=jnp.asarray(y_ref, dtype=float),
        robust_px=jnp.asarray(robust, dtype=float),
        view_weight=jnp.asarray(view_weight, dtype=float),
        base_known=jnp.asarray(
            np.zeros(2 * len(targets)) if base_known is None else np.repeat(np.asarray(base_known, dtype=float), 2)
        ),
    )


def _run(comp: "_Compiled", y0, args):
    """One solve from ``y0`` with the parameters scaled by the Jacobian's column norms at y0."""
    y0 = jnp.asarray(y0, dtype=float)
    J = np.asarray(comp.jac(y0, args))
    col = np.linalg.norm(J, axis=0)
    col = np.where(np.isfinite(col), col, 1.0)
    col = np.clip(col, 1e-3 * max(col.max(), 1e-12), None)
    scaled = dict(args, colscale=jnp.asarray(col))
    ys, res, n, loss = comp.solve(y0 * col, scaled)
    return np.asarray(ys) / col, int(res), int(n), float(loss)


def _run_on(comp: "_Compiled", y0, args):
    """:func:`_run`, and when it runs out of steps once more from there (fresh damping and
    column scaling); the lower cost wins. Steps are summed."""
    y, res, n, loss = _run(comp, y0, args)
    if res != 0 and np.isfinite(loss):
        y_more, res_more, n_more, loss_more = _run(comp, y, args)
        n += n_more
        if np.isfinite(loss_more) and loss_more <= loss:
            y, res, loss = y_more, res_more, loss_more
    return y, res, n, loss


def _start_poses(views: Sequence[View], template, symmetric: bool = False) -> list[tuple[float, float]]:
    """(azimuth, inclination) starts in radians from the silhouettes' layout. A side view of
    a leaf that is not its own mirror image gets both mirror images of every start."""
    top = [v for v in views if v.view == "top"]
    if top:
        v = top[0]
        rows, cols = np.nonzero(v.mask)
        a = np.asarray(v.camera.anchor)
        az = math.atan2(-(rows.mean() - a[1]), cols.mean() - a[0])
        return [(az, 0.0), (az, 0.35)]
    deg = math.radians
    side = views[0]
    rows, cols = np.nonzero(side.mask)
    a = np.asarray(side.camera.anchor)
    flip = cols.mean() < a[0]
    # the apparent length tells |cos(azimuth)| roughly; try both mirror images and a spread
    s = float(side.camera.px_per_cm) if isinstance(side.camera, OrthographicCamera) else None
    if s:
        reach = (cols.max() - cols.min()) / (s * float(template.length_cm))
        base_az = math.acos(min(max(reach, 0.2), 0.95))
        az0 = base_az
    else:
        az0 = deg(30)
    # three inclinations; for a symmetric leaf the mirror image in Y (-azimuth, -roll), which a
    # side view cannot tell apart, is only weighed after the first stage (:func:`_mirror`)
    signs = (1.0,) if symmetric else (1.0, -1.0)
    starts = [(sgn * az0, inc) for inc in (0.0, 0.35, 0.7) for sgn in signs]
    if flip:
        starts = [(math.pi - a_, i) for a_, i in starts]
    return starts


def fit_views(
    views: Sequence[View],
    template,
    *,
    solver: str | Any = "levenberg-marquardt",
    starts: Sequence[tuple[float, float]] | None = None,
    max_steps: int = 60,
    warm_start: FitResult | None = None,
    temporal_weight: float = 0.0,
    robust_px: float | None = None,
) -> FitResult:
    """Fit per-joint t and the pose of ``template`` to one or more views of the same leaf.

    Parameters
    ----------
    views : sequence of View
        Silhouettes with their cameras (e.g. a side and a top view), fitted jointly.
    template : LeafModel
        The leaf's flat model (from its scan, or a preset of the right length).
    solver : str or optimistix solver
        ``"levenberg-marquardt"`` (default), ``"dogleg"``, ``"gauss-newton"``, ``"bfgs"`` or an
        optimistix least-squares solver / minimiser instance.
    starts : sequence of (azimuth_deg, inclination_deg), optional
        Starting poses for the first stage (a few are chosen from the silhouettes when absent).
    max_steps : int
        Solver steps per stage and start.
    warm_start : FitResult, optional
        Start from this fit (a previous frame of a time series) instead of a flat leaf.
    temporal_weight : float
        Weight of ``|z - z_warm|²`` (smoothness in time); needs ``warm_start``.
    robust_px : float, optional
        Scale of the robust coverage loss, px (default: a fifth of the leaf's length in px).

    Returns
    -------
    FitResult
    """
    views = list(views)
    if not views:
        raise WiltfitError("views must contain at least one view")
    for v in views:
        if not isinstance(v, View):
            raise WiltfitError(f"views must be View objects; got {type(v).__name__}")
    if temporal_weight < 0:
        raise WiltfitError(f"temporal_weight must be >= 0; got {temporal_weight}")
    comp = _compiled(template, len(views), solver, max_steps)
    lay = comp.layout
    targets = [ViewTarget.from_mask(v.mask, v.camera, sdf=v.sdf) for v in views]
    robust = _robust_px(views, template, robust_px)
    vw = np.ones(len(views))
    steps = 0
    y_ref = np.zeros(lay.n_params)
    if warm_start is not None:
        if warm_start.params is None or warm_start.params.shape != (lay.n_params,):
            raise WiltfitError("warm_start must be a FitResult of the same template and number of views")
        y_ref = np.asarray(warm_start.params, dtype=float)
    if starts is None:
        starts_r = _start_poses(views, template, lay.symmetric)
    else:
        starts_r = [(math.radians(a), math.radians(i)) for a, i in starts]
    # stage 1: pose and profiles from a flat leaf, from each starting pose
    bk = [v.base_known for v in views]
    args1 = _args(targets, _STAGE1, y_ref, robust, vw, base_known=bk)
    best = None
    for az, inc in starts_r:
        y0 = lay.start(az, inc)
        y, res, n, loss = _run(comp, y0, args1)
        steps += n
        if np.isfinite(loss) and (best is None or loss < best[1]):
            best = (np.asarray(y), loss)
    # only the best goes on (going on from the best two measured no better, at 1.3x the time)
    if best is not None and all(v.view == "side" for v in views):
        best = _mirror(comp, best, args1)
    # stages 2 and 3 from the best of stage 1 and, in a time series, from the previous frame
    # (pulled toward it by the temporal term); the lower final cost wins
    w2 = dict(_STAGE2, ref=temporal_weight if warm_start is not None else 0.0)
    args2 = _args(targets, w2, y_ref, robust, vw, base_known=bk)
    # stage 3: a sharper residual (closer to the silhouette's edge) and weaker priors
    args3 = _args(targets, dict(w2, **_refine_priors(w2)), y_ref, robust, vw, sharpness=_REFINE_SHARPNESS, base_known=bk)
    froms = ([best[0]] if best is not None else []) + ([y_ref] if warm_start is not None else [])
    if not froms:
        froms = [y0]
    final = None  # (stages done, cost, y, solver result, args)
    for ys in froms:
        y, res, n, loss = _run_on(comp, ys, args2)
        steps += n
        cand = (2, loss, y, res, args2)
        if np.isfinite(loss):
            y3, res3, n3, loss3 = _run_on(comp, y, args3)
            steps += n3
            if np.isfinite(loss3):
                cand = (3, loss3, y3, res3, args3)
        # the candidate that went through more stages, then the lower cost, wins
        if final is None or _rank(cand) > _rank(final):
            final = cand
    # stage 4: the side veins restarted, the lower cost wins
    if final[0] == 3 and len(lay.veins) > 1:
        y4, res4, n4, loss4 = _run_on(comp, _restart_veins(lay, final[2]), args3)
        steps += n4
        if np.isfinite(loss4) and loss4 < final[1]:
            final = (3, loss4, y4, res4, args3)
    _, _, y, res, args = final
    return _finish(comp, template, views, targets, np.asarray(y), int(res), steps, args)


def _restart_veins(lay: _Layout, y) -> np.ndarray:
    """``y`` with every vein but the midvein wilting uniformly like the joint it branches from
    (the profile coefficients folded into the per-joint corrections): the start of stage 4."""
    p, off, coef, delta = lay.split(np.asarray(y, dtype=float))
    z = lay.B @ coef + delta
    for v in lay.veins[1:]:
        z[v[1:]] = z[v[0]]
    return lay.pack(*p, off, np.zeros(lay.n_coef), z)


def _robust_px(views, template, robust_px: float | None = None) -> list[float]:
    """Scale of each view's robust coverage loss, px: ``robust_px``, or a fifth of the leaf's
    length in that view's pixels (50 px/cm assumed for a pinhole camera)."""
    L = float(template.length_cm)
    out = []
    for v in views:
        s = float(v.camera.px_per_cm) if isinstance(v.camera, OrthographicCamera) else 50.0
        out.append(robust_px if robust_px is not None else 0.2 * L * s)
    return out


def _rank(cand) -> tuple:
    return (cand[0], -cand[1] if np.isfinite(cand[1]) else -np.inf)


def _refine_priors(w: dict) -> dict:
    return {k: _REFINE_PRIOR * w[k] for k in ("delta", "smooth", "z", "shape")}


def _mirror(comp: "_Compiled", best, args):
    """The better of a stage-1 result and its mirror image in Y (side views only): -azimuth,
    -roll. For a symmetric leaf both explain a side view equally; for an asymmetric one (a
    scan), one of them fits better. One residual evaluation, no solve."""
    y = np.array(best[0], dtype=float)
    ym = y.copy()
    ym[0], ym[2] = -y[0], -y[2]
    lm = float(comp.loss(jnp.asarray(ym), args))
    return (ym, lm) if np.isfinite(lm) and lm < best[1] else best


def _finish(comp: _Compiled, template, views, targets, y, res_code, steps, args) -> FitResult:
    lay = comp.layout
    result = optx.RESULTS.successful if res_code == 0 else _result_from_code(res_code)
    y = np.asarray(y, dtype=float)
    finite = bool(np.all(np.isfinite(y)))
    messages = []
    if not finite:
        messages.append("the solver produced non-finite parameters")
        y = np.where(np.isfinite(y), y, 0.0)
    r = np.asarray(comp.fn(jnp.asarray(y), args))
    t = np.asarray(comp.t_of(jnp.asarray(y)))
    p = y[:_N_POSE]
    R = np.asarray(leaf_rotation(math.degrees(p[0]), math.degrees(p[1]), math.degrees(p[2])))
    scale = float(np.exp(p[3]))
    down = np.asarray(gravity_in_leaf(R))
    leaf_v = np.asarray(template.deform_vertices(jnp.asarray(t), down=jnp.asarray(down)))
    if hasattr(template, "pose"):
        P, _ = template.pose(jnp.asarray(t), down=jnp.asarray(down))
    else:  # the tree traced: the compiled scan path, not an eager level-by-level pose
        P, _ = _POSE_JIT(jnp.asarray(template.rest, dtype=float), jnp.asarray(template.parent), jnp.asarray(t), jnp.asarray(down))
    world_v = scale * leaf_v @ R.T
    world_j = scale * np.asarray(P) @ R.T
    offsets = y[_N_POSE : _N_POSE + 2 * lay.n_views].reshape(-1, 2) * _OFF
    faces = np.asarray(template.mesh.faces)
    masks, ious, pixels, bases = [], [], [], []
    for k, (v, tg) in enumerate(zip(views, targets)):
        px = np.asarray(v.camera.project(jnp.asarray(world_v))) + offsets[k]
        pixels.append(px)
        m = render_mask(px, faces, v.mask.shape)
        masks.append(m)
        ious.append(iou(m, v.mask))
        bases.append((np.asarray(v.camera.project(jnp.zeros((1, 3))))[0] + offsets[k]).tolist())
    # standard errors: Gauss-Newton covariance from the Jacobian at the solution
    t_se = np.full(lay.n_joints, np.nan)
    pose_se = {}
    try:
        J = np.asarray(comp.jac(jnp.asarray(y), args))
        m_res, n_par = J.shape
        dof = max(m_res - n_par, 1)
        s2 = float(r @ r) / dof
        cov = s2 * np.linalg.pinv(J.T @ J)
        Jt = np.asarray(comp.t_jac(jnp.asarray(y)))
        t_se = np.sqrt(np.clip(np.einsum("ip,pq,iq->i", Jt, cov, Jt), 0, None))
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        pose_se = dict(
            azimuth_deg=math.degrees(sd[0]),
            inclination_deg=math.degrees(sd[1]),
            roll_deg=math.degrees(sd[2]),
            scale=scale * sd[3],
            base_px=(sd[_N_POSE : _N_POSE + 2 * lay.n_views].reshape(-1, 2) * _OFF).tolist(),
        )
    except np.linalg.LinAlgError:
        messages.append("standard errors unavailable (singular Jacobian)")
    t_se = np.where(np.isfinite(t_se), t_se, 0.0)
    poseinfo = dict(
        azimuth_deg=math.degrees(p[0]),
        inclination_deg=math.degrees(p[1]),
        roll_deg=math.degrees(p[2]),
        scale=scale,
        base_px=bases,
    )
    n_sil = sum(tg.n_samples for tg in targets) + lay.n_points * len(views)
    rms = float(np.sqrt(np.sum(r[:n_sil] ** 2)))  # residual rows are pre-normalised to a mean
    traits = None
    if np.all(np.isfinite(world_v)):
        traits = _traits(world_v, world_j, template)
    else:
        messages.append("the fitted shape is not finite")
    worst = min(ious)
    if worst < MIN_IOU:
        messages.append(
            f"the fitted leaf overlaps the silhouette with IoU {worst:.2f} < {MIN_IOU}: "
            "the silhouette may not be this leaf, or the scale/base is wrong"
        )
    if result != optx.RESULTS.successful:
        messages.append(f"the solver stopped: {_result_text(result)}")
    converged = finite and traits is not None and worst >= MIN_IOU and result == optx.RESULTS.successful
    import trimesh

    mesh = _mesh_like(template.mesh, world_v, trimesh)
    return FitResult(
        t=t, t_se=t_se, pose=poseinfo, pose_se=pose_se, residual_px=rms, iou=worst,
        iou_per_view=ious, converged=bool(converged), result=result, message="; ".join(messages),
        steps=steps, vertices=world_v, joints=world_j, mesh=mesh, traits=traits, masks=masks,
        params=y, pixels=pixels,
    )


def _pose_traced(rest, parent, t, down):
    from .kinematics import pose

    return pose(rest, parent, t, down=down)


_POSE_JIT = jax.jit(_pose_traced)


def _mesh_like(mesh, vertices, trimesh):
    """``mesh``'s faces, UVs and material (the template's scan as texture) on new vertices."""
    out = trimesh.Trimesh(vertices=vertices, faces=np.asarray(mesh.faces), process=False)
    vis = getattr(mesh, "visual", None)
    uv = getattr(vis, "uv", None) if vis is not None else None
    if uv is not None:
        # Without the material trimesh makes up a grey placeholder image and the scan is lost.
        mat = getattr(vis, "material", None)
        out.visual = trimesh.visual.TextureVisuals(
            uv=np.asarray(uv), material=None if mat is None else mat.copy())
    return out


def _traits(world_v, world_j, template):
    try:
        from .traits import leaf_traits
    except ImportError:  # pragma: no cover - traits ship with the package
        return None
    return leaf_traits(world_v, template, joints=world_j)


def _result_from_code(code: int):
    for item in optx.RESULTS._name_to_item.values():
        if int(item._value) == int(code):
            return item
    return optx.RESULTS.nonlinear_divergence


def _result_text(result) -> str:
    for name, item in optx.RESULTS._name_to_item.items():
        if bool(result == item):
            return name.replace("_", " ")
    return str(result)


# ----------------------------------------------------------------------------- photos, series, batches
def _silhouette_of(photo, *, seed=None) -> tuple[np.ndarray, np.ndarray | None]:
    """(mask, sdf) from an RGB photo, a bool mask or a :class:`wiltfit.silhouette.Silhouette`."""
    if hasattr(photo, "mask") and hasattr(photo, "sdf"):
        return _check_mask(np.asarray(photo.mask)), np.asarray(photo.sdf, dtype=float)
    a = np.asarray(photo) if not isinstance(photo, (str, bytes)) and not hasattr(photo, "__fspath__") else None
    if a is not None and a.ndim == 2 and a.dtype == bool:
        return _check_mask(a), None
    from .segmentation import segment_leaf

    kw = {} if seed is None else dict(seed=tuple(float(x) for x in seed))
    try:
        m = segment_leaf(photo, **kw)
    except WiltfitError:
        raise
    return _check_mask(np.asarray(m, dtype=bool)), None


def fit_photo(
    photo,
    *,
    template,
    px_per_cm: float,
    base: tuple[float, float] | None = None,
    view: str = "side",
    **kwargs,
) -> FitResult:
    """Fit the wilting model to one orthographic photo of a leaf (the CLI's and demo's entry).

    Parameters
    ----------
    photo : (H, W, 3) uint8 RGB, path, (H, W) bool mask, or Silhouette
        The photo (segmented with :func:`wiltfit.segmentation.segment_leaf`) or its silhouette.
    template : LeafModel
        Flat model of the same leaf (from its scan, or a preset of the right length).
    px_per_cm : float
        Photo scale, px/cm.
    base : (u, v), optional
        Pixel of the leaf base in the photo; guessed from the silhouette when absent.
    view : {"side", "top"}
        A side view looks along +Y (image right +X, up +Z); a top view along -Z (right +X, up +Y).
    **kwargs
        Passed to :func:`fit_views` (``solver``, ``starts``, ``max_steps``, ...).

    Returns
    -------
    FitResult

    Raises
    ------
    WiltfitError
        If no leaf is found in the photo, or a parameter is invalid.
    """
    try:
        s = float(px_per_cm)
    except (TypeError, ValueError):
        raise WiltfitError(f"px_per_cm must be a positive number; got {px_per_cm!r}") from None
    if not np.isfinite(s) or s <= 0:
        raise WiltfitError(f"px_per_cm must be a positive number; got {px_per_cm!r}")
    if view not in ("side", "top"):
        raise WiltfitError(f"view must be 'side' or 'top'; got {view!r}")
    if base is not None:
        from .images import finite_vector

        base = finite_vector(base, "base", 2, "a pixel (u, v)")
    mask, sdf = _silhouette_of(photo, seed=None)
    return fit_views([View.orthographic(mask, px_per_cm=s, view=view, base=base, sdf=sdf)], template, **kwargs)


def fit_series(
    frames: Sequence[Sequence[View]],
    template,
    *,
    temporal_weight: float = 0.02,
    **kwargs,
) -> list[FitResult]:
    """Fit a time series of one leaf: frame k starts from frame k-1's fit and is pulled toward
    it with ``temporal_weight`` (smoothness in time). Each frame is a list of views."""
    out: list[FitResult] = []
    for k, views in enumerate(frames):
        prev = out[-1] if out and out[-1].converged else None
        out.append(fit_views(list(views), template, warm_start=prev, temporal_weight=temporal_weight if prev else 0.0, **kwargs))
    return out


def fit_batch(
    cases: Sequence[Sequence[View]],
    template,
    *,
    starts: Sequence[tuple[float, float]] | None = None,
    max_steps: int = 60,
    solver: str = "levenberg-marquardt",
) -> list[FitResult]:
    """Fit many leaves of one template at once, the solver ``vmap``-ed over the cases.

    Every case must have the same number and kinds of views. Each stage runs once for all
    cases (and once per starting pose in the first stage), as in :func:`fit_views`.
    """
    cases = [list(c) for c in cases]
    if not cases:
        raise WiltfitError("cases must contain at least one case")
    nv = len(cases[0])
    kinds = [v.view for v in cases[0]]
    for c in cases:
        if [v.view for v in c] != kinds:
            raise WiltfitError("every case of a batch must have the same views")
    comp = _compiled(template, nv, solver, max_steps)
    lay = comp.layout
    targets = [[ViewTarget.from_mask(v.mask, v.camera, sdf=v.sdf) for v in c] for c in cases]
    robust = [_robust_px(c, template) for c in cases]
    known = [[v.base_known for v in c] for c in cases]
    y_ref = np.zeros(lay.n_params)

    def stacked(weights, ys, sharpness=1.0):
        argl, cols = [], []
        for tg, rb, y, bk in zip(targets, robust, ys, known):
            a = _args(tg, weights, y_ref, rb, np.ones(nv), sharpness=sharpness, base_known=bk)
            J = np.asarray(comp.jac(jnp.asarray(y), a))
            col = np.linalg.norm(J, axis=0)
            col = np.clip(np.where(np.isfinite(col), col, 1.0), 1e-3 * max(np.nanmax(col), 1e-12), None)
            argl.append(dict(a, colscale=jnp.asarray(col)))
            cols.append(col)
        return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *argl), np.stack(cols)

    per_case_starts = [
        _start_poses(c, template, lay.symmetric) if starts is None else [(math.radians(a), math.radians(i)) for a, i in starts]
        for c in cases
    ]
    n_starts = min(len(s) for s in per_case_starts)
    best = [None] * len(cases)
    steps = np.zeros(len(cases), dtype=int)
    for k in range(n_starts):
        y0 = [lay.start(*per_case_starts[i][k]) for i in range(len(cases))]
        args, cols = stacked(_STAGE1, y0)
        ys, res, n, loss = comp.solve_batch(jnp.asarray(np.stack(y0) * cols), args)
        ys = np.asarray(ys) / cols
        for i in range(len(cases)):
            steps[i] += int(n[i])
            li = float(loss[i])
            if np.isfinite(li) and (best[i] is None or li < best[i][1]):
                best[i] = (ys[i], li)
    if all(k == "side" for k in kinds):
        for i, b in enumerate(best):
            if b is not None:
                best[i] = _mirror(comp, b, _args(targets[i], _STAGE1, y_ref, robust[i], np.ones(nv), base_known=known[i]))
    y1 = [b[0] if b is not None else y0[i] for i, b in enumerate(best)]
    args, cols = stacked(_STAGE2, y1)
    ys, res, n, loss = comp.solve_batch(jnp.asarray(np.stack(y1) * cols), args)
    steps += np.asarray(n, dtype=int)
    ys = np.asarray(ys) / cols
    w3 = dict(_STAGE2, **_refine_priors(_STAGE2))
    args, cols = stacked(w3, list(ys), sharpness=_REFINE_SHARPNESS)
    ys3, res3, n3, loss3 = comp.solve_batch(jnp.asarray(ys * cols), args)
    steps += np.asarray(n3, dtype=int)
    ys3 = np.asarray(ys3) / cols
    if len(lay.veins) > 1:  # stage 4: the side veins restarted, the lower cost wins per case
        y4 = [_restart_veins(lay, y) for y in ys3]
        args, cols = stacked(w3, y4, sharpness=_REFINE_SHARPNESS)
        ys4, res4, n4, loss4 = comp.solve_batch(jnp.asarray(np.stack(y4) * cols), args)
        steps += np.asarray(n4, dtype=int)
        ys4 = np.asarray(ys4) / cols
        res3, loss3 = np.array(res3), np.array(loss3)
        for i in range(len(cases)):
            l3, l4 = float(loss3[i]), float(loss4[i])
            if np.isfinite(l4) and not (np.isfinite(l3) and l3 <= l4):
                ys3[i], res3[i], loss3[i] = ys4[i], res4[i], l4
    out = []
    for i, c in enumerate(cases):
        a = _args(targets[i], w3, y_ref, robust[i], np.ones(nv), sharpness=_REFINE_SHARPNESS, base_known=known[i])
        yi, ri = (ys3[i], res3[i]) if np.isfinite(float(loss3[i])) else (ys[i], res[i])
        out.append(_finish(comp, template, c, targets[i], yi, int(ri), int(steps[i]), a))
    return out
