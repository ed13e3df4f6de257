"""Fitting the wilting model to a 3D point cloud of one leaf: the photo fit's engine, in 3D.

The unknowns are the photo fit's (azimuth, inclination, roll, scale, the profile coefficients
and per-joint corrections of ``t``), with the base offset a 3D translation instead of a pixel
shift; the residual is :func:`wiltfit.residual.point_residual` (robust, both ways: each point
to the nearest leaf triangle, each leaf sample to the nearest point). The same compiled
Levenberg–Marquardt solve, stages and scoring as the photo fit run it
(:mod:`wiltfit.fit._objective`).

Where it starts. Nothing from the truth: the base is one end of the cloud's centreline (the
longest path through its minimum spanning tree), or where that line first enters the blade (a
stem or petiole beyond the blade is thin), or near ``base``, a hint; the azimuth points from it
to the farthest part of the cloud, and every start wilts by one of the photo fit's profiles with
the inclination that puts its chord on the cloud's (a bend of total angle θ turns the chord θ/2
below the base's tangent), in both mirror images. All are scored in one vectorised call; the
best of each end and mirror image go through stage 1 together.

Which end is the base. Of the tracks about as good as the best, the one with more points off
the leaf nearer its base than its tip: a stem (or the petiole and the plant) leaves a leaf at
its base. The later stages drop the points far off the leaf and the stem's points along the
line they leave the base by (those right at the base would pull it toward the stem). Where the
cloud shows a stem and that track's base is far from where the stem meets the blade, the best
track about as good with its base there wins.

A leaf curled past vertical. Eq. (1) turns every joint toward straight down, so its chain hangs
at most vertical. A fit that does not converge and has a midvein bone near vertical is fitted
again, from its own chosen start and end, with every joint turning toward a direction 45° past
straight down, back toward the base (the photo fit's curled-under fit, ``pose["pull_deg"]``);
that fit is the answer where it converges and the first did not, or its points lie clearly
closer.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import WiltfitError
from ..residual import POINT_UNIT_CM, PointTarget, nearest_faces, point_triangle_distance
from ._fit import N_TRACKS, checked_params, in_chunks, layout_of, score_starts, solve_stage, standard_errors
from ._objective import OUTCOMES, STAGES, get_solver, make_args
from ._result import FitResult
from ._starts import BENDS_RISING, BENDS_UNIFORM, pick_diverse, profiles
from ._template import N_POSE

__all__ = ["fit_points", "point_distances", "CLOUD_STAGES", "FOLD_UP", "MAX_MEDIAN_LENGTH", "MIN_COVERAGE"]

#: The cloud fit's stages: the photo fit's, without a roll prior (a cloud shows the roll, and
#: a mirror image is a roll of 180°) and with the robust scale (in POINT_UNIT_CM) of each.
#: The scale prior is stronger than a photo's: a template from a scan has the leaf's size, and
#: a cloud's scale is exact, while a leaf fitted larger than it is covers a scan's holes and
#: edges more cheaply than it should.
CLOUD_SCALE = 100.0
CLOUD_STAGES = {
    "profile": (STAGES["profile"].replace(roll=0.0, scale=CLOUD_SCALE), 0.4),
    "joints": (STAGES["joints"].replace(roll=0.0, scale=CLOUD_SCALE), 0.25),
    "refine": (STAGES["refine"].replace(roll=0.0, scale=CLOUD_SCALE), 0.15),
}
#: The solver's tolerance (optimistix's rtol = atol, on column-scaled parameters) and step
#: budgets: stage 1 on every track, then each later stage on the best.
CLOUD_TOL = 1e-3
STAGE1_STEPS = 20
STAGE_STEPS = 20
#: A fit converges when its points' median distance to the mesh is at most this fraction of
#: the leaf's length (and 1 mm at least) ...
MAX_MEDIAN_LENGTH = 0.01
MIN_MEDIAN_CM = 0.1
#: ... and at least this fraction of the leaf's surface has a point near it (a leaf fitted
#: into empty space does not; a scan with a hole does).
MIN_COVERAGE = 0.5
#: A leaf's cloud (with a stem) is within these multiples of the template's length across.
MAX_EXTENT_LENGTHS = 4.0
MIN_EXTENT_LENGTHS = 0.25
#: Points of the scoring stage (fewer than the solver's: it only ranks starts).
SCORE_POINTS = 256
#: Points the solver fits (a larger cloud is thinned evenly).
FIT_POINTS = 1024
#: Inclinations tried about each profile's (deg).
INCLINE_STEPS = (-15.0, 0.0, 15.0)
#: How far below 0 a side vein's ``t`` may go in the later stages (``Layout``'s ``fold_up``): a
#: half-blade folded up along the midrib by up to about 18 degrees per joint, a V-fold, which a
#: cloud shows and eq. (1) (which only turns toward straight down) cannot bend.
FOLD_UP = 0.5
#: A fit that does not converge and has a bone of its midvein within ``HOOK_BONE_DEG`` of
#: straight down may be a leaf curled past vertical: it is fitted again with every joint
#: turning toward a direction ``PULL_DEG`` past straight down, back toward the base (the
#: photo fit's tilt), and that fit is the answer where it converges and the first did not, or
#: its points' median distance is at most ``PULL_BETTER`` of the first's.
HOOK_BONE_DEG = 20.0
PULL_DEG = 45.0
PULL_BETTER = 0.8


def _inliers(xyz: np.ndarray, k: int = 8) -> np.ndarray:
    """Points whose ``k``-th neighbour is near (scattered outliers are not)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xyz).query(xyz, k=k + 1, workers=-1)
    dk = d[:, -1]
    return dk <= 4.0 * np.median(dk) + 1e-12


def centreline(xyz: np.ndarray, n: int = 1500) -> np.ndarray:
    """The cloud's centreline: the path through the minimum spanning tree of (an even subset of
    at most ``n`` of) its points between the two points farthest apart, ``(k, 3)`` in order. For
    one leaf it runs from one end to the other (up a stem, if there is one, and across the
    blade); a hole in the scan is crossed by one edge of the tree."""
    from scipy.sparse.csgraph import minimum_spanning_tree, shortest_path
    from scipy.spatial import cKDTree

    from ..residual import even_subset

    sub = xyz[even_subset(xyz, n)] if len(xyz) > n else xyz
    k = min(12, len(sub) - 1)
    tree = cKDTree(sub)
    d, j = tree.query(sub, k=k + 1)
    from scipy.sparse import coo_matrix

    rows = np.repeat(np.arange(len(sub)), k)
    G = coo_matrix((d[:, 1:].ravel() + 1e-12, (rows, j[:, 1:].ravel())), shape=(len(sub),) * 2).tocsr()
    # a kNN graph may fall apart at a hole: its pieces are joined by their closest pairs
    from scipy.sparse.csgraph import connected_components

    nc, lab = connected_components(G, directed=False)
    if nc > 1:
        extra_r, extra_c, extra_w = [], [], []
        for c in range(1, nc):
            a_idx, b_idx = np.flatnonzero(lab == c), np.flatnonzero(lab != c)
            dd, jj = cKDTree(sub[b_idx]).query(sub[a_idx])
            i = int(np.argmin(dd))
            extra_r.append(a_idx[i]), extra_c.append(b_idx[jj[i]]), extra_w.append(dd[i] + 1e-12)
        G = G + coo_matrix((extra_w, (extra_r, extra_c)), shape=G.shape).tocsr()
    T = minimum_spanning_tree(G)
    T = T + T.T
    # the ends: the two points farthest apart (the tree's own longest path wanders over the
    # blade and may end inside it); the line: the tree's path between them
    sq = np.sum(sub * sub, axis=1)
    a, b = np.unravel_index(int(np.argmax(sq[:, None] + sq[None, :] - 2.0 * sub @ sub.T)), (len(sub),) * 2)
    a, b = int(a), int(b)
    _, pred = shortest_path(T, directed=False, indices=a, return_predecessors=True)
    path = [b]
    while path[-1] != a and pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    return sub[np.array(path[::-1])]


#: A stem or petiole has fewer points near it (within ``STEM_RADIUS`` of the leaf's length)
#: than this fraction of the blade's typical count (the 75th percentile along the centreline).
STEM_WIDTH = 0.35
STEM_RADIUS = 0.1


def _base_candidates(xyz: np.ndarray, base, length_cm: float, junctions=None) -> list[tuple[int, np.ndarray]]:
    """``(end, point)`` pairs where the base may be: a given base (end 0), else, from each end
    of the cloud's centreline (end 0 and 1), the end itself and where the centreline first
    enters the blade (a stem or petiole beyond the blade is thin: few points near it), and
    where each stem the cloud shows meets the blade, far from those (end 2,
    :func:`stem_junctions` unless ``junctions`` gives them: a broad leaf's centreline runs
    from lobe to lobe, and its stem passes under the blade)."""
    from scipy.spatial import cKDTree

    if base is not None:
        return [(0, np.asarray(base, dtype=float))]
    path = centreline(xyz)
    tree = cKDTree(xyz)
    count = np.asarray(tree.query_ball_point(path, STEM_RADIUS * length_cm, return_length=True, workers=-1))
    wide = count >= STEM_WIDTH * np.percentile(count, 75)
    out = []
    for end, order in enumerate((np.arange(len(path)), np.arange(len(path))[::-1])):
        out.append((end, path[order[0]]))
        first = order[np.argmax(wide[order])] if wide.any() else order[0]
        if first != order[0]:
            out.append((end, path[first]))
    # a stem's junction, unless the centreline already has a candidate near it
    for p in stem_junctions(xyz, length_cm) if junctions is None else junctions:
        if min(float(np.linalg.norm(p - q)) for _, q in out) > STEM_NEW * length_cm:
            out.append((2, p))
    return out


#: A stem: points whose neighbourhood (within ``STEM_NEIGHBOURS`` of the leaf's length) is a
#: line, its second principal spread under ``STEM_LINE`` of its first (a blade's is a disc,
#: about 1; its margin's a half disc, about 0.5) ...
STEM_NEIGHBOURS = 0.1
STEM_LINE = 0.35
#: ... and the run goes on through points under this (a thick stem of a small leaf, its
#: neighbourhood hardly longer than it is thick, flickers about ``STEM_LINE``)
STEM_LINE_GROW = 0.45
#: ... in a connected run at least this fraction of the leaf's length across; at most
#: ``STEM_RUNS`` of them (the most points) are taken.
STEM_RUN = 0.1
STEM_RUNS = 2
#: A stem's junction is a base candidate of its own where no centreline candidate is within
#: this fraction of the leaf's length of it.
STEM_NEW = 0.2


def stem_junctions(xyz: np.ndarray, length_cm: float, n: int = 1500) -> list[np.ndarray]:
    """Where each stem (or petiole) the cloud shows meets the blade, (3,) cm: a run of points
    whose neighbourhoods are lines (``STEM_LINE``), followed along its axis from its end among
    the blade's points to the first of them. Empty when the cloud shows no stem."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from ..residual import even_subset

    L = float(length_cm)
    sub = xyz[even_subset(xyz, n)] if len(xyz) > n else xyz
    # each point's neighbourhood among (a denser even subset of) the cloud, its covariance at
    # once: the sums of the neighbours' coordinates and of their products, as one sparse
    # product of the (point, neighbour) pairs with each neighbour's values (in COO form: a
    # conversion to CSR, sorting 660,000 pairs, took three times as long as the product)
    dense = xyz[even_subset(xyz, 4 * n)] if len(xyz) > 4 * n else xyz
    pairs = cKDTree(sub).sparse_distance_matrix(cKDTree(dense), STEM_NEIGHBOURS * L, output_type="ndarray")
    near = coo_matrix((np.ones(len(pairs)), (pairs["i"], pairs["j"])), shape=(len(sub), len(dense)))
    count = np.bincount(pairs["i"], minlength=len(sub))
    per = np.maximum(count, 1)
    sums = near @ np.concatenate([dense, (dense[:, :, None] * dense[:, None, :]).reshape(-1, 9)], axis=1)
    m = sums[:, :3] / per[:, None]
    qq = sums[:, 3:].reshape(-1, 3, 3) / per[:, None, None]
    ev = np.linalg.eigvalsh(qq - m[:, :, None] * m[:, None, :])
    spread = np.maximum(ev[:, 2], 1e-30)
    seed = (count >= 5) & (ev[:, 1] < STEM_LINE**2 * spread)
    line = (count >= 5) & (ev[:, 1] < STEM_LINE_GROW**2 * spread)
    if seed.sum() < 5 or (~line).sum() < 5:
        return []
    thin, blade, seed = sub[line], sub[~line], seed[line]
    ij = cKDTree(thin).query_pairs(0.05 * L, output_type="ndarray")
    nc, lab = connected_components(
        coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(len(thin), len(thin))), directed=False
    )
    bt = cKDTree(blade)
    runs = []
    for c in range(nc):
        p = thin[lab == c]
        if np.count_nonzero(seed[lab == c]) < 5 or float(np.linalg.norm(np.ptp(p, axis=0))) < STEM_RUN * L:
            continue
        c0 = p.mean(axis=0)
        ax = np.linalg.eigh(np.cov((p - c0).T))[1][:, -1]
        s = (p - c0) @ ax
        ends, dirs = (p[int(np.argmax(s))], p[int(np.argmin(s))]), (ax, -ax)
        # the end among the blade's points (the other is the stem's free end)
        k = int(np.argmax([len(bt.query_ball_point(e, STEM_NEIGHBOURS * L)) for e in ends]))
        rel = blade - ends[k]
        along = rel @ dirs[k]
        perp = np.linalg.norm(rel - along[:, None] * dirs[k], axis=1)
        on = (along > -0.02 * L) & (along < 0.2 * L) & (perp < 0.05 * L)
        if on.any():  # the first of the blade's points on the stem's line
            a = along[on]
            junction = blade[on][a <= a.min() + 0.03 * L].mean(axis=0)
        else:
            junction = blade[int(np.argmin(np.linalg.norm(rel, axis=1)))]
        runs.append((len(p), junction))
    runs.sort(key=lambda r: -r[0])
    return [j for _, j in runs[:STEM_RUNS]]


def _starts(xyz, base_list, lay, template, anchor):
    """Starting parameter vectors and keys ``(end, mirror, 0, inclination, profile)``: per
    base, profile, inclination and mirror image, posed so that the start's chord points at the
    far end of the cloud."""
    profs = profiles(lay, template)
    # how far each profile turns the chord below the base's tangent (deg): half a uniform
    # bend's total, about a third of one that grows toward the tip
    turns = [0.5 * b for b in BENDS_UNIFORM] + [b / 3.0 for b in BENDS_RISING]
    Y, keys = [], []
    for end, b in base_list:
        d = xyz - b
        far = d[np.argsort(np.linalg.norm(d, axis=1))[-max(len(d) // 50, 1):]].mean(axis=0)
        az = math.atan2(far[1], far[0])
        chord_down = math.degrees(math.atan2(-far[2], math.hypot(far[0], far[1])))
        off = ((b - anchor) / POINT_UNIT_CM)[None]
        for j, coef in enumerate(profs):
            for ii, dinc in enumerate(INCLINE_STEPS):
                inc = math.radians(-chord_down + turns[j] + dinc)
                for mirror in (0, 1):  # the other mirror image is the leaf rolled over
                    Y.append(lay.pack(az, inc, math.pi * mirror, 0.0, off, coef, np.zeros(lay.n_joints)))
                    keys.append((end, mirror, 0, ii, j))
    return np.array(Y), keys


def fit_points(
    points,
    template,
    *,
    base=None,
    weights=None,
    solver: str = "levenberg-marquardt",
    max_steps: int = STAGE_STEPS,
    n_points: int = FIT_POINTS,
) -> FitResult:
    """Fit per-joint t and the pose of ``template`` to a 3D point cloud of one leaf.

    Parameters
    ----------
    points : (N, 3) float
        The leaf's points, cm, world frame with +Z up (e.g. from
        :func:`wiltfit.points.read_points`). Outliers, holes, a stem and parts of neighbouring
        leaves are tolerated.
    template : LeafModel
        The leaf's flat model (from its scan, or a preset of the right length).
    base : (3,) float, optional
        Where the leaf base is, cm: a hint the fit stays near; estimated when absent.
    weights : (N,) float, optional
        Per-point weights (e.g. a scanner's confidence), >= 0.
    solver, max_steps
        As for :func:`wiltfit.fit.fit_views`.
    n_points : int
        Points the solver uses (a larger cloud is thinned evenly; keep the default to share
        one compiled solver).

    Returns
    -------
    FitResult
        ``vertices``/``joints`` with the leaf base at the origin (the convention);
        ``pose["base_xyz"]`` is where that base is in the cloud's frame. ``quality[0]`` holds
        ``median_cm``, ``rms_cm`` (of the points within ``3 * median`` of the mesh), ``p90_cm``,
        ``inlier_fraction``, ``coverage`` and ``tolerance_cm``; ``iou`` is NaN (no photo).
    """
    from ..images import finite_vector

    from ..points import PointCloud, check_cloud

    if isinstance(points, PointCloud):
        weights = points.weights if weights is None else weights
        points = points.xyz
    xyz = check_cloud(points)
    if len(xyz) < 10:
        raise WiltfitError(f"points has {len(xyz)} points; a leaf needs at least 10")
    if base is not None:
        base = finite_vector(base, "base", 3, "a point (x, y, z) in cm")
    if weights is not None:
        weights = np.asarray(weights, dtype=float)
        if weights.shape != (len(xyz),) or not np.all(np.isfinite(weights)) or np.any(weights < 0):
            raise WiltfitError(f"weights must be one finite number >= 0 per point ({len(xyz)}); got shape {weights.shape}")
    L = float(template.length_cm)
    ext = float(np.linalg.norm(xyz.max(axis=0) - xyz.min(axis=0)))
    if ext > MAX_EXTENT_LENGTHS * L or ext < MIN_EXTENT_LENGTHS * L:
        raise WiltfitError(
            f"the cloud is {ext:.3g} cm across and the template {L:.3g} cm long: is the points' unit right"
            + (", or is it more than one leaf (pick one with wiltfit.points.select_leaf)?" if ext > L else "?")
        )
    core = xyz[_inliers(xyz)]
    stems = stem_junctions(core, L) if base is None else []
    bases = _base_candidates(core, base, L, stems)
    res, track = _fit_once(xyz, core, bases, stems, template, base, weights, solver, max_steps, n_points, 0.0)
    if res.converged or not _reach_past_vertical(res):
        return res
    # a leaf whose tip curls past vertical, back under toward the base, is out of eq. (1)'s
    # reach: fitted again with every joint turning toward a direction PULL_DEG past straight
    # down (the photo fit's curled-under fit), from the same start; the better match is the answer
    other, _ = _fit_once(xyz, core, bases, stems, template, base, weights, solver, max_steps, n_points,
                         math.radians(PULL_DEG), track)
    steps = res.steps + other.steps
    med, med_o = res.quality[0]["median_cm"], other.quality[0]["median_cm"]
    if other.traits is not None and ((other.converged and not res.converged) or med_o <= PULL_BETTER * med):
        res = other
    res.steps = steps
    return res


def _reach_past_vertical(res) -> bool:
    """Whether a fit by eq. (1) that did not converge may be a leaf curled past vertical: some
    bone of its midvein hangs within ``HOOK_BONE_DEG`` of straight down."""
    if res.traits is None:
        return False
    J = np.asarray(res.joints)[np.asarray(res.template.skeleton.vein_joints(0))]
    d = np.diff(J, axis=0)
    n = np.linalg.norm(d, axis=1)
    ok = n > 0
    if not ok.any():
        return False
    down = np.degrees(np.arccos(np.clip(-d[ok, 2] / n[ok], -1.0, 1.0)))
    return bool(down.min() <= HOOK_BONE_DEG)


def _fit_once(xyz, core, bases, stems, template, base, weights, solver, max_steps, n_points, pull: float,
              track=None) -> tuple[FitResult, tuple]:
    """One fit of the cloud, every joint turning toward a direction ``pull`` (rad) past
    straight down (0: eq. (1)), and the track it went on with: ``(start, why undecided)``.
    ``core`` is the cloud without its scattered outliers, ``bases`` where the base may be,
    ``stems`` where the stems it shows meet the blade. Given ``track`` (another fit's), the
    starts are not searched again: that start goes on, with that end."""
    sol = get_solver(solver, max_steps, rtol=CLOUD_TOL, atol=CLOUD_TOL)
    sol1 = get_solver(solver, min(max_steps, STAGE1_STEPS), rtol=CLOUD_TOL, atol=CLOUD_TOL)
    # the pose, the ends and the wilt's start are chosen with eq. (1)'s range (lay0); the later
    # stages may fold the side veins up (lay): a freer leaf chosen among the tracks turned
    # lobed and cordate leaves over or end for end
    lay0 = layout_of(template, 1, offset_dim=3)
    lay = layout_of(template, 1, offset_dim=3, fold_up=FOLD_UP)
    known = [base is not None]
    y_ref = np.zeros(lay.n_params)

    anchor = bases[0][1] if base is not None else core.mean(axis=0)
    # the solver's points (an even subset of the cloud), and fewer to rank the starts
    target = PointTarget.from_points(xyz, anchor=anchor, weights=weights, n_points=n_points)
    coarse = PointTarget.from_points(xyz, anchor=anchor, weights=weights, n_points=SCORE_POINTS)

    def args_for(stage_name, tg=target, layout=lay):
        stage, robust_cm = CLOUD_STAGES[stage_name]
        return make_args(layout.arrays, [tg], stage.replace(pull=pull), y_ref=y_ref, base_known=known,
                         robust_px=[robust_cm / POINT_UNIT_CM])

    a1 = args_for("profile", coarse, lay0)  # stage 1 is coarse too: the later stages refine
    if track is None:
        # stage 0: every start scored in one call; the best of each end and mirror image go on
        Y, keys = _starts(core, bases, lay0, template, anchor)
        losses = score_starts(sol, Y, a1)
        keys = [(k[0], k[1], 0, 0, 0) for k in keys]  # diverse in end and mirror image only
        Y0 = Y[pick_diverse(losses, keys, N_TRACKS)]
        Ys, codes, n, loss, _ = solve_stage(sol1, Y0, a1)
        best, undecided = _pick_end(sol, lay0, template, Ys, loss, args_for("joints", layout=lay0), stems)
        if base is not None:
            undecided = ""  # a given base decides
        track = (Y0[best], undecided)
        y = Ys[best : best + 1]
    else:
        undecided = track[1]
        y, codes, n, loss, _ = solve_stage(sol1, np.asarray(track[0])[None], a1)
    steps = int(n.sum())
    # the later stages without the points far off the leaf (a stem beside the base, outliers),
    # judged again before the last
    a2 = args_for("joints", _trimmed(sol, lay, template, y[0], args_for("joints")))
    y, code, n2, _, _ = solve_stage(sol, y, a2)
    a3 = args_for("refine", _trimmed(sol, lay, template, y[0], args_for("joints")))
    y, code, n3, l3, (r, J) = solve_stage(sol, y, a3)
    steps += int(n2.sum() + n3.sum())
    res = _finish(sol, lay, template, xyz, anchor, y[0], int(code[0]), steps, a3, r[0], J[0])
    if undecided:
        res.converged = False
        res.message = "; ".join(m for m in (res.message, undecided) if m)
    return res, track


#: Tracks whose stage-1 cost is within this factor of the best explain the points about as well:
#: among them the one with the stem at its base wins.
END_COST = 3.0
#: A track the other way round within this factor of the cost leaves the ends undecided, unless
#: the winner has more off-leaf points at its base by this fraction of the points (a stem).
RIVAL_COST = 1.25
STEM_MARGIN = 0.02
#: A track's base is near a stem's junction within this fraction of the length (a junction
#: is found up to about a tenth of the length down the stem).
STEM_FAR = 0.25


def _placed(sol, args, y, anchor, n_vertices: int):
    """The leaf's vertices and joints of ``y`` (a fit of ``args``) in the cloud's frame (cm)."""
    world, off, _, joints = sol.world(jnp.asarray(y), args.tpl, 1, 3, args.w.pull)
    shift = np.asarray(anchor) + np.asarray(off)[0] * POINT_UNIT_CM
    return np.asarray(world)[:n_vertices] + shift, np.asarray(joints) + shift


def _off_leaf(d: np.ndarray) -> np.ndarray:
    """Points far off the fitted leaf: beyond 3 robust standard deviations (and 1 mm)."""
    med = float(np.median(d))
    sigma = 1.4826 * float(np.median(np.abs(d - med)))
    return d > max(med + 3.0 * sigma, 0.1)


def _target_points(tg: PointTarget) -> tuple[np.ndarray, np.ndarray]:
    """A target's points back in the cloud's frame, cm, and their weights."""
    return np.asarray(tg.anchor) + np.asarray(tg.points) * POINT_UNIT_CM, np.asarray(tg.weights)


def _pick_end(sol, lay, template, Ys, loss, args, stems=()) -> tuple[int, str]:
    """The track to go on with, and why the cloud leaves its ends undecided ("" when it does
    not).

    Of the tracks about as good as the best (``END_COST``), the one with the most points off the
    leaf nearer its base than its tip wins (a stem, or the petiole and the plant it joins,
    leaves the blade at its base; nothing leaves the tip; scattered outliers fall on both sides
    alike). Undecided: a track with base and tip the other way round costs about as much
    (``RIVAL_COST``) and has about as many off-leaf points at its base (``STEM_MARGIN``).

    Where the cloud shows a stem (``stems``, the first the one of most points) and the track so
    chosen has its base far from where it meets the blade (``STEM_FAR`` of the length), the
    best of the tracks about as good whose base is near it wins: a leaf fitted badly has many
    points off it, and those may lie nearer its base by chance (a lobed leaf fitted turned
    about its stem)."""
    ok = np.isfinite(loss)
    if not ok.any():
        return 0, ""
    lb = float(np.min(loss[ok]))
    tg = args.targets[0]
    pts, w = _target_points(tg)
    pts = pts[w > 0]
    tip = int(lay.veins[0][-1])
    L = float(template.length_cm)
    info = {}
    for i in range(len(Ys)):
        if not (ok[i] and loss[i] <= END_COST * lb):
            continue
        v, j = _placed(sol, args, Ys[i], np.asarray(tg.anchor), len(template.vertices))
        far = pts[_off_leaf(point_distances(pts, v, lay))]
        nb = np.linalg.norm(far - j[0], axis=1) < np.linalg.norm(far - j[tip], axis=1)
        info[i] = ((int(nb.sum()) - int((~nb).sum()), -float(loss[i])), j[0])
    best = max(info, key=lambda i: info[i][0])
    if len(stems):
        s0 = np.asarray(stems[0])
        near = [i for i in info if np.linalg.norm(info[i][1] - s0) <= STEM_FAR * L]
        if near and np.linalg.norm(info[best][1] - s0) > STEM_FAR * L:
            return min(near, key=lambda i: loss[i]), ""
    (stem_b, neg_b), base_b = info[best]
    margin = max(STEM_MARGIN * len(pts), 5)
    for i, ((stem_i, neg_i), base_i) in info.items():
        swapped = np.linalg.norm(base_i - base_b) > 0.5 * L
        if swapped and -neg_i <= RIVAL_COST * -neg_b and stem_b - stem_i < margin:
            return best, ("ambiguous: the leaf fits the points about as well with base and tip swapped "
                          f"(cost {-neg_i:.3g} vs {-neg_b:.3g}), and no stem shows which end is the base: give it (base=, or --base-xyz)")
    return best, ""


def _trimmed(sol, lay, template, y, args) -> PointTarget:
    """The target with weight 0 for its points far off the leaf fitted so far, and for the stem:
    the points along the line the off-leaf points near the base leave it by (a stem's points
    right at the base are near the leaf, and would pull the base toward the stem)."""
    import equinox as eqx

    tg = args.targets[0]
    pts, w = _target_points(tg)
    v, j = _placed(sol, args, y, np.asarray(tg.anchor), len(template.vertices))
    d = point_distances(pts, v, lay)
    far = _off_leaf(d) & (w > 0)
    drop = far.copy()
    b, tip = j[0], j[int(lay.veins[0][-1])]
    L = float(np.linalg.norm(tip - b))
    near_b = far & (np.linalg.norm(pts - b, axis=1) < 0.5 * L) & (np.linalg.norm(pts - b, axis=1) < np.linalg.norm(pts - tip, axis=1))
    if near_b.sum() >= 10:
        q = pts[near_b] - b
        u = np.linalg.svd(q - q.mean(axis=0), full_matrices=False)[2][0]
        u = u if q.mean(axis=0) @ u >= 0 else -u
        along = (pts - b) @ u
        off = np.linalg.norm((pts - b) - along[:, None] * u, axis=1)
        r = float(np.percentile(off[near_b], 90))
        drop |= (along > 0) & (off <= r)
    w = np.where(drop, 0.0, w)
    if w.sum() <= 0:
        return tg
    return eqx.tree_at(lambda t: t.weights, tg, jnp.asarray(w / w.sum()))


@jax.jit
def _distances_chunk(P, verts, faces, vertex_faces, face_valid):
    cand = nearest_faces(P, verts, vertex_faces, 2)
    tri = verts[faces]
    d = point_triangle_distance(P[:, None, :], tri[cand])
    d = jnp.where(face_valid[cand], d, jnp.inf)
    return jnp.min(d, axis=1)


def point_distances(xyz, vertices, lay, chunk: int = 2048) -> np.ndarray:
    """Distance (cm) of every point to a mesh of the layout's faces (vertices padded to its
    bucket), from the faces around each point's 2 nearest vertices (exact for points near the
    leaf; a point far off it may be given a little more than its distance); in fixed-size
    chunks (one compiled program)."""
    A = lay.arrays
    V = np.asarray(A.vertices).copy()
    V[: len(vertices)] = vertices
    V[len(vertices) :] = vertices[0] + 1e4
    Vj = jnp.asarray(V)
    return in_chunks(lambda P: _distances_chunk(P, Vj, A.faces, A.vertex_faces, A.face_valid), np.asarray(xyz), chunk)


def _finish(sol, lay, template, xyz, anchor, y, code, steps, args, r, J) -> FitResult:
    from ..traits import leaf_traits

    y, finite, messages = checked_params(y)
    world_pad, off, t, world_j = sol.world(jnp.asarray(y), args.tpl, 1, 3, args.w.pull)
    nV, nJ = len(template.vertices), template.n_joints
    world_v, t, world_j = np.asarray(world_pad)[:nV], np.asarray(t)[:nJ], np.asarray(world_j)[:nJ]
    base_xyz = np.asarray(anchor) + np.asarray(off)[0] * POINT_UNIT_CM
    p = y[:N_POSE]
    scale = float(np.exp(p[3]))
    L = scale * float(template.length_cm)
    placed = world_v + base_xyz
    d = point_distances(xyz, placed, lay)
    med = float(np.median(d))
    inl = d <= max(3.0 * med, 1e-9)
    tol = max(MAX_MEDIAN_LENGTH * L, MIN_MEDIAN_CM)
    # the leaf's surface near the points: its samples within the tolerance of a point
    from scipy.spatial import cKDTree

    samp = np.concatenate([placed, placed[np.asarray(template.faces)].mean(axis=1)])
    cover = float(np.mean(cKDTree(xyz).query(samp, k=1, workers=-1)[0] <= 2.0 * tol))
    quality = dict(
        median_cm=med, rms_cm=float(np.sqrt(np.mean(d[inl] ** 2))), p90_cm=float(np.percentile(d, 90)),
        inlier_fraction=float(inl.mean()), coverage=cover, tolerance_cm=tol, n_points=int(len(xyz)),
    )
    t_se, pose_se = standard_errors(lay, y, r, J, nJ, scale)
    se_off = pose_se.pop("base_px", None)
    if se_off is not None:
        pose_se["base_xyz"] = (np.asarray(se_off[0]) * POINT_UNIT_CM).tolist()
    poseinfo = dict(
        azimuth_deg=math.degrees(p[0]), inclination_deg=math.degrees(p[1]),
        roll_deg=math.degrees((p[2] + math.pi) % (2 * math.pi) - math.pi), scale=scale, base_xyz=base_xyz.tolist(),
        pull_deg=math.degrees(float(args.w.pull)),
    )
    traits = None
    if np.all(np.isfinite(world_v)):
        traits = leaf_traits(world_v, template, joints=world_j)
    else:
        messages.append("the fitted shape is not finite")
    if not med <= tol:
        messages.append(
            f"the points are {med:.2g} cm from the fitted leaf (median; tolerance {tol:.2g} cm): the cloud may not be "
            "this leaf, or the unit or template is wrong"
        )
    if not cover >= MIN_COVERAGE:
        messages.append(f"only {100 * cover:.0f}% of the fitted leaf has points near it (at least {100 * MIN_COVERAGE:.0f}% needed)")
    solved = code in (0, 1)
    if not solved:
        messages.append(f"the solver stopped: {OUTCOMES[code]}")
    converged = finite and traits is not None and solved and med <= tol and cover >= MIN_COVERAGE
    n_rows = args.tpl.inside_w.shape[0] + args.targets[0].n_samples
    rms = float(np.sqrt(np.sum(np.asarray(r)[:n_rows] ** 2))) * POINT_UNIT_CM
    return FitResult(
        t=t, t_se=t_se, pose=poseinfo, pose_se=pose_se, residual_px=rms, iou=math.nan, iou_per_view=[],
        quality=[quality], converged=bool(converged), result=OUTCOMES[code], message="; ".join(messages),
        steps=int(steps), vertices=world_v, joints=world_j, template=template, traits=traits,
        params=y, cost=float(np.asarray(r) @ np.asarray(r)),
    )
