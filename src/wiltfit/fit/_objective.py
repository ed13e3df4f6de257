"""The fit's objective: silhouette terms in every view plus weak priors, and the compiled solver.

``residual(ys, args)`` is a pure function of the scaled parameters and :class:`FitArgs`; the
template, the silhouettes, the stage's weights and a warm start all travel in ``args``, so one
compiled program serves every leaf of a size bucket, every photo and every stage.

Why the priors are what they are. The silhouette terms are mean squares in px², so a prior
adds px² too, and each one is kept far below what a visible mismatch costs:

- ``flat`` pulls each joint's ``t`` (not its logit) toward 0. A flat leaf seen from above only
  shortens when it wilts, so the photo says nothing to first order about small t: a prior that
  pulled toward t = ½ (as a prior on the logit around 0 does) made such a leaf hang down.
  Toward 0 a leaf wilts only as far as its silhouette shows.
- ``delta`` and ``smooth`` keep the per-joint corrections small and smooth along each vein
  (stiff in the first stage, which fits the profiles only).
- ``incline`` (only without a side view) keeps the base's inclination near 0: from above, a
  leaf raised by an angle looks the same as one lowered by it, and as a shorter one.
- ``roll`` and ``scale`` keep the leaf near unrolled and near the template's size; ``offset``
  keeps a base pixel the user gave near where it was put; ``ref`` pulls toward the previous
  frame of a time series.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from ..camera import gravity_in_leaf, leaf_rotation
from ..deform import skin
from ..kinematics import pose
from ..residual import POINT_UNIT_CM, PointTarget, point_residual, silhouette_residual
from ._export import Persistent
from ._template import N_POSE, OFFSET_PX, TemplateArrays, t_of_z

__all__ = ["Stage", "FitArgs", "residual", "world_vertices", "Solver", "get_solver", "make_args", "STAGES", "OUTCOMES"]


@dataclass(frozen=True)
class Stage:
    """One stage of the fit: prior weights (px² at full weight) and the residual's sharpness.

    Attributes
    ----------
    name : str
    delta, smooth, flat, shape, roll, scale, offset, ref : float
        Prior weights (see the module docstring).
    sharpness : float
        1/px: how quickly the silhouette penalties vanish on the right side of an edge.
    pull : float
        Not a weight: how far (rad) the direction every joint turns toward is tilted from
        straight down, back toward the leaf's base (:func:`pull_in_leaf`); 0 is eq. (1).
    """

    name: str
    delta: float
    smooth: float
    flat: float
    shape: float
    roll: float
    scale: float
    offset: float
    ref: float = 0.0
    sharpness: float = 1.0
    incline: float = 0.0
    pull: float = 0.0

    def replace(self, **kw) -> "Stage":
        from dataclasses import replace

        return replace(self, **kw)

    def weights(self) -> "Weights":
        return Weights(**{k: jax.device_put(float(getattr(self, k))) for k in Weights.__annotations__})


class Weights(eqx.Module):
    """A stage's prior weights (and its pull) as arrays (traced: changing them does not
    recompile)."""

    delta: Float[Array, ""]
    smooth: Float[Array, ""]
    flat: Float[Array, ""]
    shape: Float[Array, ""]
    roll: Float[Array, ""]
    scale: Float[Array, ""]
    offset: Float[Array, ""]
    ref: Float[Array, ""]
    sharpness: Float[Array, ""]
    incline: Float[Array, ""]
    pull: Float[Array, ""]


#: The stages. 1: pose and profiles from many starts (per-joint corrections pinned by a stiff
#: prior; roll and scale held: on a nearly edge-on view a smaller, rolled leaf can mimic a
#: wrongly turned one). 2: everything, weakly regularised. 3: a sharper residual (8/px) and
#: priors a hundred times weaker, to place the leaf's edge to a fraction of a pixel.
STAGES = {
    "profile": Stage("profile", delta=100.0, smooth=1.0, flat=0.02, shape=0.002, roll=5.0, scale=30.0, offset=0.02),
    "joints": Stage("joints", delta=0.02, smooth=0.5, flat=0.02, shape=0.002, roll=0.5, scale=10.0, offset=0.02),
    "refine": Stage(
        "refine", delta=2e-4, smooth=5e-3, flat=0.02, shape=2e-5, roll=0.5, scale=10.0, offset=0.02, sharpness=8.0
    ),
}


class FitArgs(eqx.Module):
    """Everything the residual reads besides the parameters (all traced)."""

    tpl: TemplateArrays
    targets: tuple
    w: Weights
    colscale: Float[Array, " p"]
    y_ref: Float[Array, " p"]
    base_known: Float[Array, " o"]
    robust_px: Float[Array, " v"]


def _split(y, n_views: int, n_coef: int, offset_dim: int = 2):
    p = y[:N_POSE]
    c0 = N_POSE + offset_dim * n_views
    off = (y[N_POSE:c0] * OFFSET_PX).reshape(n_views, offset_dim)
    return p, off, y[c0 : c0 + n_coef], y[c0 + n_coef :]


def pull_in_leaf(R, tilt):
    """The direction eq. (1) turns every joint toward, in the leaf frame: world down
    (:func:`wiltfit.camera.gravity_in_leaf`) tilted by ``tilt`` rad toward the leaf's base
    (against the horizontal heading of its +X). At ``tilt`` 0 it is world down exactly.

    A leaf that curls past vertical (its tip turned back under, toward the stem) is out of
    reach of joints that each turn toward straight down: the chain hangs at most vertical. Its
    joints turning toward a direction past vertical reach such a hook."""
    from ..kinematics import safe_norm

    down = gravity_in_leaf(R)
    h = jnp.stack([R[0, 0], R[1, 0], jnp.zeros_like(R[0, 0])])
    n = safe_norm(h)
    h = jnp.where(n > 1e-9, h / jnp.where(n > 1e-9, n, 1.0), jnp.zeros(3))
    # R.T @ (-cos(tilt) z - sin(tilt) h): exactly gravity_in_leaf(R) at tilt 0
    return jnp.cos(tilt) * down - jnp.sin(tilt) * (R.T @ h)


def world_vertices(y, tpl: TemplateArrays, n_views: int, offset_dim: int = 2, pull=0.0):
    """``(world vertices (V, 3) cm, base offsets (views, offset_dim), t (J,), joints (J, 3) cm)``
    of unscaled parameters ``y`` (a photo's offset is a pixel shift, px; a cloud's a 3D
    translation in :data:`wiltfit.residual.POINT_UNIT_CM`), the joints turning toward
    :func:`pull_in_leaf` (``pull``, rad; 0: straight down, eq. (1)). Pure JAX."""
    p, off, coef, delta = _split(y, n_views, tpl.basis.shape[1], offset_dim)
    R = leaf_rotation(jnp.rad2deg(p[0]), jnp.rad2deg(p[1]), jnp.rad2deg(p[2]))
    scale = jnp.exp(p[3])
    t = t_of_z(tpl.basis @ coef + delta, tpl.t_up)
    P, Rj = pose(tpl.rest, tpl.parent, t, down=pull_in_leaf(R, pull))
    verts = skin(P, Rj, tpl.rest, tpl.vertices, tpl.bind_joints, tpl.bind_weights)
    return scale * verts @ R.T, off, t, scale * P @ R.T


def residual(ys, args: FitArgs):
    """The residual vector of scaled parameters ``ys = y * colscale`` (px; its sum of squares
    is the cost in px²)."""
    tpl, w = args.tpl, args.w
    nv = len(args.targets)
    dim = args.targets[0].offset_dim  # every target of a fit is of one kind
    y = ys / args.colscale
    world, off, t, _ = world_vertices(y, tpl, nv, dim, w.pull)
    res = []
    for k, tg in enumerate(args.targets):
        if isinstance(tg, PointTarget):  # a cloud: the mesh in the target's frame and unit
            local = world / POINT_UNIT_CM + off[k]
            samples = jnp.concatenate([local[tpl.inside_idx], jnp.mean(local[tpl.inside_faces], axis=1)])
            res.append(
                point_residual(
                    local, tg, faces=tpl.faces, vertex_faces=tpl.vertex_faces, face_valid=tpl.face_valid,
                    samples=samples, sample_weights=tpl.inside_w, robust=args.robust_px[k],
                )
            )
            continue
        px = tg.camera.project(world) + off[k]
        res.append(
            silhouette_residual(
                px, tg, faces=tpl.faces, points=tpl.inside_idx, centroids=tpl.inside_faces,
                robust_px=args.robust_px[k], sharpness=w.sharpness, face_valid=tpl.face_valid,
                point_weights=tpl.inside_w, vertex_faces=tpl.vertex_faces,
            )
        )
    p, off, coef, delta = _split(y, nv, tpl.basis.shape[1], dim)
    jv = tpl.joint_valid.astype(y.dtype)
    n = jnp.maximum(jnp.sum(jv), 1.0)
    n_rows = jnp.maximum(jnp.sum(jnp.any(tpl.d2 != 0, axis=1).astype(y.dtype)), 1.0)
    c0 = N_POSE + dim * nv
    res += [
        jnp.sqrt(w.flat / n) * t * jv,
        jnp.sqrt(w.delta / n) * delta * jv,
        jnp.sqrt(w.smooth / n_rows) * (tpl.d2 @ delta),
        jnp.sqrt(w.shape) * jnp.concatenate([coef[1:3], coef[4:6] * tpl.coef_valid[4:6].astype(y.dtype)]),
        jnp.stack([w.roll * p[2], w.scale * p[3], w.incline * p[1]]),
        jnp.sqrt(w.offset) * jnp.ravel(off) * args.base_known,
        jnp.sqrt(w.ref / n) * (y[c0:] - args.y_ref[c0:]),
    ]
    return jnp.concatenate(res)


def _loss(y, args):
    r = residual(y * args.colscale, args)
    return jnp.sum(r * r)


class _GramState(eqx.Module):
    gram: Array  # J^T J at the last accepted point
    grad: Array  # J^T r there


class GramDampedNewton(optx.AbstractDescent):
    """optimistix's damped Newton (Levenberg–Marquardt) descent, ``-(JᵀJ + λI)⁻¹ Jᵀr`` with
    ``λ = 1 / step_size``, for a flat parameter vector, with ``JᵀJ`` and ``Jᵀr`` formed once
    per accepted point.

    ``optx.DampedNewtonDescent`` with ``lx.Normal(lx.Cholesky())`` solves the same normal
    equations, but materialises the Jacobian (one forward pass per parameter) in every step,
    also in each step the trust region rejects, at the same point as the step before. Here
    that happens in :meth:`query`, which optimistix calls for accepted steps only; a rejected
    step re-solves the small ``(p, p)`` system with a larger damping."""

    def init(self, y, f_info_struct):
        del f_info_struct
        return _GramState(jnp.zeros((y.size, y.size), y.dtype), jnp.zeros_like(y))

    def query(self, y, f_info, state):
        del state
        eye = jnp.eye(y.size, dtype=y.dtype)
        J = jax.vmap(f_info.jac.mv, out_axes=1)(eye)  # (m, p): one pass per parameter
        return _GramState(J.T @ J, J.T @ f_info.residual)

    def step(self, step_size, state):
        # as optimistix's damped_newton_step: a step size of ~0 is an infinite damping
        pred = step_size > jnp.finfo(step_size.dtype).eps
        lm = jnp.where(pred, 1.0 / jnp.where(pred, step_size, 1.0), jnp.finfo(step_size.dtype).max)
        A = state.gram + lm * jnp.eye(state.gram.shape[0], dtype=state.gram.dtype)
        x = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A), state.grad)
        return -x, optx.RESULTS.successful


class GramLevenbergMarquardt(optx.AbstractGaussNewton):
    """``optx.LevenbergMarquardt`` (its trust region and termination) with
    :class:`GramDampedNewton` as the descent."""

    rtol: float
    atol: float
    norm: object
    descent: GramDampedNewton
    search: optx.ClassicalTrustRegion
    verbose: object

    def __init__(self, rtol: float, atol: float, norm=optx.max_norm):
        self.rtol, self.atol, self.norm = rtol, atol, norm
        self.descent = GramDampedNewton()
        self.search = optx.ClassicalTrustRegion()
        self.verbose = _silent


def _silent(**kwargs) -> None:
    """optimistix's ``verbose`` that prints nothing."""


_SOLVERS = {
    # The damped normal equations (SPD for any damping > 0) by Cholesky: half the time per
    # step of a QR of the tall damped Jacobian, same iterates here; the Jacobian's product
    # formed once per accepted step (GramDampedNewton).
    "levenberg-marquardt": lambda rtol, atol: GramLevenbergMarquardt(rtol=rtol, atol=atol),
    "dogleg": lambda rtol, atol: optx.Dogleg(rtol=rtol, atol=atol),
    "gauss-newton": lambda rtol, atol: optx.GaussNewton(rtol=rtol, atol=atol),
    "bfgs": lambda rtol, atol: optx.BFGS(rtol=rtol, atol=atol),
}

#: Outcome codes of a solve (traced as ints), by index.
OUTCOMES = ("successful", "max steps reached", "non-finite values", "singular linear system", "diverged")


def _residual_unscaled(y, args):
    return residual(y * args.colscale, args)


#: Starts of a cloud's loss evaluated together (lax.map's batch).
POINT_LOSS_BATCH = 4


def _losses(Y, args):
    """The cost of each of a batch of starts of one leaf (the args shared). A photo's starts
    are vmapped; a cloud's go four at a time (``lax.map``): its residual vmapped over 64
    starts took six times as long on a CPU (124 against 20 ms, measured)."""
    if isinstance(args.targets[0], PointTarget):
        return jax.lax.map(lambda y: _loss(y, args), Y, batch_size=POINT_LOSS_BATCH)
    return jax.vmap(_loss, in_axes=(0, None))(Y, args)


# Compiled once for every Solver: they do not depend on the solver setting.
_LOSS = Persistent(jax.jit(_losses), "loss")
_RESIDUAL = jax.jit(_residual_unscaled)
_JACOBIAN = jax.jit(jax.jacfwd(_residual_unscaled))
_WORLD = jax.jit(world_vertices, static_argnums=(2, 3))


class _Budgeted(optx.AbstractLeastSquaresSolver):
    """A least-squares solver that stops after ``args[1]`` steps, a traced number: one compiled
    loop serves every step budget (optimistix's ``max_steps`` is static, and each value of it
    was a program of its own to compile and to load). Out of budget, the outcome is
    optimistix's ``nonlinear_max_steps_reached``, as with ``max_steps``; the iterates are the
    inner solver's."""

    inner: optx.AbstractLeastSquaresSolver
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    norm: object = eqx.field(static=True)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        return self.inner.init(fn, y, args, options, f_struct, aux_struct, tags), jnp.array(0)

    def step(self, fn, y, args, options, state, tags):
        inner, k = state
        y, inner, aux = self.inner.step(fn, y, args, options, inner, tags)
        return y, (inner, k + 1), aux

    def terminate(self, fn, y, args, options, state, tags):
        inner, k = state
        done, result = self.inner.terminate(fn, y, args, options, inner, tags)
        spent = k >= args[1]
        result = optx.RESULTS.where(done, result, optx.RESULTS.where(spent, optx.RESULTS.nonlinear_max_steps_reached, result))
        return done | spent, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.inner.postprocess(fn, y, aux, args, options, state[0], tags, result)


#: The static step limit of the compiled loop; a budget up to it is traced (``Solver.max_steps``
#: above it compiles a loop of its own).
STEP_CAP = 256

_SOLVE_PROGRAMS: dict = {}


def _budgets(solver) -> bool:
    """Whether ``solver``'s steps can be budgeted at run time (a least-squares solver; a
    minimiser such as BFGS runs under optimistix's static ``max_steps``)."""
    return isinstance(solver, optx.AbstractLeastSquaresSolver)


def _solve_program(solver, name, rtol, atol, cap: int):
    """The compiled, batched solve of one solver setting, shared by every step budget."""
    key = (name if name is not None else id(solver), float(rtol), float(atol), int(cap))
    if key in _SOLVE_PROGRAMS:
        return _SOLVE_PROGRAMS[key]
    budgeted = _budgets(solver)
    if budgeted:
        solver = _Budgeted(solver, solver.rtol, solver.atol, solver.norm)

    def solve(y0, args, budget):
        J = jax.jacfwd(lambda y: residual(y, args))(y0)
        col = jnp.linalg.norm(J, axis=0)
        col = jnp.where(jnp.isfinite(col), col, 1.0)
        col = jnp.clip(col, 1e-3 * jnp.maximum(jnp.max(col), 1e-12), None)
        a = eqx.tree_at(lambda x: x.colscale, args, col)
        if budgeted:
            sol = optx.least_squares(lambda y, ab: residual(y, ab[0]), solver, y0 * col, args=(a, budget),
                                     max_steps=cap, throw=False)
        else:  # a minimiser (BFGS): its loop is compiled for its own max_steps (cap)
            sol = optx.least_squares(residual, solver, y0 * col, args=a, max_steps=cap, throw=False)
        r = residual(sol.value, a)
        code = jnp.select(
            [sol.result == optx.RESULTS.successful, sol.result == optx.RESULTS.nonlinear_max_steps_reached,
             sol.result == optx.RESULTS.nonfinite, sol.result == optx.RESULTS.singular],
            [0, 1, 2, 3], 4,
        )
        y = sol.value / col
        # the residual and its Jacobian at the solution, in unscaled parameters (for the
        # standard errors): part of this program, not two more to compile
        J_y = jax.jacfwd(lambda yy: residual(yy * col, a))(y)
        return y, code, sol.stats["num_steps"], jnp.sum(r * r), r, J_y

    def solve_each(Y0, args, budget):
        # one start after another (lax.map), not vmap: under vmap each of the solver's
        # conditionals (a rejected step, termination) runs both of its branches
        return jax.lax.map(lambda y0: solve(y0, args, budget), Y0)

    prog = jax.jit(solve_each)
    if name is not None:  # a named setting: kept on disk for later processes
        prog = Persistent(prog, f"solve-{name}-cap{cap}-{rtol}-{atol}")
    _SOLVE_PROGRAMS[key] = prog
    return prog


class Solver:
    """Compiled programs for one solver setting, shared by every template, photo and stage.

    ``solve(y0 (B, p), args)`` runs the least-squares solve on a batch of starts of one leaf and
    returns ``(y, outcome code (index into OUTCOMES), steps, cost, residual, jacobian)`` per
    start (the residual and its Jacobian in unscaled parameters, at ``y``), the parameters
    scaled inside by the Jacobian's column norms at the start (so that the damping treats every
    parameter alike); ``loss(y (B, p), args)`` is the cost of many candidates; ``residual``,
    ``jacobian`` (of one ``y``) and ``world`` are what the stages and the result read.

    Levenberg–Marquardt (the default) stops after an accepted step that changes every
    (column-scaled) parameter by less than ``atol + rtol |y_i|`` and every residual by less than
    ``atol + rtol |r_k|`` (optimistix's Cauchy test, max norm), or after ``max_steps`` steps.
    Every ``max_steps`` up to :data:`STEP_CAP` shares one compiled program (the budget is
    traced) for each batch size of starts.

    A subclass may replace :meth:`solve` alone (same arguments, same returns) and be passed as
    ``solver=`` to :func:`wiltfit.fit.fit_views`: every stage, start and result then runs as
    usual around another solve. ``benchmarks/bench_fit_scipy.py`` runs SciPy this way.
    """

    def __init__(self, solver="levenberg-marquardt", *, max_steps: int = 60, rtol: float = 1e-4, atol: float = 1e-4):
        from .._errors import WiltfitError

        name = solver if isinstance(solver, str) else None
        if isinstance(solver, str):
            if solver not in _SOLVERS:
                raise WiltfitError(f"solver must be one of {sorted(_SOLVERS)} or an optimistix solver; got {solver!r}")
            solver = _SOLVERS[solver](rtol, atol)
        self.max_steps = int(max_steps)
        self.rtol, self.atol = float(rtol), float(atol)
        cap = max(self.max_steps, STEP_CAP) if _budgets(solver) else self.max_steps
        self._solve = _solve_program(solver, name, rtol, atol, cap)
        self._budget = jnp.asarray(self.max_steps, dtype=jnp.int32)
        self.loss = _LOSS
        self.residual = _RESIDUAL
        self.jacobian = _JACOBIAN
        self.world = _WORLD

    def solve(self, y0, args):
        """``(y, code, steps, cost, residual, jacobian)``, each batched, of the solves from
        ``y0 (B, p)``."""
        return self._solve(y0, args, self._budget)

    def prepare(self, y0, args) -> None:
        """Load or compile :meth:`solve`'s program for arguments like these, without solving."""
        if isinstance(self._solve, Persistent):
            self._solve.prepare(y0, args, self._budget)

    def prepare_loss(self, y, args) -> None:
        """The same for :attr:`loss`."""
        if isinstance(self.loss, Persistent):
            self.loss.prepare(y, args)


_SOLVER_CACHE: dict = {}


def get_solver(solver="levenberg-marquardt", max_steps: int = 60, *, rtol: float = 1e-4, atol: float = 1e-4) -> Solver:
    """The shared :class:`Solver` for a setting (an optimistix solver instance gets its own; a
    :class:`Solver` subclass is built as ``solver(max_steps=max_steps, rtol=rtol, atol=atol)``)."""
    if isinstance(solver, type) and issubclass(solver, Solver):
        key = (solver, int(max_steps), float(rtol), float(atol))
        if key not in _SOLVER_CACHE:
            _SOLVER_CACHE[key] = solver(max_steps=max_steps, rtol=rtol, atol=atol)
        return _SOLVER_CACHE[key]
    key = (solver if isinstance(solver, str) else id(solver), int(max_steps), float(rtol), float(atol))
    if key not in _SOLVER_CACHE:
        _SOLVER_CACHE[key] = Solver(solver, max_steps=max_steps, rtol=rtol, atol=atol)
    return _SOLVER_CACHE[key]


def make_args(tpl, targets, stage: Stage, *, y_ref, base_known, robust_px) -> FitArgs:
    y_ref = jax.device_put(np.asarray(y_ref, dtype=float))
    dim = targets[0].offset_dim
    return FitArgs(
        tpl=tpl,
        targets=tuple(targets),
        w=stage.weights(),
        colscale=jnp.ones_like(y_ref),
        y_ref=y_ref,
        base_known=jax.device_put(np.repeat(np.asarray(base_known, dtype=float), dim)),
        robust_px=jax.device_put(np.asarray(robust_px, dtype=float)),
    )
