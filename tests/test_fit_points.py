"""wiltfit.fit_points: the photo fit's engine fitted to 3D point clouds.

The clouds come from ``tests/leafgen.py`` (independent of wiltfit: its own outlines, mesh and
wilting law) with noise, a missing band, outliers and a stem; templates are rebuilt from the
leaf's flat scan with automatic base and tip, and the base is estimated. Seeds 0-9 were used
while tuning; the accuracy checks here use 3100-3103 (never looked at while tuning). The larger
held-out sweep is ``benchmarks/bench_points.py --seeds 3000-3029``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import leafgen
import wiltfit
from wiltfit.residual import PointTarget, even_subset, point_residual, point_triangle_distance



def _brute_point_triangle(p, tri):
    """Distance of a point to a triangle by dense sampling of the triangle (test-side)."""
    a, b, c = tri
    s = np.linspace(0, 1, 201)
    u, v = np.meshgrid(s, s)
    keep = u + v <= 1
    q = a + u[keep, None] * (b - a) + v[keep, None] * (c - a)
    return float(np.min(np.linalg.norm(q - p, axis=1)))


def test_point_triangle_distance_is_the_distance_to_the_triangle():
    rng = np.random.default_rng(1)
    for _ in range(40):
        tri = rng.normal(size=(3, 3))
        p = rng.normal(size=3) * 1.5
        got = float(point_triangle_distance(jnp.asarray(p), jnp.asarray(tri)))
        want = _brute_point_triangle(p, tri)
        # the brute force samples the triangle on a grid: it overestimates by at most a cell
        cell = max(np.linalg.norm(tri[1] - tri[0]), np.linalg.norm(tri[2] - tri[0])) / 200
        assert want - 2 * cell <= got <= want + 1e-9


def test_point_triangle_distance_inside_is_the_height():
    tri = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    assert float(point_triangle_distance(jnp.array([0.5, 0.5, 0.3]), jnp.asarray(tri))) == pytest.approx(0.3, abs=1e-6)
    # beyond an edge: to the edge
    assert float(point_triangle_distance(jnp.array([1.0, -0.4, 0.3]), jnp.asarray(tri))) == pytest.approx(0.5, abs=1e-6)


def test_even_subset_spreads_the_points():
    rng = np.random.default_rng(0)
    dense = rng.uniform(0, 1, (9000, 2))  # a dense corner
    sparse = rng.uniform(0, 10, (1000, 2))
    xyz = np.c_[np.r_[dense, sparse], np.zeros(10000)]
    pick = even_subset(xyz, 500)
    assert len(pick) == 500 and len(np.unique(pick)) == 500
    # the corner holds 90 % of the points but only its share of the area in the subset
    assert np.mean(pick < 9000) < 0.2


def test_point_target_pads_with_weightless_copies():
    xyz = np.random.default_rng(0).normal(size=(100, 3))
    tg = PointTarget.from_points(xyz, anchor=np.zeros(3), n_points=256)
    w = np.asarray(tg.weights)
    assert w.shape == (256,) and np.isclose(w.sum(), 1.0) and np.all(w[100:] == 0)
    big = PointTarget.from_points(np.random.default_rng(1).normal(size=(5000, 3)), anchor=np.ones(3), n_points=256)
    assert big.points.shape == (256, 3) and np.isclose(float(big.weights.sum()), 1.0)


def test_point_residual_gradient_equals_finite_differences():
    """The per-point derivative rule gives the residual's true Jacobian in the vertices."""
    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0)), -1).reshape(-1, 2)
    verts = np.c_[g, 0.1 * rng.normal(size=len(g))] * 10
    faces = []
    for j in range(3):
        for i in range(4):
            a = j * 5 + i
            faces += [[a, a + 1, a + 6], [a, a + 6, a + 5]]
    faces = np.array(faces)
    vf = -np.ones((len(verts), 8), dtype=int)
    for fi, f in enumerate(faces):
        for v in f:
            k = np.flatnonzero(vf[v] < 0)[0]
            vf[v, k] = fi
    vf[vf < 0] = 0
    pts = np.c_[rng.uniform(0, 40, 60), rng.uniform(0, 30, 60), rng.normal(0, 2, 60)]
    tg = PointTarget.from_points(pts * 0.025, anchor=np.zeros(3), n_points=64)
    samples_idx = np.arange(len(verts))

    def f(v):
        v = v.reshape(-1, 3)
        return point_residual(
            v, tg, faces=jnp.asarray(faces), vertex_faces=jnp.asarray(vf), face_valid=jnp.ones(len(faces), bool),
            samples=v[samples_idx], sample_weights=jnp.full(len(verts), 1.0 / len(verts)), robust=5.0,
        )

    x = jnp.asarray(verts.ravel())
    J = np.asarray(jax.jacfwd(f)(x))
    Jr = np.asarray(jax.jacrev(f)(x))
    h = 1e-5
    fd = np.stack([(np.asarray(f(x.at[i].add(h))) - np.asarray(f(x.at[i].add(-h)))) / (2 * h) for i in range(x.size)], 1)
    np.testing.assert_allclose(J, Jr, atol=1e-9)
    np.testing.assert_allclose(J, fd, atol=1e-5, rtol=1e-4)


def test_fit_points_refuses_bad_clouds():
    tpl = wiltfit.LeafModel.from_preset("cucumber", length_cm=8.0)
    with pytest.raises(wiltfit.WiltfitError, match="NaN|finite"):
        wiltfit.fit_points(np.full((100, 3), np.nan), tpl)
    with pytest.raises(wiltfit.WiltfitError, match="points"):
        wiltfit.fit_points(np.zeros((0, 3)), tpl)
    with pytest.raises(wiltfit.WiltfitError, match="unit"):  # a cloud in mm read as cm
        wiltfit.fit_points(np.random.default_rng(0).uniform(0, 80, (500, 3)) * np.array([1, 1, 0.01]) + 0.0, tpl)
    with pytest.raises(wiltfit.WiltfitError, match="shape|\\(N, 3\\)"):
        wiltfit.fit_points(np.zeros((100, 2)), tpl)


def _template(case):
    return wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)


@pytest.fixture(scope="module")
def flat_fits():
    """Flat leaves (leafgen, not wilted, turned about +Z, moved), scanned with noise, holes,
    outliers and a stem; the template rebuilt from the leaf's scan."""
    out = []
    for seed in (3200, 3201):
        case = leafgen.make_flat_case(seed, image_size=(320, 240), px_per_cm=10.0)
        pts = leafgen.sample_points(case, 20000) + np.array([12.0, -7.0, 30.0])
        out.append((case, wiltfit.fit_points(pts, _template(case))))
    return out


def test_a_flat_leaf_cloud_comes_back_flat(flat_fits):
    for case, fit in flat_fits:
        L = case.truth["length_cm"]
        assert abs(fit.traits.droop_angle_deg) <= 1.0, fit.traits
        np.testing.assert_allclose(fit.pose["base_xyz"], [12.0, -7.0, 30.0], atol=0.05 * L)


def test_a_flat_leaf_cloud_has_no_tip_drop(flat_fits):
    for case, fit in flat_fits:
        assert abs(fit.traits.tip_drop_cm) <= 0.01 * case.truth["length_cm"]


@pytest.fixture(scope="module")
def held_out():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from bench_points import errors, make_cloud

    rows = []
    for seed in (3100, 3101, 3102, 3103):
        case, tpl, pts, labels = make_cloud(seed)
        fit = wiltfit.fit_points(pts, tpl)
        rows.append(dict(errors(case, tpl, pts, labels, fit), converged=fit.converged, fit=fit, tpl=tpl))
    return rows


def test_independent_clouds_give_finite_traits_near_the_truth(held_out):
    for r in held_out:
        fit = r["fit"]
        assert fit.traits is not None and math.isfinite(fit.traits.droop_angle_deg)
        assert np.all(np.isfinite(fit.vertices))
        # the leaf and its mesh: most of the leaf's points lie near the fitted surface
        assert r["rms_over_noise"] < 10.0
        # t: eq. (1)'s range on the midvein; a side vein may fold up, by less than FOLD_UP
        from wiltfit.fit._points import FOLD_UP

        lay = wiltfit.fit._fit.layout_of(r["tpl"], 1, 3)
        assert np.all(fit.t[lay.veins[0][1:]] >= 0.0) and np.all(fit.t[1:] <= 1.0)
        assert np.all(fit.t[1:] > -FOLD_UP)
    d = np.abs([r["droop_err_deg"] for r in held_out])
    assert np.median(d) <= 10.0, d


@pytest.mark.xfail(reason="the point-cloud targets are not met yet: benchmarks/bench_points.py --seeds 6300-6329 "
                   "(held out) measured droop |error| median 1.17 deg, p90 7.2 deg, max 17.8 deg; tip drop median 2.0 % "
                   "of the length; RMS 1.95x the noise (median), 14.6x (max), on 29 clouds (6323, whose template builds "
                   "since, 4.9 deg)",
                   strict=False)
def test_independent_clouds_meet_the_targets(held_out):
    d = np.abs([r["droop_err_deg"] for r in held_out])
    t = np.abs([r["tip_drop_err"] for r in held_out])
    v = np.abs([e for r in held_out for e in r["vein_err_deg"].values()])
    q = np.array([r["rms_over_noise"] for r in held_out])
    assert np.median(d) <= 0.5 and d.max() <= 2.0
    assert np.median(t) <= 0.01
    assert np.median(v) <= 2.0
    assert q.max() <= 1.5


def test_a_cloud_that_does_not_show_its_base_is_not_fitted_the_wrong_way_round_unflagged():
    """Without a stem, a nearly symmetric leaf fits about as well either way round: the fit
    either gets the droop right or says it did not converge (and why)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from bench_points import make_cloud

    for seed in (3104, 3105):
        case, tpl, _, _ = make_cloud(seed)
        pts = leafgen.sample_points(case, 20000, stem=False)
        fit = wiltfit.fit_points(pts, tpl)
        err = abs(fit.traits.droop_angle_deg - case.truth["droop_angle_deg"])
        assert err <= 5.0 or not fit.converged, (seed, err, fit.message)
        if not fit.converged:
            assert fit.message
        # a given base decides the ends
        hinted = wiltfit.fit_points(pts, tpl, base=np.zeros(3))
        assert "ambiguous" not in hinted.message


def test_t_of_z_is_eq1s_range_without_t_up_and_its_derivative_is_exact():
    from wiltfit.fit._template import dt_dz, t_of_z

    z = np.linspace(-20.0, 8.0, 281)
    np.testing.assert_allclose(np.asarray(t_of_z(jnp.asarray(z), 0.0)), 1 / (1 + np.exp(-z)), rtol=1e-12)
    t = t_of_z(z, 0.5, xp=np)
    assert np.all(np.diff(t) > 0) and t.min() > -0.5 and t.max() < 1.0
    assert t.min() < -0.49  # a side vein may turn up, nearly by t_up
    hi = z >= -2.0  # from t = 0.12 up, t is eq. (1)'s to within 3 %
    s = 1 / (1 + np.exp(-z[hi]))
    assert np.all(np.abs(t[hi] - s) <= 0.03 * s)
    h = 1e-6
    fd = (t_of_z(z + h, 0.5, xp=np) - t_of_z(z - h, 0.5, xp=np)) / (2 * h)
    np.testing.assert_allclose(dt_dz(z, 0.5), fd, rtol=1e-6, atol=1e-10)


def test_a_clouds_starts_scored_together_cost_what_each_costs_alone():
    """The scoring of many starts at once (``lax.map`` in batches, not vmap, for a cloud) gives
    each start the cost of its own residual."""
    from wiltfit.fit._fit import SCORE_CHUNK, layout_of
    from wiltfit.fit._objective import STAGES, get_solver, make_args
    from wiltfit.fit._points import SCORE_POINTS

    tpl = wiltfit.LeafModel.from_preset("cucumber", length_cm=8.0)
    lay = layout_of(tpl, 1, 3)
    rng = np.random.default_rng(4)
    pts = np.c_[rng.uniform(0, 8, 600), rng.uniform(-3, 3, 600), rng.normal(0, 0.1, 600)]
    tg = PointTarget.from_points(pts, anchor=np.zeros(3), n_points=SCORE_POINTS)
    args = make_args(lay.arrays, [tg], STAGES["profile"], y_ref=np.zeros(lay.n_params), base_known=[False], robust_px=[4.0])
    Y = np.array([lay.pack(rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.6), 0.0, rng.uniform(-0.1, 0.1),
                           rng.normal(0, 5, (1, 3)), rng.normal(0, 1, lay.n_coef_used), np.zeros(lay.n_joints))
                  for _ in range(SCORE_CHUNK)])
    sol = get_solver()
    got = np.asarray(sol.loss(jnp.asarray(Y), args))
    for i in (0, 5, SCORE_CHUNK - 1):
        r = np.asarray(sol.residual(jnp.asarray(Y[i]), args))
        assert got[i] == pytest.approx(float(r @ r), rel=1e-9)
    assert len(np.unique(got)) > SCORE_CHUNK // 2  # the starts differ, and so do their costs


def test_only_a_clouds_side_veins_may_fold_up():
    from wiltfit.fit._fit import layout_of
    from wiltfit.fit._points import FOLD_UP

    tpl = wiltfit.LeafModel.from_preset("cucumber", length_cm=8.0)
    photo = np.asarray(layout_of(tpl, 1).arrays.t_up)
    assert np.all(photo == 0.0)  # a photo's fit is eq. (1)'s: t in [0, 1]
    lay = layout_of(tpl, 1, 3, fold_up=FOLD_UP)
    cloud = np.asarray(lay.arrays.t_up)
    mid = lay.veins[0]
    side = np.concatenate([v[1:] for v in lay.veins[1:]])
    assert np.all(cloud[mid] == 0.0) and np.all(cloud[side] == FOLD_UP)



def _disc_with_stem(stem: bool, seed: int = 0, length: float = 10.0, radius: float = 0.1):
    """A flat oval blade ``length`` cm long (10 cm: 10 x 8 cm; points in z = 0, 1 mm noise)
    with, optionally, a stem: a cylinder ``radius`` cm in radius from under the point a fifth of
    the length from the blade's end, 0.6 of the length down and back, as a broad leaf's stem
    passes under its blade."""
    rng = np.random.default_rng(seed)
    n = 12000
    k = length / 10.0
    u = rng.uniform(-1, 1, (3 * n, 2))
    u = u[np.sum(u**2, axis=1) <= 1][:n]
    blade = np.column_stack([k * (5.0 + 5.0 * u[:, 0]), k * 4.0 * u[:, 1], np.zeros(len(u))])
    parts = [blade]
    if stem:
        d = np.array([-math.sin(0.3), 0.0, -math.cos(0.3)])
        t = rng.uniform(0.0, 6.0 * k, 800)
        ph = rng.uniform(0.0, 2 * math.pi, 800)
        e1, e2 = np.array([0.0, 1.0, 0.0]), np.cross(d, [0.0, 1.0, 0.0])
        parts.append(np.array([2.0 * k, 0.0, 0.0]) + t[:, None] * d
                     + radius * (np.cos(ph)[:, None] * e1 + np.sin(ph)[:, None] * e2))
    pts = np.concatenate(parts)
    return pts + rng.normal(0.0, 0.1, pts.shape)


def test_stem_junctions_find_where_a_stem_meets_the_blade_and_nothing_without_one():
    from wiltfit.fit._points import _base_candidates, stem_junctions

    pts = _disc_with_stem(stem=True)
    found = stem_junctions(pts, 10.0)
    assert len(found) >= 1
    assert min(np.linalg.norm(p - [2.0, 0.0, 0.0]) for p in found) < 1.0  # a tenth of the length
    # under the blade's middle, the centreline's ends miss it: the junction is a candidate of its own
    ends = _base_candidates(pts, None, 10.0)
    assert any(e == 2 and np.linalg.norm(p - [2.0, 0.0, 0.0]) < 1.0 for e, p in ends)
    assert stem_junctions(_disc_with_stem(stem=False), 10.0) == []


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_thick_stem_of_a_small_leaf_is_followed_to_the_blade(seed):
    """A 7 cm leaf's stem 0.1 cm in radius, with 1 mm noise: in a neighbourhood a tenth of the
    length across, the stem is hardly longer than it is thick, and its spread ratio flickers about
    ``STEM_LINE`` along it (0.33-0.41 on leafgen cloud 5763, whose junction was put 3.6 cm down
    the stem, where a stretch of it looked like blade; here 1-3.6 cm down). The run goes on
    through points under ``STEM_LINE_GROW`` to where the blade starts."""
    from wiltfit.fit._points import stem_junctions

    found = stem_junctions(_disc_with_stem(stem=True, seed=seed, length=7.0, radius=0.1), 7.0)
    assert len(found) >= 1
    assert min(np.linalg.norm(p - [1.4, 0.0, 0.0]) for p in found) < 0.7  # a tenth of the length


def test_a_cloud_that_shows_its_stem_is_fitted_from_where_the_stem_meets_the_blade():
    """A lobed leaf, nearly flat, fits its points about as well turned about its stem with its
    base on a lobe, and such a fit has many points off it, some nearer its base by chance: the
    stem the cloud shows decides (tuning seed 5309, fitted 7.5 cm from its base before)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from bench_points import make_cloud

    case, tpl, pts, _ = make_cloud(5309)
    fit = wiltfit.fit_points(pts, tpl)
    L = case.truth["length_cm"]
    assert np.linalg.norm(fit.pose["base_xyz"]) <= 0.15 * L, fit.pose  # leafgen's base is the origin
    assert abs(fit.traits.droop_angle_deg - case.truth["droop_angle_deg"]) <= 2.0
