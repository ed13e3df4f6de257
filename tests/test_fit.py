"""Fitting synthetic photos: accuracy on random cases, two views, bad photos, derivatives.

The cases come from :func:`wiltfit.synth.make_case`; the solver only ever sees the silhouette,
the photo's scale and the base pixel (what ``wiltfit fit --px-per-cm --base`` gives). Every fit
with one template shares one compiled solver.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from wiltfit import WiltfitError, synth
from wiltfit.fit import View, _args, _compiled, _STAGE2, fit_photo, fit_views
from wiltfit.residual import ViewTarget

N_CASES = 20  # side views (~0.8 s each once compiled)
N_TWO_VIEW = 10
N_NOISY = 10  # fits of noisy masks (~0.7 s each once compiled)
# Side views as phenotyping cabinets take them are high-resolution (the photos in
# shared/photos are 1600x1341 px); the synthetic side views here are 400x320 px at >= 20 px/cm,
# where the nearly edge-on silhouettes are 10-20 px thick (at 200x160 px they are 5-10 px and
# the true leaf itself renders at IoU ~0.98 against its own mask).
SIDE = dict(image_size=(400, 320))


def side_case(seed, **kw):
    case = synth.make_case(seed, view="side", **SIDE, **kw)
    assert case.px_per_cm >= 20.0
    return case


def bone_errors_deg(fit_joints, true_joints, joints_idx, parent, *, mirror_ok):
    """Angles (deg) between fitted and true bones (world frame). A single side view cannot tell
    a leaf from its mirror image in Y (it looks along Y), so there both are allowed."""
    a = true_joints[joints_idx] - true_joints[parent[joints_idx]]
    best = None
    for M in ([np.diag([1.0, 1, 1]), np.diag([1.0, -1, 1])] if mirror_ok else [np.eye(3)]):
        b = (fit_joints[joints_idx] - fit_joints[parent[joints_idx]]) @ M
        c = np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        e = np.degrees(np.arccos(np.clip(c, -1, 1)))
        if best is None or np.median(e) < np.median(best):
            best = e
    return best


@pytest.fixture(scope="module")
def side_fits():
    out = []
    for seed in range(N_CASES):
        case = side_case(seed)
        fit = fit_photo(case.mask, template=case.model, px_per_cm=case.px_per_cm, base=tuple(case.base_px), view="side")
        out.append((case, fit))
    return out


def midvein_bones(model):
    idx = model.skeleton.vein_joints(0)
    return idx[1:]


def test_side_view_recovers_the_midvein_from_a_flat_start(side_fits):
    errs, ious, drops = [], [], []
    for case, fit in side_fits:
        m = case.model
        tj = np.asarray(case.truth["joints_world"])
        e = bone_errors_deg(fit.joints / fit.pose["scale"], tj, midvein_bones(m), np.asarray(m.parent), mirror_ok=True)
        errs.append(np.median(e))
        ious.append(fit.iou)
        drops.append(abs(fit.traits.tip_drop_cm - case.truth["traits"]["tip_drop_cm"]) / m.length_cm)
    print("midvein median bone error per case (deg):", np.round(errs, 2))
    print("IoU per case:", np.round(ious, 3))
    print("tip drop error / length:", np.round(drops, 3))
    # The targets: median <= 2 deg, tip drop within 3 % of the length, IoU >= 0.97.
    # Measured at 400x320 px over the 20 cases: bone error median 0.7 deg, tip drop error
    # median 0.1 % (worst 0.5 %), IoU 0.93-0.99, median 0.977.
    assert np.median(errs) <= 2.0
    assert np.median(drops) <= 0.03
    assert np.median(ious) >= 0.97


def test_fitted_t_stays_in_the_unit_interval_and_traits_are_finite(side_fits):
    for case, fit in side_fits:
        assert np.all((fit.t >= 0) & (fit.t <= 1))
        assert np.all(np.isfinite(fit.t_se))
        d = fit.traits.as_dict()
        assert all(np.isfinite(v) for k, v in d.items() if k != "vein_droop_deg")
        assert fit.mesh.faces.shape == case.model.mesh.faces.shape


def test_segmentation_noise_costs_little_accuracy(side_fits):
    errs, flags = [], []
    for case, _ in side_fits[:N_NOISY]:
        noisy = side_case(int(case.truth["seed"]), noise=1.0)
        fit = fit_photo(noisy.noisy_mask, template=noisy.model, px_per_cm=noisy.px_per_cm, base=tuple(noisy.base_px), view="side")
        tj = np.asarray(noisy.truth["joints_world"])
        e = bone_errors_deg(fit.joints / fit.pose["scale"], tj, midvein_bones(noisy.model), np.asarray(noisy.model.parent), mirror_ok=True)
        errs.append(np.median(e))
        flags.append(fit.converged)
    print("noisy midvein median bone errors (deg):", np.round(errs, 2), "converged:", flags)
    # a fit that went wrong says so: every fit off by more than 5 deg is not converged, and
    # every fit that says it converged is within 5 deg
    assert all((e > 5.0) == (not ok) for e, ok in zip(errs, flags))
    # the target: median <= 4 deg with 1 px of segmentation noise. Measured: 1.6, 1.9,
    # 1.0, 21.3, 1.4, 16.6, 18.1, 1.5, 0.9, 7.2 deg (median 1.8). The four wrong ones are
    # masks whose noise cut off the 1-2 px thin drooping tip: the fit curls the tip into
    # what is left (their IoU 0.49-0.73 says so).
    assert np.median(errs) <= 4.0


def test_the_side_vein_restart_keeps_the_pose_and_the_midvein(side_fits):
    from wiltfit.fit import _restart_veins

    case, fit = side_fits[0]
    lay = _compiled(case.model, 1, "levenberg-marquardt", 60).layout
    y = _restart_veins(lay, fit.params)

    def z_of(v):
        _, _, coef, delta = lay.split(jnp.asarray(v))
        return np.asarray(lay.z(coef, delta))

    z0, z1 = z_of(fit.params), z_of(y)
    n_pose = y.size - lay.n_coef - lay.n_joints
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


def test_the_fit_residual_jacobian_equals_finite_differences(side_fits):
    case, fit = side_fits[1]
    comp = _compiled(case.model, 1, "levenberg-marquardt", 60)
    view = View.orthographic(case.mask, px_per_cm=case.px_per_cm, base=tuple(case.base_px))
    tg = ViewTarget.from_mask(view.mask, view.camera)
    args = _args([tg], _STAGE2, np.zeros(comp.layout.n_params), [20.0], [1.0])
    y = jnp.asarray(fit.params)
    J = np.asarray(comp.jac(y, args))
    rng = np.random.default_rng(0)
    h = 1e-6
    for c in rng.choice(y.shape[0], 8, replace=False):
        e = jnp.zeros_like(y).at[c].set(h)
        fd = (np.asarray(comp.fn(y + e, args)) - np.asarray(comp.fn(y - e, args))) / (2 * h)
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


@pytest.fixture(scope="module")
def two_view_fits(side_fits):
    out = []
    for case, side_fit in side_fits[:N_TWO_VIEW]:
        seed = int(case.truth["seed"])
        top = synth.make_case(seed, view="top", px_per_cm=case.px_per_cm, **SIDE)
        views = [
            View.orthographic(case.mask, px_per_cm=case.px_per_cm, view="side", base=tuple(case.base_px)),
            View.orthographic(top.mask, px_per_cm=top.px_per_cm, view="top", base=tuple(top.base_px)),
        ]
        out.append((case, side_fit, fit_views(views, case.model)))
    return out


def test_side_and_top_views_recover_every_bone_and_resolve_the_side_view_ambiguity(two_view_fits):
    one, two = [], []
    for case, side_fit, both in two_view_fits:
        m = case.model
        tj = np.asarray(case.truth["joints_world"])
        bones = np.arange(1, m.n_joints)
        parent = np.asarray(m.parent)
        # no mirror allowed: which side of the camera the leaf turns to is part of the answer
        one.append(np.median(bone_errors_deg(side_fit.joints / side_fit.pose["scale"], tj, bones, parent, mirror_ok=False)))
        two.append(np.median(bone_errors_deg(both.joints / both.pose["scale"], tj, bones, parent, mirror_ok=False)))
        assert both.iou > 0.8
    print("all-bone median errors, side only:", np.round(one, 2), "side + top:", np.round(two, 2))
    # the target: median <= 2 deg over all joints, secondaries included (measured over
    # the 10 cases: 0.37 deg, every case <= 1.8 deg); a single side view leaves some cases
    # ambiguous (its mirror image, or a leaf turned the other way: 36 deg on seed 0)
    assert np.median(two) <= 2.0
    assert np.max(two) <= 4.0
    assert np.mean(two) < np.mean(one)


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


def test_a_vmapped_batch_fits_like_one_leaf_at_a_time(side_fits):
    from wiltfit.fit import fit_batch

    some = side_fits[:3]
    views = [[View.orthographic(c.mask, px_per_cm=c.px_per_cm, view="side", base=tuple(c.base_px))] for c, _ in some]
    batch = fit_batch(views, some[0][0].model)
    for (case, single), b in zip(some, batch):
        assert b.iou == pytest.approx(single.iou, abs=0.03)
        assert b.traits.tip_drop_cm == pytest.approx(single.traits.tip_drop_cm, abs=0.03 * case.model.length_cm)


@pytest.mark.parametrize("seed", [0, 3])
def test_a_template_made_from_the_scan_fits_the_photo(seed):
    """The template is the leaf's own flat scan (outline, venation and mesh of its own), not
    the model that rendered the photo: the fit cannot reproduce the photo exactly (IoU
    0.8-0.92 from the mask), but the traits come out right."""
    from wiltfit import LeafModel

    case = side_case(seed)
    tpl = LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm, base=tuple(case.scan_base_px), tip=tuple(case.scan_tip_px))
    L = case.model.length_cm
    truth = case.truth["traits"]
    from_mask = fit_photo(case.mask, template=tpl, px_per_cm=case.px_per_cm, base=tuple(case.base_px))
    from_photo = fit_photo(case.photo, template=tpl, px_per_cm=case.px_per_cm, base=tuple(case.base_px))
    print("scan template: tip drop truth", round(truth["tip_drop_cm"], 2), "fit (mask)", round(from_mask.traits.tip_drop_cm, 2),
          "fit (photo, segmented)", round(from_photo.traits.tip_drop_cm, 2), "IoU", round(from_mask.iou, 3), round(from_photo.iou, 3))
    # (IoU 0.92 for seed 0; 0.80, at the convergence threshold, for seed 3)
    assert from_mask.iou >= 0.75
    assert abs(from_mask.traits.tip_drop_cm - truth["tip_drop_cm"]) <= 0.03 * L
    assert abs(from_mask.traits.droop_angle_deg - truth["droop_angle_deg"]) <= 4.0
    # from the segmented photo (measured: seed 0 IoU 0.89, tip drop off by 0.1 cm; seed 3
    # IoU 0.66, not converged, tip drop off by 0.29 cm of 10)
    assert abs(from_photo.traits.tip_drop_cm - truth["tip_drop_cm"]) <= 0.05 * L
