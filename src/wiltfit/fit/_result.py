"""What a fit returns, and how it is judged: :class:`FitResult`, rendering, IoU and quality.

A fit is judged by what the photo can show: the distance, in px, between the fitted leaf's
outline and the silhouette's, against the silhouette's own thickness. IoU is reported but
does not decide: a leaf seen nearly edge-on is 10-20 px thick, and a fit whose edge is one or
two pixels off everywhere (as good as segmentation allows) has an IoU of only 0.8-0.9.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from jaxtyping import Float

__all__ = ["FitResult", "render_mask", "iou", "fit_quality", "json_safe", "MAX_BOUNDARY_RATIO", "MAX_BOUNDARY_LENGTH", "MIN_BOUNDARY_PX"]

#: A fit converges when the 90th percentile of the two-sided outline distance (px) is at most
#: this fraction of the silhouette's mean thickness, or ``MIN_BOUNDARY_PX``, whichever is more,
#: and at most ``MAX_BOUNDARY_LENGTH`` of the leaf's length in px: tan 2.5°, so that an outline
#: that far off at the leaf's far end tilts its chord by 2.5°, half of what a fit must not be
#: off by and still say it converged (5°). The fraction is 0.4: a template rebuilt from a scan
#: has its own venation and binding, and on a thin leaf seen edge-on (10-25 px) its best match
#: to an eq. (1) leaf of another venation strays 4-12 px (0.25 flagged 23 of 80 such fits whose
#: droop was within 4.6°, 0.4 flags 4). The search keeps its own stricter test
#: (``wiltfit.fit._fit.SEARCH_RATIO``).
MAX_BOUNDARY_RATIO = 0.4
MAX_BOUNDARY_LENGTH = math.tan(math.radians(2.5))
#: Below this outline distance (px) a fit is as close as segmentation and rasterising allow.
MIN_BOUNDARY_PX = 2.0


def render_mask(pixels: Float[np.ndarray, "V 2"], faces, shape: tuple[int, int], *, supersample: int = 4) -> np.ndarray:
    """Rasterise projected triangles (px) into an ``(H, W)`` bool mask (OpenCV).

    A pixel is on when at least half of it is covered, measured on a ``supersample``-times finer
    grid; pixel centres sit at integer ``(u, v)``.
    """
    import cv2

    H, W = shape
    S = int(supersample)
    out = np.zeros(shape, dtype=bool)
    p = np.asarray(pixels, dtype=float)
    if not np.all(np.isfinite(p)):
        return out
    faces = np.asarray(faces)
    used = p[np.unique(faces)] if faces.size else p[:0]
    if used.size == 0:
        return out
    # only the window the triangles cover (a leaf is a small part of its photo)
    u0, v0 = np.maximum(np.floor(used.min(axis=0)).astype(int) - 1, 0)
    u1, v1 = np.minimum(np.ceil(used.max(axis=0)).astype(int) + 2, (W, H))
    if u1 <= u0 or v1 <= v0:
        return out
    h, w = v1 - v0, u1 - u0
    img = np.zeros((h * S, w * S), dtype=np.uint8)
    q = (p - (u0, v0) + 0.5) * S - 0.5
    q = np.round(np.clip(q, -4 * (w + h) * S, 4 * (w + h) * S) * 16).astype(np.int32)
    for f in faces:
        cv2.fillConvexPoly(img, q[f], 1, lineType=cv2.LINE_8, shift=4)
    cov = cv2.resize(img.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    out[v0:v1, u0:u1] = cov >= 0.5
    return out


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks: :func:`wiltfit.silhouette.mask_iou`."""
    from ..silhouette import mask_iou

    return float(mask_iou(a, b))


def _outline(mask: np.ndarray) -> np.ndarray:
    import cv2

    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return np.concatenate([c[:, 0, :] for c in cs]) if cs else np.zeros((0, 2), dtype=int)


def fit_quality(fitted: np.ndarray, target: np.ndarray, *, length_px: float = math.inf) -> dict:
    """How well a rendered fit matches its silhouette, in px.

    Returns ``boundary_px`` (the larger of the two directed 90th percentiles of the distance
    from one outline to the other), ``thickness_px`` (the silhouette's area over the length of
    its skeleton: its mean thickness), ``tolerance_px`` (what a converged fit may not exceed:
    :func:`boundary_tolerance`), ``length_px`` and ``iou``. ``length_px`` is the leaf's length
    in the photo's pixels: the tolerance never exceeds ``MAX_BOUNDARY_LENGTH`` of it (a blob
    is thick, a leaf outline is not that loose).
    """
    from skimage.morphology import skeletonize

    fitted = np.asarray(fitted, dtype=bool)
    target = np.asarray(target, dtype=bool)
    thick = float(target.sum()) / max(float(skeletonize(target).sum()), 1.0)
    out = dict(iou=iou(fitted, target), thickness_px=thick)
    out["tolerance_px"] = boundary_tolerance(thick, length_px)
    out["length_px"] = float(length_px)
    out["boundary_px"] = outline_distance(fitted, target, 90.0)
    return out


def boundary_tolerance(thickness_px: float, length_px: float, ratio: float = MAX_BOUNDARY_RATIO) -> float:
    """What a converged fit's ``boundary_px`` may not exceed: ``ratio`` of the silhouette's mean
    thickness, at most ``MAX_BOUNDARY_LENGTH`` of the leaf's length and at least
    ``MIN_BOUNDARY_PX`` (px)."""
    return max(min(ratio * thickness_px, MAX_BOUNDARY_LENGTH * length_px), MIN_BOUNDARY_PX)


def outline_distance(fitted: np.ndarray, target: np.ndarray, q: float = 99.0) -> float:
    """How far a fitted outline strays from a silhouette's where it strays most, px: the larger of
    the two directed ``q``-th percentiles of the distance from one outline to the other (one
    stray pixel of either does not count)."""
    import cv2

    out = 0.0
    for a, b in ((fitted, target), (target, fitted)):
        pa, pb = _outline(np.asarray(a, dtype=bool)), _outline(np.asarray(b, dtype=bool))
        if not (pa.size and pb.size):
            return math.inf
        ob = np.ones(b.shape, dtype=np.uint8)
        ob[pb[:, 1], pb[:, 0]] = 0
        dt = cv2.distanceTransform(ob, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        out = max(out, float(np.percentile(dt[pa[:, 1], pa[:, 0]], q)))
    return out


@dataclass(eq=False)
class FitResult:
    """The outcome of a fit.

    Attributes
    ----------
    t : (n,) float
        Fitted per-joint wilting parameter, in [0, 1] (``t[0]``, the base, is unused).
    t_se : (n,) float
        Standard errors of ``t`` from the Jacobian at the solution; NaN where the photo does
        not determine a joint.
    pose : dict
        ``azimuth_deg``, ``inclination_deg``, ``roll_deg``, ``scale`` and ``base_px`` (the leaf
        base's pixel in each view); for a photo, ``pull_deg``: 0 where every joint turned toward
        straight down (eq. (1)), else how far past straight down, back toward the base, the
        direction they turned toward lies (a leaf curled under; :func:`wiltfit.fit.fit_views`).
        From a side view alone the inclination trades off against the wilting of the first
        midvein joint (nearly the same shape): read the shape and the traits rather than the
        inclination alone.
    pose_se : dict
        Standard errors of the pose entries (degrees, scale, px); NaN where undetermined.
    residual_px : float
        Root-mean-square silhouette residual, px (for a point cloud: of the point residual, cm).
    iou : float
        Smallest IoU between the rendered fit and a view's silhouette (NaN for a point cloud).
    iou_per_view : list of float
    quality : list of dict
        Per view, :func:`fit_quality`: ``boundary_px``, ``thickness_px``, ``tolerance_px``; for a
        point cloud (:func:`wiltfit.fit.fit_points`), one dict of its distances to the points.
    converged : bool
        The solver ended normally (successful, or out of steps) and, in every view, the fitted
        outline lies within the silhouette's tolerance (``boundary_px <= tolerance_px``).
    result : str
        The solver's verdict on the final stage (``"successful"``, ``"max steps reached"``, ...).
    message : str
        Why a fit is not converged ("" when it is).
    steps : int
        Solver steps over all stages and starts.
    vertices : (V, 3) float
        Deformed mesh vertices in the world frame (cm, +Z up, leaf base at the origin).
    joints : (n, 3) float
        Deformed joint positions, world frame.
    mesh : trimesh.Trimesh
        The deformed mesh (same faces, UVs and texture as the template), built from
        ``vertices`` on first use.
    traits : LeafTraits or None
        Traits of the fitted leaf (``None`` only if the fit produced no finite shape).
    masks : list of (H, W) bool
        The rendered fit in each view.
    target_masks : list of (H, W) bool
        The silhouettes it was fitted to.
    params : (p,) float
        The raw parameter vector (for warm starts).
    pixels : list of (V, 2) float
        The fitted mesh's vertices in each view, px.
    cost : float
        The objective at the fit: the sum of squares of the last stage's residual (silhouette
        terms and priors), px².
    template : LeafModel
        The template that was fitted (its faces, UVs and texture are the mesh's).
    """

    t: np.ndarray
    t_se: np.ndarray
    pose: dict
    pose_se: dict
    residual_px: float
    iou: float
    iou_per_view: list
    quality: list
    converged: bool
    result: str
    message: str
    steps: int
    vertices: np.ndarray
    joints: np.ndarray
    traits: Any
    masks: list = field(repr=False, default_factory=list)
    target_masks: list = field(repr=False, default_factory=list)
    params: np.ndarray = field(repr=False, default=None)
    pixels: list = field(repr=False, default_factory=list)
    cost: float = math.nan
    template: Any = field(repr=False, default=None)
    _mesh: Any = field(init=False, repr=False, default=None, compare=False)

    @property
    def mesh(self):
        """The fitted mesh (``trimesh.Trimesh``), built from ``vertices`` and the template on
        first use (a fit that only writes its numbers, GLB and figure needs no trimesh)."""
        if self._mesh is None and self.template is not None:
            self._mesh = self.template.mesh_with_vertices(self.vertices)
        return self._mesh

    @mesh.setter
    def mesh(self, value) -> None:
        self._mesh = value

    @property
    def boundary_px(self) -> float:
        """The largest outline distance over the views, px (see :func:`fit_quality`); NaN for
        a fit to a point cloud (no outline)."""
        return max((q["boundary_px"] for q in self.quality if "boundary_px" in q), default=math.nan)

    def as_dict(self) -> dict:
        """JSON-ready summary: plain floats and lists, ``None`` for what is unknown (NaN)."""
        traits = self.traits.as_dict() if self.traits is not None else None
        return json_safe(
            {
                "traits": traits,
                "iou": self.iou,
                "iou_per_view": self.iou_per_view,
                "boundary_px": self.boundary_px,
                "quality": self.quality,
                "t": self.t,
                "t_se": self.t_se,
                "pose": self.pose,
                "pose_se": self.pose_se,
                "residual_px": self.residual_px,
                "converged": bool(self.converged),
                "result": self.result,
                "message": self.message,
                "steps": int(self.steps),
            }
        )


def json_safe(d):
    """A JSON-ready copy of ``d`` (dicts, lists, arrays, numbers, strings): plain floats and
    ints, ``None`` for NaN and infinities (an unknown standard error is null, not 0)."""
    if isinstance(d, dict):
        return {k: json_safe(v) for k, v in d.items()}
    if isinstance(d, (list, tuple, np.ndarray)):
        return [json_safe(v) for v in d]
    if isinstance(d, (bool, np.bool_)):
        return bool(d)
    if isinstance(d, (str, type(None))):
        return d
    if isinstance(d, (int, np.integer)):
        return int(d)
    x = float(d)
    return x if math.isfinite(x) else None
