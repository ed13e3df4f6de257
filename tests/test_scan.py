"""Leaf templates from flat scans: outline, base/tip, venation, frames, and LeafModel.from_scan."""

import numpy as np
import pytest
import shapely
from skimage.draw import polygon as draw_polygon

from conftest import PHOTOS
from wiltfit import LeafModel, WiltfitError
from wiltfit.images import load_image
from wiltfit.outline import preset
from wiltfit.scan import find_base_tip, template_from_scan
from wiltfit.segmentation import segment_components
from wiltfit.silhouette import Silhouette, mask_iou

# The LeafArea scans are A4 pages at 823 px across 21.0 cm.
A4_PX_PER_CM = 823 / 21.0
PLIMAN_PX_PER_CM = 40.0  # scale not recorded; any value serves the pixel-space checks

# Hand-labelled base (petiole junction) and tip pixels, read off the photos by eye. Leaves in
# multi-leaf images are picked by the column of their centroid. Two tips curl sideways: the
# dried drip tip of single_02 is a hook, four_d's tip bends; they are labelled at the end of
# the curl, which the template follows (its midvein then runs along the leaf's centreline).
# The ivy-like leaf's base sinus has a flat bottom about 20 px wide; the junction (143, 216) is
# where the petiole's colour shows, which the template looks for. The palmate leaf's base is a
# flat stretch of margin 11 px (5 % of the length) wide with no petiole showing; the template
# takes its middle, 7 px (3.2 %) from the label at its right end, so that base is checked at
# 4 %.
TRUTH = {
    "single_01": dict(base=(367, 1052), tip=(380, 93)),
    "single_02": dict(base=(108, 1062), tip=(725, 154)),
    "four_a": dict(base=(76, 200), tip=(88, 776)),
    "four_b": dict(base=(271, 163), tip=(334, 792)),
    "four_c": dict(base=(496, 212), tip=(522, 787)),
    "four_d": dict(base=(692, 212), tip=(690, 869)),
    "soybean": dict(base=(194, 536), tip=(250, 15)),
    "lobed_ivy": dict(base=(143, 216), tip=(146, 15)),
    "lobed_palmate": dict(base=(410, 239), tip=(395, 19), base_tol=0.04),
    "lobed_cordate": dict(base=(638, 238), tip=(635, 15)),
}
SINGLE = {
    "single_01": ("tree_leaf_scan_single_01.jpg", A4_PX_PER_CM),
    "single_02": ("tree_leaf_scan_single_02.jpg", A4_PX_PER_CM),
    "soybean": ("soybean_leaflet_blue_bg_pliman.jpg", PLIMAN_PX_PER_CM),
    "shadow": ("leaf_with_shadow_pliman.jpg", PLIMAN_PX_PER_CM),
}
MULTI = {
    "four": ("tree_leaves_scan_four.jpg", A4_PX_PER_CM, ["four_a", "four_b", "four_c", "four_d"]),
    "lobed": ("lobed_leaves_white_bg_pliman.jpg", PLIMAN_PX_PER_CM, ["lobed_ivy", "lobed_palmate", "lobed_cordate"]),
}
LOBED = ["lobed_ivy", "lobed_palmate", "lobed_cordate"]


@pytest.fixture(scope="module")
def scans():
    """name -> (image, px_per_cm, kwargs for template_from_scan / from_scan, template)."""
    out = {}
    for name, (fn, s) in SINGLE.items():
        img = load_image(PHOTOS / fn)
        out[name] = (img, s, {}, template_from_scan(img, px_per_cm=s))
    for _, (fn, s, names) in MULTI.items():
        img = load_image(PHOTOS / fn)
        comps = sorted(segment_components(img), key=lambda m: np.nonzero(m)[1].mean())
        for name, m in zip(names, comps):
            out[name] = (img, s, {"mask": m}, template_from_scan(img, px_per_cm=s, mask=m))
    return out


@pytest.fixture(scope="module")
def models(scans):
    out = {}
    for name, (img, s, kw, tpl) in scans.items():
        out[name] = LeafModel.from_scan(img, px_per_cm=s, venation_kw=tpl.venation_kw or None, **kw)
    return out


def mesh_pixels(tpl, model):
    v = tpl.leaf_to_pixel(np.asarray(model.mesh.vertices)[:, :2])
    return v, np.asarray(model.mesh.faces)


def raster(shape, pts, faces):
    m = np.zeros(shape, bool)
    for f in faces:
        rr, cc = draw_polygon(pts[f, 1], pts[f, 0], shape=shape)
        m[rr, cc] = True
    return m


@pytest.mark.parametrize("name", sorted(TRUTH) + ["shadow"])
def test_template_mesh_covers_the_leaf_mask(name, scans, models):
    img, s, kw, tpl = scans[name]
    pts, faces = mesh_pixels(tpl, models[name])
    covered = raster(tpl.mask.shape, pts, faces)
    assert mask_iou(covered, tpl.mask) >= 0.97
    # the petiole cut off at the base is a small part of the leaf
    assert mask_iou(covered, tpl.leaf_mask) >= 0.97


@pytest.mark.parametrize("name", LOBED)
def test_lobed_leaves_keep_their_lobes(name, scans, models):
    img, s, kw, tpl = scans[name]
    pts, faces = mesh_pixels(tpl, models[name])
    # no triangle bridges a sinus: every pixel of every triangle is on the leaf or within
    # 1.5 px of its edge (a triangle across a sinus would reach far into the background)
    sdf = Silhouette(tpl.mask).sdf
    for f in faces:
        one = raster(tpl.mask.shape, pts, f[None])
        if one.any():
            assert sdf[one].max() <= 1.5
    # and the deep notches of the leaf are in the mesh outline too
    mesh_poly = shapely.union_all([shapely.Polygon(pts[f]) for f in faces])
    ring = tpl.leaf_to_pixel(tpl.outline.polygon())
    leaf_poly = shapely.Polygon(np.argwhere(tpl.mask)[:, ::-1]).convex_hull  # hull of the leaf

    def notches(poly):
        gaps = shapely.convex_hull(poly).difference(poly)
        return sum(g.area > 0.01 * poly.area for g in getattr(gaps, "geoms", [gaps]))

    mask_poly = shapely.Polygon(Silhouette(tpl.mask).contours[0])
    assert notches(mesh_poly) == notches(mask_poly) >= 2
    assert shapely.Polygon(ring).area <= leaf_poly.area


@pytest.mark.parametrize("name", sorted(TRUTH))
def test_base_and_tip_are_found_within_three_percent_of_length(name, scans):
    tpl = scans[name][3]
    L = np.linalg.norm(tpl.tip_px - tpl.base_px)
    t = TRUTH[name]
    assert np.linalg.norm(tpl.base_px - t["base"]) <= t.get("base_tol", 0.03) * L
    if "tip" in t:
        assert np.linalg.norm(tpl.tip_px - t["tip"]) <= 0.03 * L


def test_venation_type_follows_the_blade(scans):
    for name in LOBED:
        assert scans[name][3].venation == "actinodromous"
    for name in ("single_01", "single_02", "four_a", "soybean"):
        assert scans[name][3].venation == "pinnate"


def test_leaf_frame_conventions(scans):
    tpl = scans["soybean"][3]  # upright: base at the bottom, tip at the top of the scan
    o = tpl.outline
    assert np.allclose(o.base, 0) and abs(o.tip[1]) < 1e-9 and o.tip[0] > 0
    assert np.allclose(tpl.pixel_to_leaf(tpl.base_px), 0, atol=1e-9)
    assert np.allclose(tpl.pixel_to_leaf(tpl.tip_px), [[o.length, 0]], atol=1e-9)
    uv = np.array([[10.0, 20.0], [300.5, 111.25]])
    assert np.allclose(tpl.leaf_to_pixel(tpl.pixel_to_leaf(uv)), uv)
    # the leaf's left (+Y) is on the left of the scan when the tip points up (image up = +Y)
    left_px = tpl.leaf_to_pixel(o.left[1:-1])
    assert np.mean(left_px[:, 0] < tpl.base_px[0]) > 0.9
    assert np.all(o.left[1:-1, 1] >= -1e-6) and np.all(o.right[1:-1, 1] <= 1e-6)
    # lengths scale with px_per_cm
    assert abs(o.length - np.linalg.norm(tpl.tip_px - tpl.base_px) / tpl.px_per_cm) < 1e-9


def test_texture_uvs_map_vertices_onto_the_leaf_in_the_scan(scans, models):
    img, s, kw, tpl = scans["single_01"]
    m = models["single_01"]
    uv = np.asarray(m.uv)
    H, W = img.shape[:2]
    # UVs address texel centres: pixel (u, v) -> ((u + 1/2) / W, 1 - (v + 1/2) / H)
    px = np.column_stack([uv[:, 0] * W - 0.5, (1 - uv[:, 1]) * H - 0.5])
    iu = np.clip(np.round(px[:, 0]).astype(int), 0, W - 1)
    iv = np.clip(np.round(px[:, 1]).astype(int), 0, H - 1)
    # every vertex lands on the leaf or on its margin (boundary vertices sit on pixel edges)
    assert Silhouette(tpl.leaf_mask).sdf[iv, iu].max() <= 1.0
    # and the base vertex on the base pixel
    assert np.linalg.norm(px[0] - tpl.base_px) < 1e-6 * W


def render_flat_leaf(outline, px_per_cm, angle_deg, offset, shape, rng):
    """A preset outline drawn into a scan at a known pose; returns image and true base/tip px."""
    a = np.radians(angle_deg)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    def to_px(xy):
        view = xy @ rot.T * px_per_cm
        return np.column_stack([view[:, 0] + offset[0], -view[:, 1] + offset[1]])

    ring = to_px(outline.polygon())
    m = np.zeros(shape, bool)
    rr, cc = draw_polygon(ring[:, 1], ring[:, 0], shape=shape)
    m[rr, cc] = True
    img = np.where(m[..., None], np.array([60, 135, 50]), np.array([242, 242, 236])).astype(float)
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), to_px(outline.base[None])[0], to_px(outline.tip[None])[0], m


@pytest.mark.parametrize("name,angle", [("cucumber", 70.0), ("watermelon", -20.0)])
def test_synthetic_scan_recovers_the_outline(name, angle, rng):
    truth = preset(name, length_cm=10.0)
    img, base, tip, m = render_flat_leaf(truth, 20.0, angle, (200, 220), (440, 420), rng)
    tpl = template_from_scan(img, px_per_cm=20.0)
    assert np.linalg.norm(tpl.base_px - base) <= 0.03 * 200
    assert np.linalg.norm(tpl.tip_px - tip) <= 0.03 * 200
    assert abs(tpl.outline.length / 10.0 - 1) < 0.03
    assert abs(tpl.outline.area / truth.area - 1) < 0.03
    assert tpl.venation == "actinodromous"
    # given base and tip are used (snapped onto the boundary)
    tpl2 = template_from_scan(img, px_per_cm=20.0, base=base, tip=tip, venation="pinnate")
    assert np.linalg.norm(tpl2.base_px - base) < 2 and np.linalg.norm(tpl2.tip_px - tip) < 2
    assert tpl2.venation == "pinnate"


def test_bad_scan_arguments_raise(rng):
    img, base, tip, m = render_flat_leaf(preset("cucumber", length_cm=5.0), 10.0, 0.0, (60, 80), (160, 160), rng)
    with pytest.raises(WiltfitError, match="px_per_cm"):
        template_from_scan(img, px_per_cm=0)
    with pytest.raises(WiltfitError, match="px_per_cm"):
        template_from_scan(img, px_per_cm="ten")
    with pytest.raises(WiltfitError, match="base.*shape"):
        template_from_scan(img, px_per_cm=10, base=(1, 2, 3))
    with pytest.raises(WiltfitError, match="tip.*outside"):
        template_from_scan(img, px_per_cm=10, tip=(500, 10))
    with pytest.raises(WiltfitError, match="venation"):
        template_from_scan(img, px_per_cm=10, venation="parallel")
    with pytest.raises(WiltfitError, match="n_points"):
        template_from_scan(img, px_per_cm=10, n_points=2)
    with pytest.raises(WiltfitError, match="same point"):
        template_from_scan(img, px_per_cm=10, base=base, tip=base)
    with pytest.raises(WiltfitError, match="mask.*shape"):
        template_from_scan(img, px_per_cm=10, mask=np.ones((5, 5), bool))
    with pytest.raises(WiltfitError, match="no leaf"):
        template_from_scan(np.full((50, 50, 3), 240, np.uint8), px_per_cm=10)


# ----------------------------------------------------------------- turned and scaled scans


def turn(img, angle_deg, scale=1.0):
    """The scan turned by ``angle_deg`` (counter-clockwise on screen) and scaled, on a canvas
    enlarged so that nothing is cut, the new corners filled with the backdrop's colour (the
    median of the border); returns it and the 2x3 map from old to new pixels."""
    import cv2

    h, w = img.shape[:2]
    k = max(2, round(0.02 * min(h, w)))
    ring = np.concatenate([img[:k].reshape(-1, 3), img[-k:].reshape(-1, 3), img[:, :k].reshape(-1, 3), img[:, -k:].reshape(-1, 3)])
    M = cv2.getRotationMatrix2D((w / 2, h / 2), angle_deg, scale)
    c, s = abs(M[0, 0]), abs(M[0, 1])
    nw, nh = int(np.ceil(h * s + w * c)), int(np.ceil(h * c + w * s))
    M[0, 2] += nw / 2 - w / 2
    M[1, 2] += nh / 2 - h / 2
    bg = tuple(float(x) for x in np.median(ring, axis=0))
    out = cv2.warpAffine(img, M, (nw, nh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=bg)
    return out, M


def crop_of(img, mask):
    """The box round one leaf of a multi-leaf scan (with a margin of 6 % of its size)."""
    v, u = np.nonzero(mask)
    pad = max(10, int(0.06 * max(np.ptp(u), np.ptp(v))))
    u0, v0 = max(0, u.min() - pad), max(0, v.min() - pad)
    return img[v0 : v.max() + pad + 1, u0 : u.max() + pad + 1].copy(), np.array([u0, v0])


@pytest.fixture(scope="module")
def leaves(scans):
    """name -> (single-leaf image, px_per_cm, true base, true tip or None) for every real leaf,
    multi-leaf scans cropped to one leaf; truth in the crop's pixels (the unturned template's
    base and tip where there is no label)."""
    out = {}
    for name, (img, s, kw, tpl) in scans.items():
        offset = np.zeros(2)
        if "mask" in kw:
            img, offset = crop_of(img, kw["mask"])
        t = TRUTH.get(name, dict(base=tpl.base_px, tip=tpl.tip_px))
        out[name] = (img, s, np.asarray(t["base"], float) - offset,
                     None if "tip" not in t else np.asarray(t["tip"], float) - offset, t.get("base_tol", 0.03))
    return out


# the A4 scans (and the soybean) at half size keep the file fast; the small ones at full size
TURNED = [(n, a, 0.5) for n in ("single_01", "single_02", "four_a", "four_b", "four_c", "four_d", "soybean")
          for a in (37, 143, 270)]
TURNED += [(n, a, 1.0) for n in ("shadow", "lobed_ivy", "lobed_palmate", "lobed_cordate") for a in (37, 143, 270)]
TURNED += [("single_02", 200, 0.5), ("four_d", 90, 0.5), ("lobed_palmate", 200, 1.5), ("shadow", 0, 1.5)]


@pytest.mark.parametrize("name,angle,scale", TURNED)
def test_a_turned_or_scaled_real_scan_makes_a_model_with_the_same_base_and_tip(name, angle, scale, leaves):
    img, s, base, tip, base_tol = leaves[name]
    turned, M = turn(img, angle, scale)
    model = LeafModel.from_scan(turned, px_per_cm=s * scale)  # automatic base and tip
    # the base and tip vertices (leaf frame (0, 0) and (L, 0)) in the turned scan, by their UVs
    H, W = turned.shape[:2]
    uv = np.asarray(model.uv)
    px = np.column_stack([uv[:, 0] * W - 0.5, (1 - uv[:, 1]) * H - 0.5])
    xy = np.asarray(model.mesh.vertices)[:, :2]
    ends = [px[int(np.argmin(np.linalg.norm(xy - p, axis=1)))] for p in ([0.0, 0.0], [model.length_cm, 0.0])]
    assert abs(np.linalg.norm(ends[1] - ends[0]) / (s * scale) - model.length_cm) < 1e-6 * model.length_cm
    back = [np.linalg.solve(M[:, :2], p - M[:, 2]) for p in ends]  # into the unturned scan
    L = np.linalg.norm(back[1] - back[0])
    # the same physical ends as the labels (or as the unturned template): measured within
    # 3.2 % of the length (the shadowed leaf, with its rounded glossy tip half missing from the
    # mask: 5.4 %)
    tol = 0.06 if name == "shadow" else base_tol + 0.01
    assert np.linalg.norm(back[0] - base) <= tol * L
    if tip is not None:
        assert np.linalg.norm(back[1] - tip) <= (0.06 if name == "shadow" else 0.04) * L


def test_a_leaf_with_a_hooked_tip_gets_a_midvein_along_its_centreline(scans, models):
    """single_02's dried drip tip curls into a hook: the straight base→tip chord leaves the
    blade, so the midvein (outline and skeleton) follows the blade's centreline instead."""
    from wiltfit.venation import check_inside

    tpl, model = scans["single_02"][3], models["single_02"]
    o = tpl.outline
    assert np.allclose(o.base, 0) and abs(o.tip[1]) < 1e-9  # the chord is still +X
    assert not o.shapely().covers(shapely.LineString([o.base, o.tip]))
    assert np.abs(o.midvein[:, 1]).max() > 0.01 * o.length  # curved
    check_inside(model.skeleton, o)  # every bone on the blade
    mid = model.rest[model.skeleton.vein_joints(0), :2]
    assert np.allclose(mid[-1], o.tip) and len(mid) == 21
    assert max(shapely.LineString(o.midvein).distance(shapely.points(mid))) < 0.02 * o.length


def _veined_ellipse(toward_right: bool) -> np.ndarray:
    """A plain symmetric green ellipse on white with a midvein and secondaries drawn opening
    toward the right (or the left) end: only the veins tell its ends apart."""
    import cv2

    img = np.full((300, 520, 3), 245, np.uint8)
    cv2.ellipse(img, (260, 150), (220, 80), 0.0, 0, 360, (40, 140, 40), -1)
    cv2.line(img, (45, 150), (475, 150), (20, 90, 20), 3)
    sgn = 1 if toward_right else -1
    for x in range(110, 420, 28):
        for side in (-1, 1):
            cv2.line(img, (x, 150), (x + sgn * 45, 150 + side * 60), (20, 90, 20), 2)
    return img


@pytest.mark.parametrize("toward_right", [True, False])
def test_the_secondary_veins_tell_the_tip_of_a_symmetric_leaf(toward_right):
    from wiltfit.segmentation import segment_leaf

    img = _veined_ellipse(toward_right)
    base, tip, info = find_base_tip(segment_leaf(img), img)
    assert info["rule"] == "veins"
    assert (tip[0] > base[0]) == toward_right
    assert abs(info["vein_slant"]) >= 0.1


@pytest.mark.parametrize("veins_toward_stalk", [True, False])
def test_a_stalk_the_veins_open_toward_is_the_tip(veins_toward_stalk):
    """A symmetric veined ellipse with one thin parallel-sided stalk at its right end: the stalk
    is the petiole (the base) unless the secondary veins open toward it, when it is a tip drawn
    out like a stalk and the base is the other end."""
    import cv2

    from wiltfit.segmentation import segment_leaf

    img = _veined_ellipse(toward_right=veins_toward_stalk)
    blade = np.zeros(img.shape[:2], np.uint8)
    cv2.ellipse(blade, (260, 150), (220, 80), 0.0, 0, 360, 1, -1)
    img[blade == 0] = 245  # the veins end at the margin
    cv2.rectangle(img, (476, 146), (515, 154), (40, 140, 40), -1)  # the stalk: 40 x 9 px
    base, tip, info = find_base_tip(segment_leaf(img), img)
    if veins_toward_stalk:
        assert info["rule"] == "veins" and info["overruled"] == "petiole"
        assert base[0] < 60 and tip[0] > 470
    else:
        assert info["rule"] == "petiole" and "overruled" not in info
        assert base[0] > 470 and tip[0] < 60
    # on the axis, within 5 % of the length (a rounded end's farthest point wanders)
    assert abs(base[1] - 150) < 24 and abs(tip[1] - 150) < 24


@pytest.mark.parametrize("seed", [1200, 1233])
def test_base_and_tip_of_independent_scans_that_once_went_wrong(seed):
    """Two of leafgen's scans whose templates were wrong, found by the side-view fits they
    spoiled (11.5 and 12.4 degrees off, both reporting converged):
    - 1200, a notched lanceolate leaf: its mirror axis was found askew and left the blade on
      one side, and the tip was put there, half the length from the truth;
    - 1233, a cordate leaf whose sinus (2.5 % of the length deep) is too shallow to tell the base
      by itself: the veins told the end, and the base was put on a lobe beside the sinus.
    """
    import leafgen

    from wiltfit.segmentation import segment_leaf

    case = leafgen.make_case(seed, view="side", image_size=(960, 720), px_per_cm=40.0)
    base, tip, _ = find_base_tip(segment_leaf(case.scan), case.scan)
    length = np.linalg.norm(case.scan_base_px - case.scan_tip_px)
    assert np.linalg.norm(base - case.scan_base_px) <= 0.05 * length
    assert np.linalg.norm(tip - case.scan_tip_px) <= 0.05 * length


@pytest.mark.parametrize("seed,mirrored", [(2723, True), (2847, True), (5862, False)])
def test_a_lobed_leaf_wider_than_long_has_its_ends_on_its_mirror_axis(seed, mirrored):
    """leafgen's lobed leaves 2723 and 2847 are wider than long: their long axis runs from one
    side lobe to the other, and their base, on a convex edge, is no sinus. Their ends were put on
    the side lobes (template base 0.7 and 0.5 of the length from the truth) and are now looked for
    on the mirror axis. Cordate leaf 5862, nearly round, is as symmetric across its long axis
    (mirror IoU 0.88) as across its width: its ends stay on the long axis, where they were right.
    """
    import leafgen

    from wiltfit.segmentation import segment_leaf

    case = leafgen.make_case(seed, view="side", image_size=(320, 240), px_per_cm=10.0)
    base, tip, info = find_base_tip(segment_leaf(case.scan), case.scan)
    assert info.get("mirror_axis", False) == mirrored
    length = np.linalg.norm(case.scan_base_px - case.scan_tip_px)
    assert np.linalg.norm(base - case.scan_base_px) <= 0.05 * length
    assert np.linalg.norm(tip - case.scan_tip_px) <= 0.05 * length


@pytest.mark.parametrize("seed", [6000, 6228])
def test_a_centreline_that_grazes_the_margin_at_an_end_is_kept_on_the_blade(seed):
    """leafgen scans 6000 (scan01) and 6228 (lanceolate): the blade's centreline, found on a
    coarse grid, left the outline's polygon by half a pixel next to the base or the tip, and no
    template could be built ("outline midvein leaves the leaf blade"). Its points are now pulled
    onto the blade and a segment that still leaves it goes round by the margin's corners."""
    import leafgen
    import shapely

    import wiltfit

    case = leafgen.make_case(seed, view="side", image_size=(320, 240), px_per_cm=10.0)
    tpl = template_from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    length = np.linalg.norm(case.scan_base_px - case.scan_tip_px)
    assert np.linalg.norm(np.asarray(tpl.base_px) - case.scan_base_px) <= 0.05 * length
    assert np.linalg.norm(np.asarray(tpl.tip_px) - case.scan_tip_px) <= 0.05 * length
    o = tpl.outline
    scale = float(np.ptp(o.polygon(), axis=0).max())
    assert shapely.Polygon(o.polygon()).buffer(1e-6 * scale).covers(shapely.LineString(o.midvein))
    model = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    assert len(model.vertices) > 100


def test_a_base_deep_in_a_sinus_that_sees_only_its_corner_gets_the_far_tip():
    """leafgen seed 2506's cordate scan: its base, on a petiole stub in the sinus, saw no
    straight line into the blade but to a boundary point 5 px away, which was taken as the tip.
    The template's midvein was 0.17 cm long, its mesh 1.15 million vertices (spaced by a twelfth
    of that length), and the fit ran out of memory. The tip is now the far end of the blade, and
    the template a few hundred vertices."""
    import leafgen

    import wiltfit

    case = leafgen.make_case(2506, view="side", image_size=(320, 240), px_per_cm=10.0)
    t = template_from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    length = np.linalg.norm(case.scan_base_px - case.scan_tip_px)
    assert np.linalg.norm(t.base_px - case.scan_base_px) <= 0.15 * length
    assert np.linalg.norm(t.tip_px - case.scan_tip_px) <= 0.15 * length
    model = wiltfit.LeafModel.from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    assert 100 < len(model.vertices) < 5000


def test_base_and_tip_given_next_to_each_other_are_refused():
    img, base, tip = _pointed_leaf()
    with pytest.raises(WiltfitError, match="base and tip are .* px apart on a leaf .* across"):
        template_from_scan(img, px_per_cm=40.0, base=tuple(base), tip=tuple(base + [0.0, 12.0]))


def _pointed_leaf(petiole: bool = False, spike: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A green leaf on white with tapering ends (concave sides: a cuneate base narrowing to a
    point, as on an obovate leaf), and secondaries
    opening toward the right end, the tip; optionally a petiole (parallel sides, green like the
    blade, so only its shape tells it) at the base, and an acuminate spike ``spike`` times the
    length long at the tip. Returns the image, the base (the blade's left point, where a petiole
    joins it) and the tip (the spike's end), px."""
    import cv2

    L, W, x0, yc = 440.0, 160.0, 120.0, 170.0
    x = np.linspace(0.0, L, 200)
    half = 0.5 * W * (1.0 - (2.0 * x / L - 1.0) ** 2) ** 1.5
    ring = np.concatenate([np.column_stack([x0 + x, yc - half]), np.column_stack([x0 + x, yc + half])[::-1]])
    img = np.full((340, 760, 3), 245, np.uint8)
    cv2.fillPoly(img, [np.round(ring * 4).astype(np.int32)], (40, 140, 40), lineType=cv2.LINE_AA, shift=2)
    tip = np.array([x0 + L, yc])
    if spike:
        # the spike: a thin taper beyond the blade's point, 5 px wide where it leaves it
        s = spike * L
        tri = np.array([[x0 + L - 12.0, yc - 2.5], [x0 + L + s, yc], [x0 + L - 12.0, yc + 2.5]])
        cv2.fillPoly(img, [np.round(tri * 4).astype(np.int32)], (40, 140, 40), lineType=cv2.LINE_AA, shift=2)
        tip = np.array([x0 + L + s, yc])
    if petiole:
        cv2.line(img, (int(x0) + 4, int(yc)), (int(x0) - 70, int(yc)), (40, 140, 40), 7)
    cv2.line(img, (int(x0) + 5, int(yc)), (int(x0 + L) - 5, int(yc)), (20, 90, 20), 3)
    for xv in range(int(x0) + 80, int(x0 + L) - 100, 30):
        for side in (-1, 1):
            cv2.line(img, (xv, int(yc)), (xv + 40, int(yc) + side * 50), (20, 90, 20), 2)
    return img, np.array([x0, yc]), tip


@pytest.mark.parametrize("petiole,spike", [(False, 0.0), (True, 0.0), (False, 0.08), (True, 0.08)])
def test_a_tapering_base_stays_whole_a_petiole_is_cut_and_a_thin_tip_is_followed_to_its_apex(petiole, spike):
    """A cuneate base tapers to a point: it is blade, not a petiole, and the base is its point.
    A petiole (parallel sides) is cut off where it meets the blade. An acuminate tip runs on as a
    thin spike past where the leaf's axis meets its side: the tip is the spike's end."""
    from wiltfit.segmentation import segment_leaf

    img, base0, tip0 = _pointed_leaf(petiole, spike)
    base, tip, info = find_base_tip(segment_leaf(img, remove_stem=False), img)
    L = float(np.linalg.norm(tip0 - base0))
    # a petiole joins the narrowing wedge where the wedge is hardly wider than the petiole: the
    # mask shows the junction only that far (3.3 % of the length from the wedge's point here)
    assert np.linalg.norm(base - base0) <= (0.04 if petiole else 0.015) * L, (info["rule"], base, base0)
    assert np.linalg.norm(tip - tip0) <= 0.015 * L, (info["rule"], tip, tip0)
    assert bool(info["petiole"].any()) == petiole


def test_a_slanted_petiole_is_cut_too():
    """A petiole at a slant can cross the 1-px steps of distance from the blade unevenly (6, 12,
    6, 11, 5, ... px per step): read step by step, its sides did not look parallel, and it was
    kept as blade, with the base at its cut end (leafgen seed 1907's scan: 9.5 % of the length
    off). The widths are now means over three steps."""
    import leafgen

    case = leafgen.make_case(1907, view="side", image_size=(320, 240), px_per_cm=10.0)
    tpl = template_from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    L = float(np.linalg.norm(case.scan_tip_px - case.scan_base_px))
    assert np.linalg.norm(tpl.base_px - case.scan_base_px) <= 0.02 * L
    assert np.linalg.norm(tpl.tip_px - case.scan_tip_px) <= 0.02 * L


@pytest.mark.parametrize("seed", [0, 4])
def test_a_broad_leaf_with_a_shallow_sinus_gets_its_base_in_the_sinus(seed):
    """wiltfit.synth's cucumber leaf is about as broad as it is long, with a sinus at its base
    2.9 % of the length deep, too shallow to tell the end by itself. Its principal axis runs
    corner to corner, and the base was put on a lobe's corner, 32 % of the length from the
    sinus. The shallow-sinus rule now looks at the mirror axis's end too."""
    from wiltfit import synth

    case = synth.make_case(seed, view="side", scan_px_per_cm=30.0)
    tpl = template_from_scan(case.scan, px_per_cm=case.scan_px_per_cm)
    L = float(np.linalg.norm(case.scan_tip_px - case.scan_base_px))
    assert np.linalg.norm(tpl.base_px - case.scan_base_px) <= 0.02 * L
    assert np.linalg.norm(tpl.tip_px - case.scan_tip_px) <= 0.02 * L
