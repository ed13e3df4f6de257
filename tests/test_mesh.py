"""Meshing: triangles stay inside the blade (no bridge over a sinus), cover it exactly, form one
manifold piece, keep the joints as vertices; subdivision is conforming and respects the minimal
edge length."""

import numpy as np
import pytest
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from wiltfit import WiltfitError
from wiltfit.mesh import LeafMesh, boundary_edges, edges_of, subdivide, triangulate
from wiltfit.model import LeafModel
from wiltfit.outline import parametric, preset
from wiltfit.venation import pinnate


def random_lobed_mesh(seed):
    rng = np.random.default_rng(seed)
    o = parametric(
        10.0, rng.uniform(0.6, 1.1) * 10, points_per_side=int(rng.integers(35, 70)),
        center=rng.uniform(0.2, 0.4), lobes_per_side=int(rng.integers(1, 4)),
        lobe_depth=rng.uniform(0.3, 0.7), lobe_sharpness=rng.uniform(1.0, 3.0),
        lobe_spread_deg=rng.uniform(100, 140),
    )
    sk = pinnate(o, midvein_segments=10, secondaries_per_side=2, secondary_segments=3, angle_deg=60)
    return o, sk, triangulate(o, sk, spacing_cm=rng.uniform(0.6, 1.2))


def preset_mesh(name):
    m = LeafModel.from_preset(name, length_cm=12.0)
    return m.outline, m.skeleton, m.leaf_mesh


CASES = {
    "cucumber": lambda: preset_mesh("cucumber"),
    "watermelon": lambda: preset_mesh("watermelon"),
    "random-lobed-1": lambda: random_lobed_mesh(1),
    "random-lobed-2": lambda: random_lobed_mesh(2),
}


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    return CASES[request.param]()


def check_mesh(outline, mesh: LeafMesh):
    poly = outline.shapely()
    tol = 1e-6 * outline.length
    v, f = mesh.vertices, mesh.faces
    tris = shapely.polygons(v[f])
    # every triangle inside the blade, none bridging a sinus; every edge inside too
    assert np.all(shapely.covers(poly.buffer(tol), tris))
    e = edges_of(f)
    assert np.all(shapely.covers(poly.buffer(tol), shapely.linestrings(v[e])))
    # counter-clockwise, non-degenerate
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    assert np.all(cross > 0)
    # area equals the polygon's within 0.5 %
    assert mesh.area == pytest.approx(outline.area, rel=5e-3)
    # every edge in at most two faces
    all_e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(all_e, axis=0, return_counts=True)
    assert counts.max() <= 2
    # the boundary edges are exactly the outline: their total length is its perimeter
    be = boundary_edges(f)
    perim = np.linalg.norm(v[be[:, 0]] - v[be[:, 1]], axis=1).sum()
    assert perim == pytest.approx(poly.exterior.length, rel=1e-9)
    # one connected piece
    V = len(v)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(V, V))
    assert connected_components(g, directed=False)[0] == 1
    # every vertex used
    assert np.array_equal(np.unique(f), np.arange(V))


def test_triangulation_is_inside_exact_and_manifold(case):
    outline, _, mesh = case
    check_mesh(outline, mesh)


def test_joints_are_mesh_vertices(case):
    _, sk, mesh = case
    np.testing.assert_allclose(mesh.vertices[mesh.joint_vertex], sk.rest[:, :2], atol=1e-12)


def test_presets_reproduce_the_paper_mesh_sizes():
    # paper §7: cucumber 187 vertices / 286 triangles, watermelon 239 / 316 (no subdivision)
    for name, (nv, nf) in {"cucumber": (187, 286), "watermelon": (239, 316)}.items():
        m = LeafModel.from_preset(name, length_cm=12.0)
        assert abs(len(m.vertices) - nv) <= 0.05 * nv
        assert abs(len(m.faces) - nf) <= 0.05 * nf


def test_subdivision_multiplies_faces_by_four_without_a_minimum(case):
    outline, sk, mesh = case
    s1 = subdivide(mesh, 1, 0.0)
    s2 = subdivide(mesh, 2, 0.0)
    assert len(s1.faces) == 4 * len(mesh.faces)
    assert len(s2.faces) == 16 * len(mesh.faces)
    check_mesh(outline, s2)
    # old vertices keep their places and indices, so joints stay put
    np.testing.assert_array_equal(s2.vertices[: len(mesh.vertices)], mesh.vertices)
    np.testing.assert_allclose(s2.vertices[s2.joint_vertex], sk.rest[:, :2], atol=1e-12)


def edge_lengths(mesh, e):
    return np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)


def created_edges(mesh, sub):
    """Edges of ``sub`` that are not edges of ``mesh`` (old vertices keep their indices)."""
    old = set(map(tuple, edges_of(mesh.faces).tolist()))
    e = edges_of(sub.faces)
    return e[[tuple(x) not in old for x in e.tolist()]]


def test_minimal_edge_length_limits_subdivision(case):
    outline, _, mesh = case
    e0 = edges_of(mesh.faces)
    len0 = edge_lengths(mesh, e0)
    min_edge = 0.99 * float(np.median(len0)) / 2.0  # off the hex spacing: no ties at 2 * min
    s = subdivide(mesh, 1, min_edge)
    ratio = len(s.faces) / len(mesh.faces)
    assert 1.0 < ratio < 4.0
    check_mesh(outline, s)  # conforming: a T-junction would leave an interior boundary edge
    # only edges longer than twice the minimum are split, each at its midpoint into two halves
    # of at least the minimum; short edges and the long ones left whole survive
    e1 = set(map(tuple, edges_of(s.faces).tolist()))
    short = len0 <= 2 * min_edge
    assert all(tuple(e) in e1 for e in e0[short])
    kept = np.array([tuple(e) in e1 for e in e0.tolist()])
    assert kept[~short].mean() < 1.0  # some long edges were split
    V0 = len(mesh.vertices)
    new_pts = s.vertices[V0:]
    assert len(new_pts) == int((~kept).sum())
    for a, b in e0[~kept]:
        mid = (mesh.vertices[a] + mesh.vertices[b]) / 2
        m = V0 + int(np.argmin(np.linalg.norm(new_pts - mid, axis=1)))
        np.testing.assert_allclose(s.vertices[m], mid, atol=1e-12)
        for end in (a, b):
            assert tuple(sorted((end, m))) in e1
            assert np.linalg.norm(s.vertices[end] - s.vertices[m]) >= min_edge
    # no edge the subdivision made is below the minimum
    assert edge_lengths(s, created_edges(mesh, s)).min() >= min_edge - 1e-9
    # a minimum above every half-length stops subdivision entirely
    s_none = subdivide(mesh, 3, float(len0.max()))
    assert len(s_none.faces) == len(mesh.faces)


@pytest.mark.parametrize("iterations", [1, 2])
@pytest.mark.parametrize("min_edge", [0.3, 0.5])
def test_subdivision_creates_no_edge_below_the_minimum(case, iterations, min_edge):
    outline, sk, mesh = case
    s = subdivide(mesh, iterations, min_edge)
    assert len(s.faces) > len(mesh.faces)
    created = created_edges(mesh, s)
    assert len(created)
    assert edge_lengths(s, created).min() >= min_edge - 1e-9
    check_mesh(outline, s)
    np.testing.assert_array_equal(s.vertices[: len(mesh.vertices)], mesh.vertices)
    np.testing.assert_allclose(s.vertices[s.joint_vertex], sk.rest[:, :2], atol=1e-12)


@pytest.mark.parametrize("iterations", [1, 2])
def test_subdivision_grows_about_four_times_where_edges_are_long(case, iterations):
    outline, _, mesh = case
    min_edge = 0.01
    s = subdivide(mesh, iterations, min_edge)
    assert len(s.faces) >= 3.5**iterations * len(mesh.faces)
    prev = subdivide(mesh, iterations - 1, min_edge)
    assert len(s.faces) >= 3.5 * len(prev.faces)
    assert edge_lengths(s, created_edges(mesh, s)).min() >= min_edge - 1e-9
    check_mesh(outline, s)


@pytest.mark.parametrize("name", ["cucumber", "watermelon"])
def test_preset_models_subdivide_without_short_edges(name):
    flat = LeafModel.from_preset(name, length_cm=12.0)
    m = LeafModel.from_preset(name, length_cm=12.0, subdivisions=2, min_edge_cm=0.5)
    assert len(flat.faces) < len(m.faces)
    created = created_edges(flat.leaf_mesh, m.leaf_mesh)
    assert edge_lengths(m.leaf_mesh, created).min() >= 0.5 - 1e-9
    check_mesh(m.outline, m.leaf_mesh)
    np.testing.assert_allclose(m.leaf_mesh.vertices[m.leaf_mesh.joint_vertex], m.skeleton.rest[:, :2], atol=1e-12)
    assert m.uv.shape == (len(m.vertices), 2)


def test_triangulation_without_skeleton_fills_the_blade():
    o = preset("watermelon", length_cm=10.0)
    m = triangulate(o, spacing_cm=0.8)
    check_mesh(o, m)
    assert len(m.joint_vertex) == 0


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda o: triangulate(np.zeros((4, 2))), "outline"),
        (lambda o: triangulate(o, spacing_cm=-1.0), "spacing_cm"),
        (lambda o: triangulate(o, skeleton="pinnate"), "skeleton"),
        (lambda o: subdivide(triangulate(o), -1), "iterations"),
        (lambda o: subdivide(triangulate(o), 1, -0.5), "min_edge_cm"),
        (lambda o: subdivide(o, 1), "mesh"),
    ],
)
def test_mesh_builders_reject_bad_parameters_by_name(call, match):
    o = preset("cucumber")
    with pytest.raises(WiltfitError, match=match):
        call(o)
