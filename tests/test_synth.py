"""Synthetic cases: renders agree with their own ground truth, same truth across views, noise."""

import json

import numpy as np
import pytest

from wiltfit import WiltfitError
from wiltfit.synth import make_case, make_series, save_case


@pytest.fixture(scope="module")
def model():
    from wiltfit.model import LeafModel

    return LeafModel.from_preset("cucumber", length_cm=10.0)


@pytest.fixture(scope="module")
def side(model):
    return make_case(3, view="side", model=model)


@pytest.fixture(scope="module")
def top(model):
    return make_case(3, view="top", model=model)


@pytest.fixture(scope="module")
def with_marker(model):
    return make_case(3, view="side", model=model, marker=True)


def _dist_to_mask(mask, uv):
    from scipy import ndimage

    d = ndimage.distance_transform_edt(~mask)
    u, v = np.round(np.asarray(uv)).astype(int).T
    return d[v, u]


def test_truth_is_the_same_leaf_in_every_view(side, top):
    assert side.truth["t"] == top.truth["t"]
    assert side.truth["pose"] == top.truth["pose"]
    assert side.truth["traits"] == top.truth["traits"]
    assert side.px_per_cm == top.px_per_cm


def test_other_seeds_give_other_leaves(side, model):
    other = make_case(4, view="side", model=model)
    assert other.truth["t"] != side.truth["t"]
    assert not np.array_equal(other.mask, side.mask) or other.mask.shape != side.mask.shape


def test_same_seed_renders_identically(side, model):
    again = make_case(3, view="side", model=model)
    assert np.array_equal(again.photo, side.photo)
    assert np.array_equal(again.mask, side.mask)


def test_photo_is_rgb_and_leaf_is_green(side, top):
    for c in (side, top):
        assert c.photo.dtype == np.uint8 and c.photo.ndim == 3 and c.photo.shape[2] == 3
        assert c.mask.shape == c.photo.shape[:2] and c.mask.dtype == bool
        px = c.photo.astype(float)
        green_in = (px[..., 1] - px[..., 0])[c.mask].mean()
        green_out = (px[..., 1] - px[..., 0])[~c.mask].mean()
        assert green_in > green_out + 30


def test_rendered_joints_lie_on_the_silhouette(side, top):
    for c in (side, top):
        P = np.asarray(c.truth["joints_world"])
        uv = np.asarray(c.camera.project(P))
        # The base may sit at a pointed or notched edge thinner than a pixel: checked below.
        assert np.all(_dist_to_mask(c.mask, uv[1:]) <= 2.0)
        # The anchor of the camera is the base pixel given with the case.
        assert np.allclose(uv[0], c.base_px)


def test_top_view_area_matches_projected_area_trait(top):
    area_px = top.mask.sum() / top.px_per_cm**2
    assert area_px == pytest.approx(top.truth["traits"]["projected_area_cm2"], rel=0.04)


def test_scan_shows_the_flat_leaf_at_its_scale(top, model):
    area = top.scan_mask.sum() / top.scan_px_per_cm**2
    assert area == pytest.approx(model.flat_area_cm2, rel=0.03)
    for uv in (top.scan_base_px, top.scan_tip_px):
        assert _dist_to_mask(top.scan_mask, uv[None])[0] <= 1.5
    tip_dist = np.linalg.norm(top.scan_tip_px - top.scan_base_px) / top.scan_px_per_cm
    assert tip_dist == pytest.approx(model.length_cm, rel=1e-6)


def test_marker_is_detectable_where_truth_says(with_marker):
    import cv2

    c = with_marker
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = det.detectMarkers(cv2.cvtColor(c.photo, cv2.COLOR_RGB2GRAY))
    assert ids is not None and 0 in ids.ravel()
    found = corners[list(ids.ravel()).index(0)][0]
    assert np.abs(found - np.asarray(c.truth["marker"]["corners_px"])).max() <= 1.0
    side_px = np.linalg.norm(found[1] - found[0])
    assert side_px / c.px_per_cm == pytest.approx(c.truth["marker"]["size_cm"], rel=0.05)
    # The marker is drawn beside the leaf, not over it.
    q = np.asarray(c.truth["marker"]["corners_px"])
    u0, v0 = np.floor(q.min(0)).astype(int)
    u1, v1 = np.ceil(q.max(0)).astype(int)
    assert not c.mask[v0:v1, u0:u1].any()


def test_noise_moves_the_noisy_boundary_by_about_noise_pixels(model, top):
    import cv2

    assert np.array_equal(top.noisy_mask, top.mask)
    noise = 1.5
    noisy = make_case(3, view="top", model=model, noise=noise)
    assert np.array_equal(noisy.mask, top.mask)
    # Mean boundary displacement = area of the symmetric difference / perimeter; a smooth field
    # of standard deviation `noise` moves the boundary by about 0.8 noise on average.
    contours, _ = cv2.findContours(top.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    perimeter = sum(cv2.arcLength(c, True) for c in contours)
    moved = (noisy.noisy_mask ^ noisy.mask).sum() / perimeter
    assert 0.3 * noise < moved < 1.5 * noise


def test_given_truth_is_rendered_instead_of_a_random_one(model, side):
    flat = {"t": [0.0] * len(model.rest), "azimuth_deg": 0.0, "inclination_deg": 0.0}
    c = make_case(3, view="top", model=model, truth=flat, px_per_cm=side.px_per_cm)
    assert c.truth["traits"]["tip_drop_cm"] == pytest.approx(0.0, abs=1e-9)
    assert c.mask.sum() / c.px_per_cm**2 == pytest.approx(model.flat_area_cm2, rel=0.04)


def test_saved_case_round_trips(tmp_path, side):
    import cv2

    save_case(side, tmp_path / "c")
    photo = cv2.cvtColor(cv2.imread(str(tmp_path / "c" / "photo.png")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(photo, side.photo)
    truth = json.loads((tmp_path / "c" / "truth.json").read_text())
    assert truth["t"] == side.truth["t"]
    assert not [p for p in (tmp_path / "c").iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize(
    "kw, word",
    [
        (dict(view="front"), "view"),
        (dict(noise=-1.0), "noise"),
        (dict(image_size=(10, 10)), "image_size"),
        (dict(px_per_cm=200.0), "does not fit"),
        (dict(truth={"t": [0.0], "azimuth_deg": 0.0, "inclination_deg": 0.0}), "t must have shape"),
    ],
)
def test_bad_arguments_raise_naming_the_problem(model, kw, word):
    with pytest.raises(WiltfitError, match=word):
        make_case(0, model=model, **kw)


def test_committed_demo_case_is_what_the_generator_makes(model):
    """data_synthetic/demo matches `wiltfit synth --seed 7 --size 480,360 --view side` (its README
    command)."""
    from pathlib import Path

    import cv2

    d = Path(__file__).resolve().parent.parent / "data_synthetic" / "demo"
    truth = json.loads((d / "truth.json").read_text())
    c = make_case(7, view="side", model=model, image_size=(480, 360))
    assert np.allclose(truth["t"], c.truth["t"], atol=1e-9)
    assert truth["pose"] == pytest.approx(c.truth["pose"])
    assert truth["px_per_cm"] == c.px_per_cm and np.allclose(truth["base_px"], c.base_px)
    mask = cv2.imread(str(d / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    iou = (mask & c.mask).sum() / (mask | c.mask).sum()
    assert iou > 0.99


def test_series_wilts_one_leaf_step_by_step(model):
    frames = make_series(2, frames=3, view="side", model=model)
    assert len(frames) == 3
    assert len({c.px_per_cm for c in frames}) == 1
    assert all(c.truth["pose"] == frames[0].truth["pose"] for c in frames)
    drops = [c.truth["traits"]["tip_drop_cm"] for c in frames]
    assert drops[0] < drops[1] < drops[2]
    t_last = np.asarray(frames[-1].truth["t"])
    assert np.allclose(frames[0].truth["t"], t_last / 3)
