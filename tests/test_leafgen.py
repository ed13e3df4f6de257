"""leafgen, the independent synthetic-leaf generator: its own properties (not wiltfit's).

These tests check that the generator's truth is right (arc lengths kept by the wilting law, flat
leaves flat, masks matching the geometry, stems outside the masks, real-scan renders keeping area)
and that it shares no code with wiltfit.
"""

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from scipy import ndimage

import leafgen as lg

HERE = Path(__file__).resolve().parent

STRONG_WILTS = [
    lg.Wilt(profile="uniform", bend_deg=150.0, twist_deg=20.0, fold_left_deg=15.0, fold_right_deg=10.0,
            curl_left_per_cm=-0.15, curl_right_per_cm=-0.12, yaw_deg=20.0, pitch_deg=25.0, roll_deg=5.0),
    lg.Wilt(profile="cantilever", exponent=2.0, bend_deg=120.0, curl_left_per_cm=0.2,
            curl_right_per_cm=0.2, pitch_deg=-10.0),
    lg.Wilt(profile="tip", exponent=0.5, bend_deg=100.0, twist_deg=-25.0, fold_left_deg=-10.0,
            fold_right_deg=-10.0, yaw_deg=-25.0),
]


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


@pytest.fixture(scope="module")
def meshes():
    out = {}
    for k, name in enumerate(lg.OUTLINES):
        rng = np.random.default_rng(100 + k)
        ol = lg.make_outline(name, rng)
        xy, faces, ring = lg.make_mesh(ol, 2000, rng)
        out[name] = (ol, xy, faces, ring)
    return out


@pytest.fixture(scope="module")
def both_case():
    return lg.make_case(11, view="both", noise=False, shadow=False)


@pytest.fixture(scope="module")
def flat_case():
    return lg.make_flat_case(4, noise=False, stem=False)


# -- independence ----------------------------------------------------------------------------


def test_no_wiltfit_import():
    src = (HERE / "leafgen.py").read_text()
    tree = ast.parse(src)
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            roots.add((node.module or "").split(".")[0])
    assert "wiltfit" not in roots
    assert "import wiltfit" not in src and "from wiltfit" not in src
    assert "__import__" not in src and "importlib" not in src
    third_party = roots - {"__future__", "dataclasses", "functools", "io", "math", "collections",
                           "pathlib", "typing"}
    assert third_party <= {"numpy", "scipy", "cv2", "PIL", "shapely"}, third_party


# -- outlines and mesh -----------------------------------------------------------------------


def test_outlines_and_meshes(meshes):
    for name, (ol, xy, faces, ring) in meshes.items():
        L = ol.length_cm
        assert 6.0 <= L <= 16.0
        poly = shapely.Polygon(ring)
        assert poly.is_valid, name
        # base and tip are boundary vertices of the mesh
        assert np.min(np.hypot(*xy.T)) == 0.0, name
        assert np.min(np.hypot(xy[:, 0] - L, xy[:, 1])) == 0.0, name
        # the triangulation covers the outline exactly (conforming, nothing across a sinus)
        assert lg.mesh_area(xy, faces) == pytest.approx(poly.area, rel=1e-9), name
        assert 1000 <= len(faces) <= 3000, name
        p = xy[faces]
        cross = _cross2(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        assert np.all(cross > 0), name  # CCW seen from +Z


def test_real_scan_base_and_tip():
    s1, s2 = lg.real_leaf("scan01"), lg.real_leaf("scan02")
    # checked by eye: scan 01's petiole is at the bottom, scan 02's at the lower left
    assert s1.base_px[1] > 900 and s1.tip_px[1] < 200
    assert s2.base_px[0] < 200 and s2.base_px[1] > 900 and s2.tip_px[0] > 600 and s2.tip_px[1] < 300
    for rl in (s1, s2, lg.real_leaf("soybean")):
        assert rl.blade_mask.sum() < rl.mask.sum()  # petiole stub cut off
        assert rl.mask.sum() - rl.blade_mask.sum() < 0.01 * rl.mask.sum()
        assert rl.mask[int(round(rl.base_px[1])), int(round(rl.base_px[0]))]


# -- the wilting law -------------------------------------------------------------------------


def test_flat_leaf_maps_to_itself(meshes):
    for name, (ol, xy, faces, ring) in meshes.items():
        out = lg.deform(xy, ol.length_cm, lg.Wilt())
        assert np.array_equal(out, np.column_stack([xy, np.zeros(len(xy))])), name


@pytest.mark.parametrize("wilt", STRONG_WILTS)
def test_midvein_arc_length_preserved(wilt):
    L = 11.3
    s = np.linspace(0.0, L, 20001)
    p = lg.deform(np.column_stack([s, np.zeros_like(s)]), L, wilt)
    assert np.allclose(p[0], 0.0, atol=1e-15)
    assert _polyline_length(p) == pytest.approx(L, rel=1e-6)
    # partial arcs too
    assert _polyline_length(p[:7001]) == pytest.approx(s[7000], rel=1e-6)


@pytest.mark.parametrize("wilt", STRONG_WILTS)
def test_lateral_arc_length_preserved(wilt):
    L = 9.0
    y = np.linspace(-3.0, 3.0, 20001)
    for s in (-0.5, 0.0, 2.0, 6.5, L):
        p = lg.deform(np.column_stack([np.full_like(y, s), y]), L, wilt)
        assert _polyline_length(p) == pytest.approx(6.0, rel=1e-6)
        assert _polyline_length(p[10000:]) == pytest.approx(3.0, rel=1e-6)


def test_analytic_bends_and_pose():
    L = 10.0
    th = math.pi / 2
    tip = lg.deform(np.array([[L, 0.0]]), L, lg.Wilt(profile="uniform", bend_deg=90.0))[0]
    assert tip == pytest.approx([L * math.sin(th) / th, 0.0, -L * (1 - math.cos(th)) / th], abs=1e-9)
    tip = lg.deform(np.array([[L, 0.0]]), L, lg.Wilt(pitch_deg=20.0, yaw_deg=30.0))[0]
    c = math.cos(math.radians(20))
    assert tip == pytest.approx([L * c * math.cos(math.radians(30)), L * c * math.sin(math.radians(30)),
                                 L * math.sin(math.radians(20))], abs=1e-9)
    V = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    t = lg.leaf_traits(lg.deform(V, L, lg.Wilt(pitch_deg=20.0)), np.array([[0, 1, 2]]), V, L, tip)
    assert t["droop_angle_deg"] == pytest.approx(-20.0)
    assert t["tip_drop_cm"] == pytest.approx(-L * math.sin(math.radians(20)))


def test_random_wilts_span_the_range(meshes):
    ol, xy, faces, _ = meshes["elliptic"]
    drops = []
    for seed in range(40):
        w = lg.random_wilt(np.random.default_rng(seed), xy, ol.length_cm)
        assert lg._min_stretch(xy, ol.length_cm, w) > 0.3  # the blade never folds through itself
        assert abs(w.yaw_deg) <= 25 and -10 <= w.pitch_deg <= 30
        drops.append(-lg.deform(np.array([[ol.length_cm, 0.0]]), ol.length_cm, w)[0, 2] / ol.length_cm)
    drops = np.array(drops)
    assert drops.min() < 0.0 < 0.6 < drops.max() < 1.0
    assert np.mean(drops < 0.1) > 0.15 and np.mean(drops > 0.5) > 0.15


# -- photos and truth ------------------------------------------------------------------------


def test_case_structure(both_case):
    c = both_case
    assert set(c.photos) == set(c.masks) == set(c.px_per_cm) == set(c.base_px) == {"side", "top"}
    for v in ("side", "top"):
        assert c.photos[v].shape == (720, 960, 3) and c.photos[v].dtype == np.uint8
        assert c.masks[v].shape == (720, 960) and c.masks[v].dtype == bool
        m = c.masks[v]
        assert m.any() and not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())
        # base and tip pixels lie on the leaf
        d = ndimage.distance_transform_edt(~m)
        for p in (c.base_px[v], c.tip_px[v]):
            assert d[int(round(p[1])), int(round(p[0]))] <= 2.0
    assert c.scan.dtype == np.uint8 and 600 <= max(c.scan.shape[:2]) <= 900
    d = ndimage.distance_transform_edt(~c.scan_mask)
    for p in (c.scan_base_px, c.scan_tip_px):
        assert d[int(round(p[1])), int(round(p[0]))] <= 2.0
    assert np.hypot(*(c.scan_tip_px - c.scan_base_px)) == pytest.approx(c.length_cm * c.scan_px_per_cm)
    # the scan's mask is the flat leaf at scan scale
    assert c.scan_mask.sum() == pytest.approx(c.truth["flat_area_cm2"] * c.scan_px_per_cm**2, rel=0.01)
    assert c.vertices_world.shape == (len(c.flat_xy), 3) and c.faces.shape[1] == 3
    json.dumps(c.truth)
    for k in ("tip_drop_cm", "droop_angle_deg", "projected_area_cm2", "flat_area_cm2", "length_cm",
              "yaw_deg", "pitch_deg", "wilt", "outline", "texture"):
        assert k in c.truth


def test_masks_match_projected_geometry(both_case):
    """The rasteriser's coverage equals the area of the union of the projected triangles."""
    c = both_case
    V, F = c.vertices_world, c.faces
    for view, cols in (("top", (0, 1)), ("side", (0, 2))):
        p = V[F][:, :, cols]
        a2 = _cross2(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        rings = np.concatenate([p, p[:, :1]], axis=1)[np.abs(a2) > 1e-12]
        area = shapely.union_all(shapely.polygons(rings)).area
        s2 = c.px_per_cm[view] ** 2
        assert c.coverage[view].sum() == pytest.approx(area * s2, rel=0.003)
        assert c.masks[view].sum() == pytest.approx(area * s2, rel=0.03)
    assert c.truth["projected_area_cm2"] == pytest.approx(
        shapely.union_all(shapely.polygons(np.concatenate([V[F][:, :, :2], V[F][:, :1, :2]], axis=1))).area)


def test_zero_wilt_top_view_area():
    for seed, outline in ((1, "cordate"), (2, "lobed"), (3, "scan02")):
        c = lg.make_case(seed, view="top", wilt="none", outline=outline, noise=False, stem=False)
        s = c.px_per_cm["top"]
        A = shapely.Polygon(c.outline_xy).area
        assert c.masks["top"].sum() == pytest.approx(A * s * s, rel=0.01)
        assert c.truth["tip_drop_cm"] == 0.0 and c.truth["droop_angle_deg"] == 0.0


def test_flat_case_truth(flat_case):
    c = flat_case
    t = c.truth
    assert c.view == "top" and set(c.photos) == {"top"}
    assert abs(t["tip_drop_cm"]) < 1e-12 and abs(t["droop_angle_deg"]) < 1e-9
    assert t["projected_area_cm2"] == pytest.approx(t["flat_area_cm2"], rel=1e-9)
    assert np.all(c.vertices_world[:, 2] == 0.0)
    assert 0.0 <= t["yaw_deg"] < 360.0 and t["wilt"]["bend_deg"] == 0.0
    s = c.px_per_cm["top"]
    assert c.masks["top"].sum() == pytest.approx(t["flat_area_cm2"] * s * s, rel=0.01)
    # the tip pixel is the base pixel turned by yaw
    ang = math.radians(t["yaw_deg"])
    want = c.base_px["top"] + s * c.length_cm * np.array([math.cos(ang), -math.sin(ang)])
    assert c.tip_px["top"] == pytest.approx(want)


def test_same_leaf_in_case_and_flat_case(both_case):
    f = lg.make_flat_case(11, noise=False)
    assert f.truth["outline"] == both_case.truth["outline"]
    assert np.array_equal(f.flat_xy, both_case.flat_xy) and np.array_equal(f.faces, both_case.faces)


def test_stem_in_photo_not_in_mask():
    kw = dict(view="both", noise=False, shadow=False, outline="elliptic")
    a = lg.make_case(21, stem=True, **kw)
    b = lg.make_case(21, stem=False, **kw)
    for v in ("side", "top"):
        assert np.array_equal(a.masks[v], b.masks[v])
        diff = np.abs(a.photos[v].astype(int) - b.photos[v].astype(int)).max(axis=2) > 40
        away = ~ndimage.binary_dilation(a.masks[v], iterations=3)
        assert (diff & away).sum() > (400 if v == "side" else 40), v
        # the stem touches the base
        u, w = np.round(a.base_px[v]).astype(int)
        assert diff[w - 6: w + 7, u - 6: u + 7].any(), v
        # and is darker than the background there
        assert a.photos[v][diff & away].mean() < b.photos[v][diff & away].mean() - 40


def test_determinism():
    a = lg.make_case(7, view="both")
    b = lg.make_case(7, view="both")
    for v in a.photos:
        assert np.array_equal(a.photos[v], b.photos[v])
        assert np.array_equal(a.masks[v], b.masks[v])
    assert np.array_equal(a.scan, b.scan)
    assert json.dumps(a.truth, sort_keys=True) == json.dumps(b.truth, sort_keys=True)
    assert np.array_equal(lg.sample_points(a, 2000), lg.sample_points(b, 2000))
    c = lg.make_case(8, view="both")
    assert not np.array_equal(a.photos["side"], c.photos["side"]) or a.truth != c.truth


def test_px_per_cm_lowered_to_fit():
    c = lg.make_case(3, view="side", px_per_cm=400.0, noise=False, image_size=(640, 480))
    assert c.px_per_cm["side"] < 400.0 and c.truth["px_per_cm_lowered"]["side"]
    m = c.masks["side"]
    assert m.shape == (480, 640)
    assert not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())


# -- point clouds ----------------------------------------------------------------------------


def test_sample_points(flat_case):
    c = flat_case
    pts = lg.sample_points(c, 20000, noise_cm=0.0, outliers=0.0, stem=False, seed=3)
    assert pts.shape == (20000, 3)
    assert np.all(pts[:, 2] == 0.0)
    # back to leaf coordinates: every point on the leaf, and a strip across x is empty
    ang = math.radians(c.truth["yaw_deg"])
    R = np.array([[math.cos(ang), math.sin(ang)], [-math.sin(ang), math.cos(ang)]])
    xy = pts[:, :2] @ R.T
    poly = shapely.Polygon(c.outline_xy).buffer(1e-6)
    assert shapely.contains_xy(poly, xy[:, 0], xy[:, 1]).all()
    xs = np.sort(xy[:, 0])
    gap = np.diff(xs).max()
    lo = xs[np.argmax(np.diff(xs))]
    band = [lo, lo + gap]
    inband = shapely.intersection(shapely.Polygon(c.outline_xy),
                                  shapely.box(band[0], -100, band[1], 100)).area
    assert inband / c.truth["flat_area_cm2"] == pytest.approx(0.3, abs=0.03)
    full = lg.sample_points(c, 20000, seed=3)
    assert full.shape == (20000, 3)
    assert np.sum(np.abs(full[:, 2]) > 0.6) > 0.03 * 20000  # stem below and outliers


# -- a real flat leaf seen from above --------------------------------------------------------


@pytest.mark.parametrize("name,angle,scale,size", [
    ("tree_leaf_scan_single_01.jpg", 37.0, 0.6, (960, 720)),
    ("tree_leaf_scan_single_02.jpg", -120.0, 1.3, None),
])
def test_real_scan_top_view_keeps_area(name, angle, scale, size):
    rgb, info = lg.render_real_scan_top_view(name, angle_deg=angle, scale=scale, image_size=size, seed=5)
    if size is not None:
        assert rgb.shape == (size[1], size[0], 3)
    assert rgb.dtype == np.uint8
    m = lg.segment_leaf(rgb)
    assert m.sum() == pytest.approx(info["leaf_area_px"], rel=0.03)
    assert info["mask"].sum() == pytest.approx(info["leaf_area_px"], rel=0.03)
    assert (m & info["mask"]).sum() / (m | info["mask"]).sum() > 0.95
    assert not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())
    # base and tip follow the transform
    L = np.hypot(*(info["tip_px"] - info["base_px"]))
    src = lg.real_leaf("scan01" if "01" in name else "scan02")
    assert L == pytest.approx(src.length_px * scale)
    assert info["px_per_cm"] == pytest.approx(100 / 2.54 * scale)


def test_real_scan_top_view_rejects_a_scale_that_does_not_fit():
    with pytest.raises(ValueError, match="does not fit"):
        lg.render_real_scan_top_view("tree_leaf_scan_single_01.jpg", angle_deg=0.0, scale=1.5,
                                     image_size=(640, 480))
