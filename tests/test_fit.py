"""Fitting synthetic photos: properties of the fit (t in range, derivatives, bad photos, the
side-vein restart, batches and series), and accuracy on eq. (1) cases.

The property fixtures fit the model that rendered the photo, and some give the true base pixel
(what these tests are about is the fit's machinery, not its accuracy). The accuracy test builds
its template from the rendered flat scan, with automatic base and tip, and never gives the base
pixel; it does give the true scale (px/cm) of photo and scan and the renderer's noise-free mask,
and the leaf is wilted by the fit's own eq. (1). Accuracy on leaves wilted by another law, drawn
by an independent generator, is in ``test_fit_independent.py``.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from wiltfit import WiltfitError, synth
from wiltfit.fit import View, fit_photo
from wiltfit.fit._fit import layout_of, _restart_veins
from wiltfit.fit._objective import STAGES, get_solver, make_args
from wiltfit.residual import ViewTarget

N_CASES = 4  # property fixtures (the accuracy sweeps live in benchmarks/)
# Side views as phenotyping cabinets take them are high-resolution; 400x320 px at >= 20 px/cm,
# where the nearly edge-on silhouettes are 10-20 px thick.
SIDE = dict(image_size=(400, 320))


def side_case(seed, **kw):
    case = synth.make_case(seed, view="side", **SIDE, **kw)
    assert case.px_per_cm >= 20.0
    return case


@pytest.fixture(scope="module")
def side_fits():
    out = []
    for seed in range(N_CASES):
        case = side_case(seed)
        fit = fit_photo(case.mask, template=case.model, px_per_cm=case.px_per_cm, view="side")
        out.append((case, fit))
    return out


def test_fitted_t_stays_in_its_range_and_traits_are_finite(side_fits):
    from wiltfit.fit._fit import SIDE_FOLD_UP

    for case, fit in side_fits:
        mid = case.model.skeleton.vein_joints(0)
        # eq. (1)'s [0, 1] on the midvein; in a side view a side vein may fold up, by less than SIDE_FOLD_UP
        assert np.all((fit.t[mid] >= 0) & (fit.t[mid] <= 1))
        assert np.all((fit.t > -SIDE_FOLD_UP) & (fit.t <= 1))
        d = fit.traits.as_dict()
        assert all(np.isfinite(v) for k, v in d.items() if k != "vein_droop_deg")
        assert fit.mesh.faces.shape == case.model.mesh.faces.shape
        # the mesh is built from the fit's vertices and its template, once
        assert fit.template is case.model and fit.mesh is fit.mesh
        np.testing.assert_array_equal(fit.mesh.vertices, fit.vertices)
        np.testing.assert_array_equal(fit.mesh.visual.uv, case.model.uv)


def test_unknown_standard_errors_are_nan_and_null_in_json(side_fits):
    import json

    _, fit = side_fits[0]
    assert np.isnan(fit.t_se[0])  # the root's t is unused: nothing determines it
    d = fit.as_dict()
    assert d["t_se"][0] is None
    json.dumps(d, allow_nan=False)  # no NaN reaches JSON
    assert np.all(np.isfinite(fit.t_se[1:]) | np.isnan(fit.t_se[1:]))


def test_the_side_vein_restart_keeps_the_pose_and_the_midvein(side_fits):
    case, fit = side_fits[0]
    lay = layout_of(case.model, 1)
    y = _restart_veins(lay, fit.params)
    z0, z1 = lay.z_of(fit.params), lay.z_of(y)
    n_pose = lay.coef_start
    np.testing.assert_array_equal(y[:n_pose], fit.params[:n_pose])  # pose and base pixel
    mid = lay.veins[0]
    np.testing.assert_allclose(z1[mid], z0[mid], atol=1e-12)
    assert len(lay.veins) > 1
    for v in lay.veins[1:]:
        np.testing.assert_allclose(z1[v[1:]], z0[v[0]], atol=1e-12)
    assert not np.allclose(z1, z0)  # the fitted side veins did not wilt uniformly


def test_a_silhouette_that_is_not_the_leaf_is_not_converged_and_has_finite_traits(side_fits):
    case = side_fits[0][0]
    H, W = case.mask.shape
    v, u = np.mgrid[:H, :W]
    blob = (u - W / 2) ** 2 + (v - H / 2) ** 2 <= (0.45 * H) ** 2  # a big disc, not a leaf
    fit = fit_photo(blob, template=case.model, px_per_cm=case.px_per_cm, view="side")
    assert not fit.converged
    assert fit.message
    d = fit.traits.as_dict()
    assert all(np.isfinite(v) for k, v in d.items() if k != "vein_droop_deg")


def test_a_stem_hint_away_from_the_base_is_left_for_a_base_that_fits(side_fits):
    """Where a stem passes behind the blade, it meets the silhouette away from the base. A base
    the user gives is kept; a base from the stem is left when the leaf fitted from it does not
    match the photo and one from another base does."""
    from dataclasses import replace

    from wiltfit.fit import fit_views

    case, free = next((c, f) for c, f in side_fits if f.converged)
    rows, cols = np.nonzero(case.mask)
    i = int(np.argmin(np.abs(cols - np.median(cols))))  # the middle of the silhouette
    view = View.orthographic(case.mask, px_per_cm=case.px_per_cm, view="side", base=(cols[i], rows[i]))
    given = fit_views([view], case.model)
    assert not given.converged  # a leaf does not fit from there
    hinted = fit_views([replace(view, base_from_stem=True)], case.model)
    assert hinted.converged
    length_px = case.px_per_cm * case.model.length_cm
    assert np.hypot(*np.subtract(hinted.pose["base_px"][0], free.pose["base_px"][0])) <= 0.05 * length_px


def test_a_fit_from_another_base_replaces_the_stems_only_where_the_photo_prefers_it():
    """The stem's fit is out of tolerance. The fit from every base replaces it if it has about
    the same droop and converged or matches visibly better; if it has another shape, only if
    it matches clearly better. A thin leaf seen edge-on looks alike from either end: fits from
    the other end came in just under the tolerance or 1.0-1.4 px closer at the 99th percentile,
    and said "converged" 25-28 degrees off (leafgen seeds 1700, 1923, 1934), where the stem's fits
    were within 3.3 degrees; one 3.05 px closer was 23 degrees off (seed 2028). A stem that
    passed behind the blade left a fit 5.5 px farther out than the one from every base, which
    was right (seed 20)."""
    from types import SimpleNamespace

    from wiltfit.fit._fit import OVERRULE_PX, RIVAL_DROOP_DEG, VISIBLE_PX, _free_wins

    def fit(droop, converged, boundary_px=3.0):
        # a 20 px thick silhouette of a 400 px leaf: the search's tolerance 5 px, the verdict's 8
        quality = [dict(boundary_px=boundary_px, thickness_px=20.0, length_px=400.0)]
        return SimpleNamespace(traits=SimpleNamespace(droop_angle_deg=droop), converged=converged, message="",
                               quality=quality)

    stem = fit(10.7, False)
    assert not _free_wins(stem, fit(-10.8, True), 3.13, 3.12)  # the other end, no better
    assert "ambiguous" in stem.message and "-11" in stem.message
    assert not _free_wins(fit(15.6, False), fit(-11.9, True), 5.05, 5.05 - 1.44)  # seed 1923
    assert not _free_wins(fit(10.7, False), fit(-10.7, True), 6.05, 3.00)  # seed 2028: 3.05 px closer
    assert _free_wins(fit(-5.0, False), fit(18.0, True), 29.39, 29.39 - OVERRULE_PX - 0.1)  # seed 20
    assert _free_wins(fit(10.7, False), fit(12.0, False), 3.13 + VISIBLE_PX + 0.1, 3.12)  # the same shape, better
    assert _free_wins(fit(10.7, False), fit(10.7 + 0.9 * RIVAL_DROOP_DEG, True), 3.13, 3.5)  # the same shape
    quiet = fit(10.7, False)
    assert not _free_wins(quiet, fit(10.9, False), 3.13, 3.12) and quiet.message == ""
    # converged by the verdict's tolerance but outside the search's: no converged rival
    loose = fit(10.7, False)
    assert not _free_wins(loose, fit(10.9, True, boundary_px=6.0), 3.13, 3.12)
    assert not _free_wins(loose, fit(-10.8, True, boundary_px=6.0), 3.13, 3.12) and loose.message == ""


def test_a_solver_subclass_is_built_per_step_budget_and_shares_the_compiled_programs():
    from wiltfit.fit._objective import Solver

    class Other(Solver):
        def solve(self, y0, args):  # pragma: no cover - never called here
            raise AssertionError

    a, b = get_solver(Other, 30), get_solver(Other, 60)
    assert isinstance(a, Other) and a.max_steps == 30 and b.max_steps == 60
    assert get_solver(Other, 30) is a
    default = get_solver()
    assert a.residual is default.residual and a.jacobian is default.jacobian and a.loss is default.loss


def test_the_fit_residual_jacobian_equals_finite_differences(side_fits):
    case, fit = side_fits[1]
    sol = get_solver()
    lay = layout_of(case.model, 1)
    view = View.orthographic(case.mask, px_per_cm=case.px_per_cm, base=tuple(case.base_px))
    tg = ViewTarget.from_mask(view.mask, view.camera)
    args = make_args(lay.arrays, [tg], STAGES["joints"], y_ref=np.zeros(lay.n_params), base_known=[True], robust_px=[20.0])
    y = jnp.asarray(fit.params)
    J = np.asarray(sol.jacobian(y, args))
    rng = np.random.default_rng(0)
    h = 1e-6
    used = np.flatnonzero(np.abs(J).sum(axis=0) > 0)  # padded parameters have no effect
    for c in rng.choice(used, 8, replace=False):
        e = jnp.zeros_like(y).at[c].set(h)
        fd = (np.asarray(sol.residual(y + e, args)) - np.asarray(sol.residual(y - e, args))) / (2 * h)
        # rows whose nearest model point switched inside the step are rare; compare the rest
        ok = np.abs(fd - J[:, c]) <= 1e-4 + 1e-3 * np.abs(fd)
        assert ok.mean() >= 0.99, (c, ok.mean())


def test_bad_fit_input_raises_naming_the_parameter(side_fits):
    case = side_fits[0][0]
    with pytest.raises(WiltfitError, match="px_per_cm"):
        fit_photo(case.mask, template=case.model, px_per_cm=-3.0)
    with pytest.raises(WiltfitError, match="view"):
        fit_photo(case.mask, template=case.model, px_per_cm=10.0, view="front")
    with pytest.raises(WiltfitError, match="silhouette|leaf"):
        fit_photo(np.zeros_like(case.mask), template=case.model, px_per_cm=10.0)
    with pytest.raises(WiltfitError, match="base"):
        fit_photo(case.mask, template=case.model, px_per_cm=10.0, base=(1.0, 2.0, 3.0))


def test_a_time_series_follows_the_wilting_with_warm_starts():
    from wiltfit.fit import fit_series

    frames = synth.make_series(7, frames=3, view="side")
    views = [[View.orthographic(c.mask, px_per_cm=c.px_per_cm, view="side", base=tuple(c.base_px))] for c in frames]
    fits = fit_series(views, frames[0].model)
    true_drop = [c.truth["traits"]["tip_drop_cm"] for c in frames]
    fit_drop = [f.traits.tip_drop_cm for f in fits]
    print("tip drop over time, truth:", np.round(true_drop, 2), "fit:", np.round(fit_drop, 2))
    L = frames[0].model.length_cm
    assert np.all(np.abs(np.subtract(fit_drop, true_drop)) <= 0.05 * L)
    assert np.all(np.diff(fit_drop) > 0)  # the leaf droops more and more, and so does the fit


def test_a_batch_fits_each_leaf_as_one_leaf_at_a_time(side_fits):
    from wiltfit.fit import fit_batch

    some = side_fits[:3]
    views = [[View.orthographic(c.mask, px_per_cm=c.px_per_cm, view="side")] for c, _ in some]  # as fit_photo did
    batch = fit_batch(views, some[0][0].model)
    for (case, single), b in zip(some, batch):
        assert b.iou == pytest.approx(single.iou, abs=0.03)
        assert b.traits.tip_drop_cm == pytest.approx(single.traits.tip_drop_cm, abs=0.03 * case.model.length_cm)


def test_prefetch_loads_the_programs_the_fit_then_runs(side_fits):
    """``prefetch`` (what ``wiltfit fit`` runs in a thread while the photo is segmented) stands
    in a silhouette for the photo's: its programs must be the very ones the fit calls, or the
    fit loads its own and the prefetch was for nothing."""
    from wiltfit.fit import prefetch
    from wiltfit.fit._objective import _LOSS

    sol = get_solver("levenberg-marquardt", 60)
    for view, case in (("side", side_fits[0][0]), ("top", synth.make_case(0, view="top", image_size=(320, 320)))):
        prefetch(case.model, view=view)
        kinds = {name: set(p._loaded) for name, p in (("solve", sol._solve), ("loss", _LOSS))}
        fit_photo(case.mask, template=case.model, px_per_cm=case.px_per_cm, view=view, max_steps=60)
        for name, p in (("solve", sol._solve), ("loss", _LOSS)):
            assert set(p._loaded) == kinds[name], f"the {view} fit loaded a {name} program the prefetch did not"


def test_padding_to_the_size_bucket_does_not_change_the_residual(side_fits):
    """One compiled solver serves every template of a bucket: the padded template's residual
    (placeholder joints, vertices, faces, points) equals the unpadded one's."""
    from wiltfit.fit._template import Layout

    case, fit = side_fits[2]
    view = View.orthographic(case.mask, px_per_cm=case.px_per_cm, base=tuple(case.base_px))
    tg = ViewTarget.from_mask(view.mask, view.camera)
    padded, bare = Layout(case.model, 1), Layout(case.model, 1, pad=False)
    assert padded.n_params > bare.n_params
    p, off, coef, delta = padded.split(fit.params)
    y_bare = bare.pack(*p, off, coef[: bare.n_coef], delta[: bare.n_joints])
    sol = get_solver()
    for stage in ("joints", "refine"):
        kw = dict(base_known=[False], robust_px=[50.0])
        a_p = make_args(padded.arrays, [tg], STAGES[stage], y_ref=np.zeros(padded.n_params), **kw)
        a_b = make_args(bare.arrays, [tg], STAGES[stage], y_ref=np.zeros(bare.n_params), **kw)
        c_p = float(np.sum(np.asarray(sol.residual(jnp.asarray(fit.params), a_p)) ** 2))
        c_b = float(np.sum(np.asarray(sol.residual(jnp.asarray(y_bare), a_b)) ** 2))
        assert c_p == pytest.approx(c_b, rel=1e-9, abs=1e-12)


#: Seeds 100-105 of wiltfit.synth, never looked at while the fit was developed (seeds 0-9 were).
HELD_OUT = [100, 101, 102, 103, 104, 105]


@pytest.fixture(scope="module")
def scan_template_fits():
    """eq. (1) cases fitted with a template rebuilt from the rendered flat scan (automatic base
    and tip) and the base pixel estimated; given: the true scales and the noise-free mask."""
    from wiltfit import LeafModel

    out = []
    for seed in HELD_OUT:
        case = synth.make_case(seed, view="side", image_size=(640, 480), scan_px_per_cm=30.0)
        tpl = LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
        out.append((case, fit_photo(case.mask, template=tpl, px_per_cm=case.px_per_cm, view="side")))
    return out


def test_eq1_cases_fitted_with_a_scan_template_and_no_base_get_the_traits(scan_template_fits):
    droop, drop, ok = [], [], []
    for case, fit in scan_template_fits:
        tr = case.truth["traits"]
        droop.append(abs(fit.traits.droop_angle_deg - tr["droop_angle_deg"]))
        drop.append(abs(fit.traits.tip_drop_cm - tr["tip_drop_cm"]) / case.truth["length_cm"])
        ok.append(fit.converged)
    print("droop error (deg):", np.round(droop, 2), "tip drop error / L:", np.round(drop, 3), "converged:", ok)
    # fixed before these seeds were run (from seeds 0-5: errors 0.9-2.9 deg, 1-5 % of L)
    assert np.median(droop) <= 3.0
    assert np.max(droop) <= 8.0
    assert np.median(drop) <= 0.04


#: Seeds 400-405 of wiltfit.synth, first run with this test's thresholds already written.
CONVERGE_SEEDS = [400, 401, 402, 403, 404, 405]


def test_eq1_side_photos_fitted_with_a_rebuilt_template_say_they_converged():
    """An eq. (1) leaf fitted as a user fits a photo (segmented, the template rebuilt from the
    rendered scan, the base estimated) converges where its traits are right: the rebuilt
    template's own venation cannot match a thin edge-on outline to a quarter of its thickness,
    and that must not flag a good fit. No fit off by more than 5 deg says it converged."""
    from wiltfit import LeafModel

    ok, err = [], []
    for seed in CONVERGE_SEEDS:
        case = synth.make_case(seed, view="side", image_size=(960, 720), px_per_cm=40.0, scan_px_per_cm=30.0)
        tpl = LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
        fit = fit_photo(case.photo, template=tpl, px_per_cm=case.px_per_cm, view="side")
        ok.append(fit.converged)
        err.append(fit.traits.droop_angle_deg - case.truth["traits"]["droop_angle_deg"])
    print("droop error (deg):", np.round(err, 2), "converged:", ok)
    assert sum(ok) >= 5
    assert not any(c and abs(e) > 5.0 for c, e in zip(ok, err))


def test_every_step_budget_shares_one_compiled_solve():
    a, b = get_solver("levenberg-marquardt", 30), get_solver("levenberg-marquardt", 60)
    assert a is not b and a.max_steps == 30 and b.max_steps == 60
    assert a._solve is b._solve


@pytest.mark.parametrize("budget", [1, 4, 200])
def test_a_traced_step_budget_stops_where_a_static_max_steps_does(budget):
    import jax
    import lineax as lx
    import optimistix as optx

    from wiltfit.fit._objective import _Budgeted

    def rosenbrock(y, args):
        return jnp.stack([10.0 * (y[1] - y[0] ** 2), 1.0 - y[0]])

    lm = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8, linear_solver=lx.Normal(lx.Cholesky()))
    y0 = jnp.array([-1.2, 1.0])
    plain = optx.least_squares(rosenbrock, lm, y0, max_steps=budget, throw=False)

    @jax.jit
    def budgeted(n):
        s = optx.least_squares(lambda y, ab: rosenbrock(y, ab[0]), _Budgeted(lm, lm.rtol, lm.atol, lm.norm), y0,
                               args=(None, n), max_steps=256, throw=False)
        return s.value, s.result, s.stats["num_steps"]

    value, result, steps = budgeted(jnp.asarray(budget))
    assert int(steps) == int(plain.stats["num_steps"])
    assert result == plain.result
    np.testing.assert_allclose(np.asarray(value), np.asarray(plain.value), rtol=0, atol=1e-12)
    if budget < 10:  # out of steps, as optimistix says it
        assert result == optx.RESULTS.nonlinear_max_steps_reached
    else:
        assert result == optx.RESULTS.successful and np.allclose(np.asarray(value), [1.0, 1.0])


@pytest.mark.parametrize("budget", [1, 3, 8, 100])
def test_the_gram_descent_takes_optimistix_levenberg_marquardts_steps(budget):
    """The fit's LM (JᵀJ formed once per accepted point) against optimistix's own with the same
    normal equations: the same iterates, steps and outcome, on a problem with rejected steps."""
    import lineax as lx
    import optimistix as optx

    from wiltfit.fit._objective import GramLevenbergMarquardt

    def fn(y, args):
        return jnp.stack([10.0 * (y[1] - y[0] ** 2), 1.0 - y[0], 0.3 * jnp.sin(y[2]) + y[0] * y[2], y[2] - 0.1])

    y0 = jnp.array([-1.2, 1.0, 2.0])
    ref = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8, linear_solver=lx.Normal(lx.Cholesky())),
                             y0, max_steps=budget, throw=False)
    got = optx.least_squares(fn, GramLevenbergMarquardt(rtol=1e-8, atol=1e-8), y0, max_steps=budget, throw=False)
    assert int(got.stats["num_steps"]) == int(ref.stats["num_steps"])
    assert got.result == ref.result
    np.testing.assert_allclose(np.asarray(got.value), np.asarray(ref.value), rtol=0, atol=1e-10)
    if budget == 100:  # converged, to a stationary point of the cost
        import jax

        assert got.result == optx.RESULTS.successful
        grad = jax.grad(lambda y: 0.5 * jnp.sum(fn(y, None) ** 2))(got.value)
        assert float(jnp.max(jnp.abs(grad))) < 1e-6


def test_the_mirror_check_finds_a_preset_symmetric_and_a_skewed_leaf_not():
    from wiltfit.fit._template import _mirror_symmetric

    model = synth.make_case(0, view="side", **SIDE).model
    lay = layout_of(model, 1)
    v, r, L = np.asarray(model.vertices), np.asarray(model.skeleton.rest, dtype=float), float(model.length_cm)
    assert _mirror_symmetric(v, r, L) == lay.symmetric
    # the same leaf mirrored is as symmetric; a leaf with one vertex moved, or sheared, is not
    flip = np.array([1.0, -1.0, 1.0])
    assert _mirror_symmetric(v * flip, r * flip, L) == lay.symmetric
    moved = v.copy()
    moved[len(v) // 2, 1] += 0.01 * L
    assert not _mirror_symmetric(moved, r, L)
    shear = v.copy()
    shear[:, 1] += 0.05 * shear[:, 0]
    assert not _mirror_symmetric(shear, r, L)
    # a symmetric set of Y values is not enough: the points must pair up
    pts = np.array([[0.0, 1.0, 0.0], [1.0, -1.0, 0.0]])
    assert not _mirror_symmetric(pts, pts, 1.0)
    assert _mirror_symmetric(np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]), np.zeros((1, 3)), 1.0)
