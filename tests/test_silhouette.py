"""Silhouettes: contours, signed distance, samples, on masks with known geometry."""

import numpy as np
import pytest

from wiltfit import WiltfitError
from wiltfit.silhouette import Silhouette, mask_iou


def disk(shape, centre, r):
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (u - centre[0]) ** 2 + (v - centre[1]) ** 2 <= r * r


def ring_area(c):
    u, v = c[:, 0], -c[:, 1]
    return 0.5 * (np.dot(u, np.roll(v, -1)) - np.dot(v, np.roll(u, -1)))


@pytest.fixture(scope="module")
def circle():
    return Silhouette(disk((120, 160), (70.3, 55.8), 40.0), px_per_cm=10.0)


def test_area_bbox_and_centroid_of_a_disk(circle):
    assert abs(circle.area_px - np.pi * 40.0**2) / (np.pi * 40.0**2) < 0.01
    u0, v0, u1, v1 = circle.bbox
    assert circle.mask[v0:v1, u0:u1].sum() == circle.area_px
    assert not circle.mask[:v0].any() and not circle.mask[:, u1:].any()
    assert np.allclose(circle.centroid, (70.3, 55.8), atol=0.2)
    assert abs(circle.area_cm2 - circle.area_px / 100.0) < 1e-12


def test_outer_contour_is_subpixel_counter_clockwise_and_on_the_circle(circle):
    c = circle.contours[0]
    assert c.ndim == 2 and c.shape[1] == 2 and len(circle.contours) == 1
    assert ring_area(c) > 0  # counter-clockwise on screen
    r = np.linalg.norm(c - (70.3, 55.8), axis=1)
    assert np.all(np.abs(r - 40.0) < 1.0)
    assert np.any(c % 1 != 0)  # not on integer pixel centres only
    # the ring encloses the leaf's pixel area to within its perimeter's half-pixel
    assert abs(abs(ring_area(c)) - circle.area_px) < 0.01 * circle.area_px


def test_holes_come_after_outer_boundaries_and_run_clockwise():
    m = disk((100, 100), (50, 50), 40) & ~disk((100, 100), (50, 50), 15)
    m |= disk((100, 100), (90, 90), 5)
    s = Silhouette(m)
    assert s.n_outer == 2 and len(s.contours) == 3
    areas = [ring_area(c) for c in s.contours]
    assert areas[0] > areas[1] > 0 > areas[2]


def test_signed_distance_is_negative_inside_and_matches_the_circle(circle):
    d = circle.sdf
    assert np.all(d[circle.mask] < 0) and np.all(d[~circle.mask] > 0)
    v, u = np.mgrid[0:120, 0:160]
    exact = np.hypot(u - 70.3, v - 55.8) - 40.0
    assert np.max(np.abs(d - exact)) < 1.0
    assert np.all(np.abs(d[np.abs(exact) < 0.3]) <= 0.5 + 1e-9)


def test_the_silhouette_and_the_residual_share_one_signed_distance(circle):
    from wiltfit.residual import signed_distance as residual_sdf
    from wiltfit.silhouette import signed_distance

    assert residual_sdf is signed_distance
    np.testing.assert_array_equal(circle.sdf, signed_distance(circle.mask))


def test_a_mask_without_an_edge_has_a_finite_signed_distance():
    from wiltfit.silhouette import signed_distance

    full, empty = signed_distance(np.ones((3, 4), bool)), signed_distance(np.zeros((3, 4), bool))
    assert np.all(np.isfinite(full)) and np.all(full < 0) and np.all(empty > 0)


def test_boundary_samples_are_evenly_spaced_on_the_contour(circle):
    pts = circle.boundary_samples(64)
    assert pts.shape == (64, 2)
    gaps = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    assert gaps.max() < 1.1 * gaps.mean() and gaps.min() > 0.9 * gaps.mean()
    r = np.linalg.norm(pts - (70.3, 55.8), axis=1)
    assert np.all(np.abs(r - 40.0) < 1.0)


def test_boundary_samples_over_several_pieces():
    m = disk((80, 200), (40, 40), 20) | disk((80, 200), (150, 40), 10)
    s = Silhouette(m)
    pts = s.boundary_samples(90, all_outer=True)
    assert pts.shape == (90, 2)
    right = (pts[:, 0] > 100).sum()
    assert 25 <= right <= 35  # a third of the length is on the smaller disk


def test_interior_samples_are_inside_uniform_and_reproducible(circle):
    a = circle.interior_samples(2000, np.random.default_rng(5))
    b = circle.interior_samples(2000, 5)
    assert np.array_equal(a, b)
    iu, iv = np.round(a[:, 0]).astype(int), np.round(a[:, 1]).astype(int)
    assert circle.mask[iv, iu].all()
    assert np.allclose(a.mean(axis=0), circle.centroid, atol=1.5)


def test_from_image_segments_then_wraps():
    img = np.full((60, 80, 3), 245, np.uint8)
    m = disk((60, 80), (40, 30), 18)
    img[m] = (60, 130, 50)
    s = Silhouette.from_image(img, px_per_cm=5.0)
    assert mask_iou(s.mask, m) > 0.98 and s.px_per_cm == 5.0
    assert s.iou(m) == mask_iou(s.mask, m)


def test_bad_masks_and_arguments_raise():
    with pytest.raises(WiltfitError, match="ndim"):
        Silhouette(np.zeros((3, 3, 3), bool))
    with pytest.raises(WiltfitError, match="2x2"):
        Silhouette(np.ones((1, 5), bool))
    with pytest.raises(WiltfitError, match="dtype"):
        Silhouette(np.full((4, 4), 0.5))
    with pytest.raises(WiltfitError, match="empty"):
        Silhouette(np.zeros((4, 4), bool))
    with pytest.raises(WiltfitError, match="px_per_cm"):
        Silhouette(np.ones((4, 4), bool), px_per_cm=-1)
    s = Silhouette(np.ones((4, 4), np.uint8))
    with pytest.raises(WiltfitError, match="n must be"):
        s.boundary_samples(0)
    with pytest.raises(WiltfitError, match="area_cm2 needs px_per_cm"):
        s.area_cm2
    with pytest.raises(WiltfitError, match="same shape"):
        mask_iou(np.ones((4, 4), bool), np.ones((4, 5), bool))


def test_edt_equals_scipys_distance_transform():
    from scipy import ndimage

    from wiltfit.silhouette import edt

    rng = np.random.default_rng(7)
    masks = [rng.random((97, 131)) > p for p in (0.02, 0.3, 0.7, 0.98)]
    blob = np.zeros((300, 420), bool)
    blob[40:260, 0:400] = True  # touches the image's edge
    one = np.ones((250, 180), bool)
    one[3, 177] = False  # a single 0 pixel, far from most
    for m in [*masks, blob, one, np.ones((5, 4), bool), np.zeros((6, 6), bool)]:
        want = ndimage.distance_transform_edt(m)
        got = edt(m)
        assert got.dtype == np.float64 and got.shape == m.shape
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("r", [1, 2, 3, 5, 8])
def test_disk_opening_equals_scipys_binary_opening(r):
    from scipy import ndimage

    from wiltfit.silhouette import disk_opening

    rng = np.random.default_rng(r)
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    disk = x * x + y * y <= r * r
    blobs = ndimage.binary_dilation(rng.random((120, 160)) > 0.995, iterations=r + 2)
    thin = np.zeros((40, 60), bool)
    thin[10:12, 5:55] = True  # nothing survives the erosion
    for m in [blobs, blobs | (rng.random(blobs.shape) > 0.9), thin, np.ones((30, 30), bool)]:
        np.testing.assert_array_equal(disk_opening(m, r), ndimage.binary_opening(m, structure=disk))
