"""The stage driver and the entry points: one view, several views, a time series, a batch.

Every fit runs the same stages (:data:`wiltfit.fit._objective.STAGES`) on a batch of
``N_TRACKS`` candidate starts at once (``vmap``), so one compiled solve serves every stage,
every leaf of a size bucket and every entry point:

0. many starting poses and wilting profiles guessed from the silhouettes
   (:mod:`wiltfit.fit._starts`) are scored by the first stage's cost in one call, and the best
   ``N_TRACKS``, kept apart in base, mirror image and turn, go on;
1. pose and profiles (``"profile"``);
2. everything, weakly regularised (``"joints"``);
3. a sharper residual, weaker priors (``"refine"``);
4. stage 3 once more with every side vein restarted from the joint it branches from (a side
   vein's tip caught wilted inside the silhouette, where nothing pulls it back, is freed); per
   track the lower cost wins.

The track with the lowest final cost is the fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Bool

from .._errors import WiltfitError
from ..camera import OrthographicCamera, PinholeCamera, side_camera, top_camera
from ..residual import ViewTarget
from ._objective import OUTCOMES, STAGES, get_solver, make_args
from ._result import FitResult, boundary_tolerance, fit_quality, iou, outline_distance, render_mask
from ._starts import candidates, centreline, pick_diverse
from ._template import N_POSE, OFFSET_PX, Layout, dt_dz

__all__ = ["View", "fit_views", "fit_photo", "photo_view", "fit_series", "fit_batch", "guess_base", "prefetch", "N_TRACKS"]

#: Candidate starts carried through every stage (the batch size of the one compiled solve).
N_TRACKS = 4
#: ``Layout``'s ``fold_up`` in a fit with a side view: how far below 0 a side vein's ``t`` may go,
#: a half-blade folded up along the midrib (see :mod:`wiltfit.fit._template`). A top view alone
#: keeps eq. (1)'s range.
SIDE_FOLD_UP = 0.5
#: Solver steps of stage 1 (coarse: pose and profiles; the later stages refine).
STAGE1_STEPS = 30
#: Candidates scored per call in stage 0 (a fixed size: one compiled scoring program).
SCORE_CHUNK = 64
#: Weight of the inclination prior (px per rad) when every view is a top view.
TOP_INCLINE = 10.0
#: Silhouette samples of stage 0's scoring (fewer than the solver's: it only ranks starts).
SCORE_SAMPLES = dict(n_boundary=64, n_interior=32)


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
        Whether the anchor is a base pixel the user gave (a hint the fit stays near), or a
        guess from the silhouette (the fit tries other bases too).
    base_from_stem : bool
        Whether the known anchor is where a stem met the leaf in the photo (:func:`photo_view`):
        a hint the fit starts from, but leaves for another base when the outline of the leaf
        fitted from it is not within tolerance of the photo's and a leaf from another base
        converges or matches it visibly better (a stem that passes behind the blade meets the
        silhouette away from the base); never for a leaf whose tip is where the stem met it.
    """

    mask: Bool[np.ndarray, "H W"]
    camera: OrthographicCamera | PinholeCamera
    sdf: np.ndarray | None = None
    base_known: bool = True
    base_from_stem: bool = False

    @classmethod
    def orthographic(cls, mask, *, px_per_cm: float, view: str = "side", base=None, sdf=None) -> "View":
        """A side or top view with a scale (px/cm) and, optionally, the base pixel."""
        from ..images import check_mask

        m = check_mask(mask, "mask", min_pixels=10)
        if view not in ("side", "top"):
            raise WiltfitError(f"view must be 'side' or 'top'; got {view!r}")
        known = base is not None
        b = guess_base(m, view) if base is None else np.asarray(base, dtype=float)
        make = side_camera if view == "side" else top_camera
        return cls(m, make(px_per_cm, b), sdf, known)

    @property
    def view(self) -> str:
        return self.camera.view if isinstance(self.camera, OrthographicCamera) else "pinhole"


def guess_base(mask: Bool[np.ndarray, "H W"], view: str = "side") -> np.ndarray:
    """A first guess of the leaf base's pixel: the end of the silhouette's centreline nearer
    the image's left (leaves are photographed tip to the right, +X). Only a first guess: the
    fit tries both ends of the centreline and the silhouette's far ends."""
    a, b, _ = centreline(mask)
    return a if a[0] <= b[0] else b


# ----------------------------------------------------------------------------- the driver
@dataclass
class _Case:
    """One leaf to fit: its views, template and what the fit knows beforehand."""

    views: list
    template: Any
    warm: FitResult | None = None
    temporal_weight: float = 0.0
    starts: Sequence | None = None
    robust_px: float | None = None
    pull: float = 0.0  # rad: the tilt of the direction the joints turn toward (0: straight down)


def _robust_px(views, template, robust_px: float | None = None) -> list[float]:
    """Scale of each view's robust coverage loss, px: ``robust_px``, or half the leaf's length
    in that view's pixels (50 px/cm assumed for a pinhole camera): only a stem or a neighbour
    much farther away than the leaf is long is discounted."""
    L = float(template.length_cm)
    out = []
    for v in views:
        s = float(v.camera.px_per_cm) if isinstance(v.camera, OrthographicCamera) else 50.0
        out.append(robust_px if robust_px is not None else 0.5 * L * s)
    return out


def _fit_case(case: _Case, solver, max_steps: int) -> FitResult:
    """The fit of one leaf: by eq. (1) (:func:`_fit_pulled`), and where that hangs steeply
    and does not match the photo, also with the joints turning toward a direction past
    vertical (a leaf whose tip curls back under); the better match is the answer."""
    res = _fit_pulled(case, solver, max_steps)
    if (_tight(res) or case.pull or all(v.view == "top" for v in case.views)
            or not _droop_of(res) >= HOOK_DROOP_DEG):
        return res
    best, best_gap, steps = res, _outline_gap(res, case.views), res.steps
    for tilt in PULL_TILTS_DEG:
        other = _fit_pulled(replace(case, pull=math.radians(tilt)), solver, max_steps)
        steps += other.steps
        # a hook hangs at least as steeply as the chain that stops at vertical; one that does
        # not is another reading of the photo (a leaf upright from the other end)
        if not _droop_of(other) >= _droop_of(res) - RIVAL_DROOP_DEG:
            continue
        g = _outline_gap(other, case.views)
        if (_tight(other) and not (_tight(best) and best_gap <= g)) or (
                not _tight(best) and g + VISIBLE_PX < best_gap):
            best, best_gap = other, g
    best.steps = steps
    return best


def _fit_pulled(case: _Case, solver, max_steps: int) -> FitResult:
    views, template = case.views, case.template
    sol = get_solver(solver, max_steps)
    # from above alone, raised and lowered leaves look alike: the inclination is held near 0
    top_only = all(v.view == "top" for v in views)
    incline = TOP_INCLINE if top_only else 0.0
    # a side view's side veins may fold up (a V-fold shows as a thicker edge-on silhouette);
    # from above alone a fold only narrows the leaf, as a wilt down does: eq. (1)'s range
    lay = layout_of(template, len(views), fold_up=0.0 if top_only else SIDE_FOLD_UP)
    targets = [ViewTarget.from_mask(v.mask, v.camera, sdf=v.sdf) for v in views]
    robust = _robust_px(views, template, case.robust_px)
    known = [v.base_known for v in views]
    y_ref = np.zeros(lay.n_params)
    if case.warm is not None:
        if case.warm.params is None or np.shape(case.warm.params) != (lay.n_params,):
            raise WiltfitError("warm_start must be a FitResult of the same template and number of views")
        y_ref = np.asarray(case.warm.params, dtype=float)


    def args_for(stage):
        return _stage_args(lay, targets, stage.replace(pull=case.pull), incline, y_ref, known, robust)

    steps = 0
    sol1 = get_solver(solver, min(max_steps, STAGE1_STEPS))
    # stage 0: score many starts, keep N_TRACKS
    anchors = [np.asarray(v.camera.anchor, dtype=float) if isinstance(v.camera, OrthographicCamera) else np.zeros(2) for v in views]
    Y, keys = candidates(views, lay, template, anchors=anchors, starts=case.starts)
    a1 = args_for(STAGES["profile"])
    a0 = _score_args(lay, views, incline, y_ref, known, robust, case.pull)
    losses = score_starts(sol, Y, a0)
    pick = pick_diverse(losses, keys, N_TRACKS)
    Y0 = [Y[i] for i in pick]
    if case.warm is not None:
        Y0[-1] = y_ref  # a time series also goes on from the previous frame
    while len(Y0) < N_TRACKS:
        Y0.append(Y0[0])
    Y0 = np.array(Y0)
    # stage 1 on every track; stages 2-4 go on from the best
    stage2 = STAGES["joints"].replace(ref=case.temporal_weight if case.warm is not None else 0.0)
    stage3 = STAGES["refine"].replace(ref=stage2.ref)
    Ys, codes, n, loss, _ = solve_stage(sol1, Y0, a1)
    steps += int(n.sum())
    froms = [int(np.argmin(np.where(np.isfinite(loss), loss, np.inf)))]
    rivals = _rivals(sol1, lay, Ys, loss, froms[0], a1, len(views))
    finals = []
    a3 = args_for(stage3)
    for i in froms:
        y = Ys[i : i + 1]
        y, code, n2, l2, _ = solve_stage(sol, y, args_for(stage2))
        y, code, n3, l3, rj = solve_stage(sol, y, a3)
        steps += int(n2.sum() + n3.sum())
        cand = (float(l3[0]), y[0], int(code[0]), (rj[0][0], rj[1][0]))
        # stage 4: the side veins restarted; the lower cost wins
        if len(lay.veins) > 1:
            y4, code4, n4, l4, rj4 = solve_stage(sol, _restart_veins(lay, y[0])[None], a3)
            steps += int(n4.sum())
            if np.isfinite(l4[0]) and not (np.isfinite(cand[0]) and cand[0] <= l4[0]):
                cand = (float(l4[0]), y4[0], int(code4[0]), (rj4[0][0], rj4[1][0]))
        finals.append(cand)
    finals.sort(key=lambda c: c[0] if np.isfinite(c[0]) else np.inf)
    _, y_best, code_best, (r_best, J_best) = finals[0]
    res = _finish(sol, lay, template, views, targets, y_best, code_best, steps, a3, r_best, J_best)
    if top_only and np.isfinite(finals[0][0]):
        # From above, a wilt shows only as a shorter leaf (to second order in t), and a slightly
        # wider segmentation is explained as cheaply by a larger leaf that droops a little as by
        # the template's own size; so the flat, level leaf of the same pose is fitted too, and it
        # is the answer unless the wilted one matches the photo visibly better.
        yf = flat_like(lay, y_best)
        yf, codef, nf, lf, rjf = solve_stage(sol, yf[None], a3)
        flat = _finish(sol, lay, template, views, targets, yf[0], codef[0], steps, a3, rjf[0][0], rjf[1][0])
        flat.steps = res.steps = steps = steps + int(nf.sum())
        gap_wilt = _outline_gap(res, views)
        gap_flat = _outline_gap(flat, views)
        if np.isfinite(lf[0]) and gap_flat <= gap_wilt + VISIBLE_PX:
            res = flat
    if rivals and res.converged:
        res.converged = False
        res.message = "; ".join(m for m in (res.message, rivals) if m)
    off = not _within(res, SEARCH_RATIO)
    if off and case.starts is None and any(v.base_from_stem for v in views):
        # The stem's base is only a hint: fitted from it, the leaf's outline is not within
        # tolerance of the photo's (a stem passing behind the blade meets the silhouette away
        # from the base), so every base is tried; whether the other fit wins is
        # :func:`_free_wins`'s call (most often, one of another shape is the leaf seen from its
        # other end: edge-on, the two look alike, and the stem marks the base).
        free = [replace(v, base_known=False, base_from_stem=False) if v.base_from_stem else v for v in views]
        other = _fit_case(replace(case, views=free), solver, max_steps)
        other.steps += res.steps
        gap, gap_other = _outline_gap(res, views), _outline_gap(other, views)
        if _stem_at_tip(other, views):
            # the other fit is the leaf read from its other end, its tip where the stem meets
            # it: a stem joins a leaf at its base, so the stem's reading stays
            res.message = "; ".join(m for m in (res.message, (
                f"a fit from the other end matches the outline {'as well' if gap_other >= gap else 'better'} "
                f"({gap_other:.1f} vs {gap:.1f} px), but with its tip where the stem meets the leaf")) if m)
        elif _free_wins(res, other, gap, gap_other):
            return other
        res.steps = other.steps
    return res


def _stem_at_tip(res: FitResult, views) -> bool:
    """Whether, in a view whose base hint is where a stem met the leaf, ``res``'s leaf tip
    (the midvein's last joint, projected) lies within ``STEM_AT_TIP`` of the leaf's length of
    that point."""
    if res.traits is None or res.template is None:
        return False
    tip = int(res.template.skeleton.vein_joints(0)[-1])
    length = float(res.pose["scale"]) * float(res.template.length_cm)
    for k, v in enumerate(views):
        if not (v.base_from_stem and isinstance(v.camera, OrthographicCamera)):
            continue
        at = np.asarray(_project(v.camera, jnp.asarray(res.joints[tip : tip + 1], dtype=float)))[0]
        at = at - np.asarray(_project(v.camera, jnp.zeros((1, 3))))[0] + np.asarray(res.pose["base_px"][k])
        if np.linalg.norm(at - np.asarray(v.camera.anchor)) <= STEM_AT_TIP * length * float(v.camera.px_per_cm):
            return True
    return False


def _free_wins(res: FitResult, other: FitResult, gap: float, gap_other: float) -> bool:
    """Whether ``other``, fitted from every base, replaces ``res``, fitted from the stem's
    base and not within tolerance (``gap``, ``gap_other``: :func:`_outline_gap`).

    Of about the same shape (chord droops within ``RIVAL_DROOP_DEG``), it does if it converged
    or its outline strays visibly less (by ``VISIBLE_PX``). Of another shape, only if its
    outline strays clearly less (by ``OVERRULE_PX``): a thin leaf seen edge-on looks alike
    from either end, and the stem marks which end is the base; a stem that passes behind the
    blade, away from the base, leaves a fit that misses the photo by more. Otherwise ``res``
    stays; if ``other`` converged to another shape, ``res``'s message says the photo leaves it
    undecided."""
    d_res, d_other = _droop_of(res), _droop_of(other)
    if abs(d_other - d_res) <= RIVAL_DROOP_DEG:
        return _tight(other) or gap_other + VISIBLE_PX < gap
    if gap_other + OVERRULE_PX < gap:
        return True
    if _tight(other):
        res.message = "; ".join(m for m in (res.message, (
            f"ambiguous: a fit from another base matches about as well (outline {gap_other:.1f} vs {gap:.1f} px) "
            f"with a droop of {d_other:.0f} instead of {d_res:.0f} deg")) if m)
    return False


#: The search's own test of a fit, stricter than the verdict's (``MAX_BOUNDARY_RATIO``): a fit
#: whose outline strays more than this fraction of the silhouette's thickness is tried again
#: (from every base, past vertical), and only a fit within it counts as a converged rival. A
#: fit tried again only where the verdict fails missed better fits (a leaf fitted 6 deg off
#: from its stem's base was accepted where the fit from every base gave 1.6 deg).
SEARCH_RATIO = 0.25


def _within(res: FitResult, ratio: float) -> bool:
    """Whether every view's outline lies within :func:`boundary_tolerance` of ``ratio``."""
    return all(q["boundary_px"] <= boundary_tolerance(q["thickness_px"], q["length_px"], ratio) for q in res.quality)


def _tight(res: FitResult) -> bool:
    """Whether ``res`` converged with its outline within the search's tolerance
    (``SEARCH_RATIO``)."""
    return bool(res.converged) and _within(res, SEARCH_RATIO)


def _droop_of(res: FitResult) -> float:
    """The fit's chord droop angle, deg (NaN without traits)."""
    return float(res.traits.droop_angle_deg) if res.traits is not None else math.nan


def _stage_args(lay, targets, stage, incline, y_ref, known, robust):
    """A stage's arguments for the solver, with the fit's inclination prior."""
    return make_args(lay.arrays, targets, stage.replace(incline=incline), y_ref=y_ref, base_known=known, robust_px=robust)


def _score_args(lay, views, incline, y_ref, known, robust, pull=0.0):
    """Stage 0's arguments: the first stage's, on fewer silhouette samples."""
    coarse = [ViewTarget.from_mask(v.mask, v.camera, sdf=v.sdf, **SCORE_SAMPLES) for v in views]
    return _stage_args(lay, coarse, STAGES["profile"].replace(pull=pull), incline, y_ref, known, robust)


def prefetch(template, *, view: str = "side", solver: str = "levenberg-marquardt", max_steps: int = 60) -> None:
    """Load the compiled programs that fitting ``template`` to one ``view`` photo runs, without
    fitting: from the persistent cache when it is on and holds them, else compiled (and, with
    the cache on, stored). Loading the solver takes about a second even from the cache, so
    ``wiltfit fit`` runs this in a thread while the photo is segmented; a fit that starts
    meanwhile waits for it rather than loading the programs twice.

    The programs depend on the template's size bucket and the view only, so a stand-in
    silhouette serves. Does nothing for a solver given as an object (not a name)."""
    if not isinstance(solver, str):
        return
    top_only = view == "top"
    lay = layout_of(template, 1, fold_up=0.0 if top_only else SIDE_FOLD_UP)
    mask = np.zeros((48, 96), dtype=bool)
    mask[20:28, 8:88] = True
    views = [View.orthographic(mask, px_per_cm=4.0, view=view, base=(8.0, 24.0))]
    incline = TOP_INCLINE if top_only else 0.0
    y_ref, known, robust = np.zeros(lay.n_params), [True], [1.0]
    args = _stage_args(lay, [ViewTarget.from_mask(mask, views[0].camera)], STAGES["profile"], incline, y_ref, known, robust)
    sol = get_solver(solver, max_steps)
    # in the order the fit needs them: scoring, solving, then the world the result reads
    sol.prepare_loss(np.zeros((SCORE_CHUNK, lay.n_params)), _score_args(lay, views, incline, y_ref, known, robust))
    sol.prepare(np.zeros((1, lay.n_params)), args)
    sol.world.lower(jnp.zeros(lay.n_params), args.tpl, 1, 2, args.w.pull).compile()


def _outline_gap(res: FitResult, views) -> float:
    """How far the fitted outline strays from the photos' where it strays most, px, over the
    views (:func:`outline_distance`)."""
    return max(outline_distance(m, v.mask) for m, v in zip(res.masks, views))


#: Per-joint logit of the flat leaf a top view's fit is compared with: t is 1e-13 and, with
#: its derivative as small, stays there.
FLAT_Z = -30.0
#: px: a wilted fit seen from above is kept only if its outline strays from the photo's less,
#: by more than this, than the flat leaf's does (:func:`outline_distance`).
VISIBLE_PX = 1.0

#: px: a fit from another base, of another shape, replaces the stem's only if its outline
#: strays less by more than this (:func:`_free_wins`).
OVERRULE_PX = 4.0
#: ... and never if its tip lies within this fraction of the leaf's length of where the stem
#: met the leaf (the leaf read from its other end: a stem joins a leaf at its base).
STEM_AT_TIP = 0.1

#: deg: a fit by eq. (1) that hangs at least this steeply (chord droop) and is not within
#: tolerance is fitted again with the joints turning toward a direction this many degrees past
#: straight down, back toward the base (a tip curled under: eq. (1)'s joints, each turning toward
#: straight down, hang at most vertical); the better match wins (:func:`_fit_case`).
HOOK_DROOP_DEG = 30.0
PULL_TILTS_DEG = (45.0,)

#: Two starts whose first-stage costs are within this factor explain the photo about as well.
RIVAL_COST = 1.25
#: ... and if their chord droops differ by more than this (deg), the photo does not decide.
RIVAL_DROOP_DEG = 5.0


def _rivals(sol, lay, Ys, loss, best, args, n_views) -> str:
    """Why the photo leaves the shape undecided, or "": another track of stage 1 fits about as
    well (cost within ``RIVAL_COST``) with a chord droop more than ``RIVAL_DROOP_DEG`` apart
    (a leaf seen from its other end, or turned the other way)."""
    tip = int(lay.veins[0][-1])

    def droop(y):
        _, _, _, joints = sol.world(jnp.asarray(y), args.tpl, n_views, 2, args.w.pull)
        d = np.asarray(joints[tip] - joints[0])
        return math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1])))

    lb = float(loss[best])
    if not np.isfinite(lb):
        return ""
    d0 = droop(Ys[best])
    for i in range(len(Ys)):
        if i != best and np.isfinite(loss[i]) and loss[i] <= RIVAL_COST * lb:
            di = droop(Ys[i])
            if abs(di - d0) > RIVAL_DROOP_DEG:
                return (f"ambiguous: another pose explains the silhouette about as well (cost {loss[i]:.3g} vs "
                        f"{lb:.3g} px^2) with a droop of {di:.0f} instead of {d0:.0f} deg")
    return ""


def in_chunks(f, X: np.ndarray, size: int) -> np.ndarray:
    """``f`` of the rows of ``X``, ``size`` rows at a time (the last chunk padded with copies of
    its first row and cut back), so that a compiled ``f`` sees one shape."""
    out = []
    for i in range(0, len(X), size):
        chunk = X[i : i + size]
        pad = size - len(chunk)
        if pad:
            chunk = np.concatenate([chunk, np.repeat(chunk[:1], pad, axis=0)])
        out.append(np.asarray(f(jnp.asarray(chunk)))[: size - pad])
    return np.concatenate(out) if out else np.zeros(0)


def score_starts(sol, Y: np.ndarray, args) -> np.ndarray:
    """Stage-1 cost of every candidate, ``SCORE_CHUNK`` at a time."""
    return in_chunks(lambda c: sol.loss(c, args), Y, SCORE_CHUNK)


def solve_stage(sol, Y0: np.ndarray, args):
    """One stage on every track (a stage out of steps hands on where it got to), one track at a
    time: every stage and step budget then runs one compiled program (a batch of 4 starts was
    a program of its own, to compile and to load, for no less work on a CPU)."""
    outs = [[np.asarray(x) for x in sol.solve(jnp.asarray(Y0[i : i + 1]), args)] for i in range(len(Y0))]
    y, code, n, loss, r, J = (np.concatenate([o[k] for o in outs]) for k in range(6))
    return y, code, n.astype(int), loss, (r, J)


def _restart_veins(lay: Layout, y) -> np.ndarray:
    """``y`` with every vein but the midvein wilting uniformly like the joint it branches from
    (the profile folded into the per-joint corrections): the start of stage 4."""
    z = lay.z_of(y)
    return lay.with_z(y, z[np.asarray(lay.arrays.restart_from)])


_LAYOUTS: dict = {}


def layout_of(template, n_views: int, offset_dim: int = 2, fold_up: float = 0.0) -> Layout:
    """The template's :class:`Layout` (built once per template, number of views, kind of base
    offset and ``fold_up``)."""
    import weakref

    key = (id(template), n_views, offset_dim, float(fold_up))
    ent = _LAYOUTS.get(key)
    if ent is not None and ent[0]() is template:
        return ent[1]
    lay = Layout(template, n_views, offset_dim=offset_dim, fold_up=fold_up)
    try:
        ref = weakref.ref(template)
    except TypeError:  # not weak-referenceable: keep it alive with its layout
        ref = (lambda t: (lambda: t))(template)
    _LAYOUTS[key] = (ref, lay)
    return lay


@jax.jit
def _project(camera, points):
    return camera.project(points)


def _finish(sol, lay: Layout, template, views, targets, y, code, steps, args, r, J) -> FitResult:
    """The :class:`FitResult` of parameters ``y`` (code, steps: the solver's outcome; ``r`` and
    ``J``: the residual and its Jacobian at ``y``, from the solve)."""
    y, finite, messages = checked_params(y)
    nv = len(views)
    world_pad, off, t, world_j = sol.world(jnp.asarray(y), args.tpl, nv, 2, args.w.pull)
    off = np.asarray(off)
    nV, nJ = len(template.vertices), template.n_joints
    world_v, t, world_j = np.asarray(world_pad)[:nV], np.asarray(t)[:nJ], np.asarray(world_j)[:nJ]
    p = y[:N_POSE]
    scale = float(np.exp(p[3]))
    faces = np.asarray(template.faces)
    masks, ious, pixels, bases, quality = [], [], [], [], []
    for k, v in enumerate(views):
        # projected at the bucket's size (one compiled projection), then cut to the template's
        px = np.asarray(_project(v.camera, world_pad))[:nV] + off[k]
        pixels.append(px)
        m = render_mask(px, faces, v.mask.shape)
        masks.append(m)
        ious.append(iou(m, v.mask))
        s_px = float(v.camera.px_per_cm) if isinstance(v.camera, OrthographicCamera) else 50.0
        quality.append(fit_quality(m, v.mask, length_px=scale * float(template.length_cm) * s_px))
        bases.append((np.asarray(_project(v.camera, jnp.zeros((1, 3))))[0] + off[k]).tolist())
    t_se, pose_se = standard_errors(lay, y, r, J, nJ, scale)
    poseinfo = dict(
        azimuth_deg=math.degrees(p[0]), inclination_deg=math.degrees(p[1]), roll_deg=math.degrees(p[2]),
        scale=scale, base_px=bases, pull_deg=math.degrees(float(args.w.pull)),
    )
    n_sil = sum(tg.n_samples for tg in targets) + args.tpl.inside_w.shape[0] * nv
    rms = float(np.sqrt(np.sum(r[:n_sil] ** 2)))  # residual rows are pre-normalised to a mean
    traits = None
    if np.all(np.isfinite(world_v)):
        from ..traits import leaf_traits

        traits = leaf_traits(world_v, template, joints=world_j)
    else:
        messages.append("the fitted shape is not finite")
    for k, q in enumerate(quality):
        if not q["boundary_px"] <= q["tolerance_px"]:
            name = views[k].view
            messages.append(
                f"the fitted outline is {q['boundary_px']:.1f} px from the {name} silhouette's "
                f"(tolerance {q['tolerance_px']:.1f} px for a silhouette {q['thickness_px']:.0f} px thick): "
                "the silhouette may not be this leaf, or the scale is wrong"
            )
    result = OUTCOMES[int(code)]
    # out of steps is no failure where the outline is within tolerance (the photo decides);
    # non-finite values or a singular system are
    solved = code in (0, 1)
    if not solved:
        messages.append(f"the solver stopped: {result}")
    converged = (
        finite and traits is not None and solved and all(q["boundary_px"] <= q["tolerance_px"] for q in quality)
    )
    return FitResult(
        t=t, t_se=t_se, pose=poseinfo, pose_se=pose_se, residual_px=rms, iou=min(ious), iou_per_view=ious,
        quality=quality, converged=bool(converged), result=result, message="; ".join(messages), steps=int(steps),
        vertices=world_v, joints=world_j, traits=traits, masks=masks, template=template,
        target_masks=[v.mask for v in views], params=y, pixels=pixels, cost=float(r @ r),
    )


def flat_like(lay: Layout, y) -> np.ndarray:
    """``y`` with the leaf flat and level: inclination 0, and every joint's ``t`` held at
    1e-13 by the profiles' constants (which no prior pulls on), so that no step leaves it."""
    p, off, _, _ = lay.split(np.asarray(y, dtype=float))
    p = p.copy()
    p[1] = 0.0
    return lay.pack(*p, off, lay.profile((FLAT_Z, 0.0, 0.0)), np.zeros(lay.size["joints"]))


def checked_params(y) -> tuple[np.ndarray, bool, list]:
    """``(y with non-finite entries set to 0, whether all were finite, the messages to report)``
    of a solve's parameters."""
    y = np.asarray(y, dtype=float)
    if np.all(np.isfinite(y)):
        return y, True, []
    return np.where(np.isfinite(y), y, 0.0), False, ["the solver produced non-finite parameters"]


def standard_errors(lay: Layout, y, r, J, n_joints: int, scale: float):
    """Gauss-Newton standard errors from the Jacobian at the solution; NaN for what the
    residual does not determine (a column of zeros, or a singular normal matrix)."""
    m_res, n_par = J.shape
    dof = max(m_res - n_par, 1)
    s2 = float(r @ r) / dof
    A = J.T @ J
    nan = np.full(n_joints, np.nan)
    if not np.all(np.isfinite(A)):
        return nan, {}
    ev, U = np.linalg.eigh(A)
    tol = max(float(ev.max()), 1e-300) * 1e-10
    ok = ev > tol
    cov = s2 * (U[:, ok] / ev[ok]) @ U[:, ok].T
    null = U[:, ~ok]
    undetermined = np.any(np.abs(null) > 1e-3, axis=1) if null.size else np.zeros(n_par, dtype=bool)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    sd = np.where(undetermined, np.nan, sd)
    # t = t_of_z(basis @ coef + delta): d t / d y by the chain rule
    z = lay.z_of(y)
    dt = dt_dz(z, np.asarray(lay.arrays.t_up))
    c0 = lay.coef_start
    Jt = np.zeros((z.size, n_par))
    Jt[:, c0 : c0 + lay.n_coef] = lay.basis * dt[:, None]
    Jt[:, c0 + lay.n_coef :] = np.diag(dt)
    t_var = np.einsum("ip,pq,iq->i", Jt, cov, Jt)
    used = np.abs(Jt) > 0
    t_und = (used & undetermined[None, :]).any(axis=1)
    t_se = np.where(t_und, np.nan, np.sqrt(np.clip(t_var, 0, None)))[:n_joints]
    t_se[0] = np.nan  # the root's t is unused
    pose_se = dict(
        azimuth_deg=math.degrees(sd[0]), inclination_deg=math.degrees(sd[1]), roll_deg=math.degrees(sd[2]),
        scale=scale * sd[3], base_px=(sd[N_POSE:c0].reshape(-1, lay.offset_dim) * OFFSET_PX).tolist(),
    )
    return t_se, pose_se


# ----------------------------------------------------------------------------- entry points
def _check_views(views) -> list:
    views = list(views)
    if not views:
        raise WiltfitError("views must contain at least one view")
    for v in views:
        if not isinstance(v, View):
            raise WiltfitError(f"views must be View objects; got {type(v).__name__}")
    return views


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
    solver : str, optimistix solver or Solver subclass
        ``"levenberg-marquardt"`` (default), ``"dogleg"``, ``"gauss-newton"``, ``"bfgs"``, an
        optimistix least-squares solver / minimiser instance, or a subclass of
        :class:`wiltfit.fit._objective.Solver` that replaces each stage's solve (an internal
        hook: the benchmarks run SciPy through it).
    starts : sequence of (azimuth_deg, inclination_deg), optional
        Starting poses (guessed from the silhouettes when absent).
    max_steps : int
        Solver steps per stage.
    warm_start : FitResult, optional
        Also start from this fit (a previous frame of a time series).
    temporal_weight : float
        Weight of the pull toward ``warm_start`` (smoothness in time); needs ``warm_start``.
    robust_px : float, optional
        Scale of the robust coverage loss, px (default: half the leaf's length in px).

    Returns
    -------
    FitResult

    Notes
    -----
    Each joint turns toward straight down by eq. (1), so the fitted chain hangs at most
    vertical. Where that fit hangs steeply (chord droop ``HOOK_DROOP_DEG`` or more) and is not
    within tolerance, and a side view is among the views, the leaf is fitted again with every
    joint turning toward a direction ``PULL_TILTS_DEG`` past straight down, back toward the
    base (a tip curled under, toward the stem). That fit is the answer if it hangs at least
    about as steeply and converges, or matches visibly better; ``pose["pull_deg"]`` says
    which.
    """
    views = _check_views(views)
    if temporal_weight < 0:
        raise WiltfitError(f"temporal_weight must be >= 0; got {temporal_weight}")
    case = _Case(views, template, warm_start, float(temporal_weight), starts, robust_px)
    return _fit_case(case, solver, max_steps)


def _silhouette_of(photo) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``(mask, sdf, with_stem)`` from an RGB photo (or its file), a bool mask or a
    :class:`wiltfit.silhouette.Silhouette`; ``with_stem`` is a photo's leaf with its stem kept
    (the same segmentation), None for a mask."""
    from ..images import check_mask

    if hasattr(photo, "mask") and hasattr(photo, "sdf"):
        return check_mask(np.asarray(photo.mask), "mask", min_pixels=10), np.asarray(photo.sdf, dtype=float), None
    a = np.asarray(photo) if not isinstance(photo, (str, bytes)) and not hasattr(photo, "__fspath__") else None
    if a is not None and a.ndim == 2 and a.dtype == bool:
        return check_mask(a, "mask", min_pixels=10), None, None
    from ..segmentation import segment_leaf_with_stem

    m, whole = segment_leaf_with_stem(photo)
    return check_mask(np.asarray(m, dtype=bool), "mask", min_pixels=10), None, whole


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
        Pixel of the leaf base in the photo, a hint; estimated from the silhouette when absent.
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
    v = photo_view(photo, px_per_cm=px_per_cm, base=base, view=view)
    return fit_views([v], template, **kwargs)


def photo_view(
    photo,
    *,
    px_per_cm: float,
    base: tuple[float, float] | None = None,
    view: str = "side",
) -> View:
    """The :class:`View` that :func:`fit_photo` fits: the photo's leaf silhouette (a side
    view's stem and a top view's petiole cut off; where a stem meets the leaf, the base hint)
    and its orthographic camera. Frames of :func:`fit_series` are made the same way.

    Parameters are :func:`fit_photo`'s.

    Raises
    ------
    WiltfitError
        If no leaf is found in the photo, or a parameter is invalid.
    """
    from ..images import check_positive, finite_vector

    s = check_positive(px_per_cm, "px_per_cm")
    if view not in ("side", "top"):
        raise WiltfitError(f"view must be 'side' or 'top'; got {view!r}")
    if base is not None:
        base = finite_vector(base, "base", 2, "a pixel (u, v)")
    mask, sdf, whole = _silhouette_of(photo)
    from_stem = False
    if view == "top":
        mask, sdf = _without_petiole(mask, photo), None
    else:
        mask, stem_base = _without_stem(mask, whole)
        if stem_base is not None:
            sdf = None
            if base is None:  # where the stem meets the leaf: the base, as a hint
                base, from_stem = stem_base, True
    v = View.orthographic(mask, px_per_cm=s, view=view, base=base, sdf=sdf)
    return replace(v, base_from_stem=True) if from_stem else v


def _without_stem(mask: np.ndarray, whole: np.ndarray | None):
    """A side view's silhouette without the stem, and where the stem met the leaf (the base).

    For a photo, the leaf's silhouette comes without its stem (``segment_leaf`` removes stems);
    the stem is what the same segmentation keeps with the stem (``whole``), and the base is
    where its largest piece touches the leaf. For a bare mask (``whole`` None), a stem that runs
    off the image is split off (:func:`wiltfit.segmentation.split_stem`).
    """
    from scipy import ndimage

    from ..segmentation import split_stem

    if whole is None:
        return split_stem(mask)
    full = whole
    stem = full & ~mask
    touch = ndimage.binary_dilation(mask, structure=np.ones((3, 3)))
    lab, n = ndimage.label(stem, structure=np.ones((3, 3)))
    best, size = 0, 0
    for k in range(1, n + 1):
        part = lab == k
        if (part & touch).any() and part.sum() > size:
            best, size = k, int(part.sum())
    if not best or size < 10:
        return mask, None
    contact = ndimage.binary_dilation(lab == best, structure=np.ones((3, 3))) & mask
    cv, cu = np.nonzero(contact)
    return mask, np.array([float(cu.mean()), float(cv.mean())])


def _without_petiole(mask: np.ndarray, photo) -> np.ndarray:
    """A top view's silhouette with the petiole cut off as a template's is
    (:func:`wiltfit.scan.find_base_tip`): the template has no petiole, and a stalk left in the
    silhouette would pull the leaf toward it."""
    from ..scan import find_base_tip

    image = None
    a = np.asarray(photo) if not isinstance(photo, (str, bytes)) and not hasattr(photo, "__fspath__") else None
    if a is not None and a.ndim == 3:
        image = a
    try:
        blade = find_base_tip(mask, image)[2]["blade"]
    except WiltfitError:
        return mask
    return blade if blade.sum() >= 0.8 * mask.sum() else mask


def fit_series(
    frames: Sequence[Sequence[View]],
    template,
    *,
    temporal_weight: float = 0.02,
    **kwargs,
) -> list[FitResult]:
    """Fit a time series of one leaf: frame k also starts from frame k-1's fit and is pulled
    toward it with ``temporal_weight`` (smoothness in time). Each frame is a list of views."""
    out: list[FitResult] = []
    for views in frames:
        prev = out[-1] if out and out[-1].converged else None
        out.append(
            fit_views(list(views), template, warm_start=prev, temporal_weight=temporal_weight if prev else 0.0, **kwargs)
        )
    return out


def fit_batch(
    cases: Sequence[Sequence[View]],
    template,
    *,
    starts: Sequence[tuple[float, float]] | None = None,
    max_steps: int = 60,
    solver: str = "levenberg-marquardt",
) -> list[FitResult]:
    """Fit many leaves: each case (a list of views) with ``template``, or with its own when
    ``template`` is a sequence of templates. Every leaf of a size bucket runs through the same
    compiled stages (:func:`fit_views`), so a batch compiles once."""
    cases = [_check_views(c) for c in cases]
    if not cases:
        raise WiltfitError("cases must contain at least one case")
    templates = list(template) if isinstance(template, (list, tuple)) else [template] * len(cases)
    if len(templates) != len(cases):
        raise WiltfitError(f"give one template, or one per case ({len(cases)}); got {len(templates)}")
    return [_fit_case(_Case(c, tp, starts=starts), solver, max_steps) for c, tp in zip(cases, templates)]
