"""LeafModel: deformation keeps faces and UVs, t = 0 is the rest mesh, nearest banding moves each
vertex rigidly with its joint; everything is differentiable and transformable in JAX; the
builders reject bad parameters by name; scans give textured models."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import wiltfit
from wiltfit import LeafModel, WiltfitError
from wiltfit.deform import skin
from wiltfit.outline import preset
from wiltfit.venation import actinodromous


@pytest.fixture(scope="module")
def cucumber():
    return LeafModel.from_preset("cucumber", length_cm=12.0)


@pytest.fixture(scope="module")
def smooth():
    return LeafModel.from_preset("cucumber", length_cm=12.0, binding="smooth")


def random_t(rng, n, hi=0.4):
    return rng.uniform(0.0, hi, n)


def test_model_contract(cucumber):
    m = cucumber
    assert isinstance(m.mesh, trimesh.Trimesh)
    assert np.all(m.mesh.vertices[:, 2] == 0)
    assert m.mesh.visual.uv.shape == (len(m.mesh.vertices), 2)
    assert isinstance(m.rest, np.ndarray) and m.rest.shape == (m.n_joints, 3)
    assert isinstance(m.parent, np.ndarray) and m.parent[0] == -1
    assert m.skeleton.rest is m.rest and m.outline.name == "cucumber"
    np.testing.assert_allclose(m.rest[m.tip_joint], [12.0, 0, 0], atol=1e-12)
    assert m.length_cm == pytest.approx(12.0)
    assert m.flat_area_cm2 == pytest.approx(m.outline.area, rel=5e-3)
    assert m.binding.joints.shape == (len(m.vertices), 1)
    assert wiltfit.LeafModel is LeafModel


def test_a_pickled_model_loads_without_its_trimesh_and_rebuilds_it(cucumber):
    # the template cache pickles models; loading one must not need trimesh (a fit reads the
    # model's own vertices and faces), and its mesh is rebuilt the same on first use
    import pickle

    m = cucumber
    assert isinstance(m.mesh, trimesh.Trimesh)  # built, then left out of the pickle
    data = pickle.dumps(m)
    assert b"trimesh" not in data
    back = pickle.loads(data)
    assert back._mesh is None
    np.testing.assert_array_equal(back.mesh.vertices, m.mesh.vertices)
    np.testing.assert_array_equal(back.mesh.faces, m.mesh.faces)
    np.testing.assert_array_equal(back.mesh.visual.uv, m.mesh.visual.uv)
    np.testing.assert_array_equal(back.vertices, m.mesh.vertices)
    np.testing.assert_array_equal(back.faces, m.mesh.faces)


def test_deform_keeps_faces_and_uvs(cucumber, rng):
    m = cucumber
    rest_v = m.mesh.vertices.copy()
    d = m.deform(random_t(rng, m.n_joints))
    assert isinstance(d, trimesh.Trimesh) and d is not m.mesh
    np.testing.assert_array_equal(d.faces, m.mesh.faces)
    np.testing.assert_array_equal(d.visual.uv, m.mesh.visual.uv)
    assert len(d.vertices) == len(rest_v)
    assert d.vertices[:, 2].min() < -0.1  # it wilted
    np.testing.assert_array_equal(m.mesh.vertices, rest_v)  # the rest mesh is untouched


@pytest.mark.parametrize("which", ["cucumber", "smooth"])
def test_t_zero_leaves_the_mesh_unchanged(which, request):
    m = request.getfixturevalue(which)
    v = np.asarray(m.deform_vertices(np.zeros(m.n_joints)))
    np.testing.assert_allclose(v, m.vertices, atol=1e-12)


def test_nearest_banding_keeps_each_vertex_distance_to_its_joint(cucumber, rng):
    m = cucumber
    j = m.binding.joints[:, 0]
    d0 = np.linalg.norm(m.vertices - m.rest[j], axis=1)
    for _ in range(3):
        t = random_t(rng, m.n_joints, hi=1.0)
        P, _ = m.pose(t)
        v = np.asarray(m.deform_vertices(t))
        np.testing.assert_allclose(np.linalg.norm(v - np.asarray(P)[j], axis=1), d0, atol=1e-9)


def test_deform_vertices_is_skin_of_pose(smooth, rng):
    m = smooth
    t = random_t(rng, m.n_joints)
    P, R = m.pose(t)
    ref = skin(P, R, m.rest, m.vertices, m.binding.joints, m.binding.weights)
    np.testing.assert_allclose(np.asarray(m.deform_vertices(t)), np.asarray(ref), atol=1e-12)
    # by hand, for one vertex
    i = 17
    x = sum(
        w * (np.asarray(P)[jj] + np.asarray(R)[jj] @ (m.vertices[i] - m.rest[jj]))
        for jj, w in zip(m.binding.joints[i], m.binding.weights[i])
    )
    np.testing.assert_allclose(np.asarray(ref)[i], x, atol=1e-12)


def test_jacfwd_matches_central_differences(cucumber, rng):
    m = cucumber
    t = random_t(rng, m.n_joints)
    idx = np.array([m.leaf_mesh.joint_vertex[m.tip_joint], 5, 40, 120])

    def f(t):
        return m.deform_vertices(t)[idx].ravel()

    J = np.asarray(jax.jacfwd(f)(jnp.asarray(t)))
    h = 1e-6
    fd = np.stack(
        [(np.asarray(f(t + h * e)) - np.asarray(f(t - h * e))) / (2 * h) for e in np.eye(len(t))], 1
    )
    np.testing.assert_allclose(J, fd, atol=1e-5)
    # reverse mode agrees with forward mode
    g = np.asarray(jax.grad(lambda t: f(t).sum())(jnp.asarray(t)))
    np.testing.assert_allclose(g, J.sum(axis=0), atol=1e-9)


def test_vmap_and_jit_with_traced_down_match_a_loop(cucumber, rng):
    m = cucumber
    T = rng.uniform(0, 0.5, (4, m.n_joints))
    down = np.array([0.3, -0.2, -1.0])
    f = jax.jit(jax.vmap(lambda t, d: m.deform_vertices(t, down=d), in_axes=(0, None)))
    got = np.asarray(f(jnp.asarray(T), jnp.asarray(down)))
    for k in range(4):
        np.testing.assert_allclose(got[k], np.asarray(m.deform_vertices(T[k], down=down)), atol=1e-12)
    # a tilted down really changes the result
    assert np.abs(got[0] - np.asarray(m.deform_vertices(T[0]))).max() > 1e-3


def test_from_outline_with_other_venations():
    o = preset("watermelon", length_cm=10.0)
    m = LeafModel.from_outline(o, venation="actinodromous", venation_kw=dict(primaries=3, segments=5))
    assert m.n_joints == 1 + 3 * 5
    sk = actinodromous(o, primaries=5, segments=4)
    m2 = LeafModel.from_outline(o, venation=sk, subdivisions=1, min_edge_cm=0.0)
    assert m2.skeleton is sk
    assert len(m2.faces) == 4 * len(LeafModel.from_outline(o, venation=sk).faces)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: LeafModel.from_preset("oak"), "preset name"),
        (lambda: LeafModel.from_preset("cucumber", length_cm=0.0), "length_cm"),
        (lambda: LeafModel.from_preset("cucumber", binding="soft"), "binding"),
        (lambda: LeafModel.from_preset("cucumber", subdivisions=-1), "subdivisions"),
        (lambda: LeafModel.from_preset("cucumber", min_edge_cm=-1.0), "min_edge_cm"),
        (lambda: LeafModel.from_outline(preset("cucumber"), venation="parallel"), "venation"),
        (lambda: LeafModel.from_outline("cucumber"), "outline"),
        (lambda: LeafModel.from_outline(preset("cucumber"), spacing_cm=-2.0), "spacing_cm"),
    ],
)
def test_builders_reject_bad_parameters_by_name(call, match):
    with pytest.raises(WiltfitError, match=match):
        call()


def test_deform_rejects_bad_t_and_down(cucumber):
    with pytest.raises(WiltfitError, match="t must have shape"):
        cucumber.deform_vertices(np.zeros(3))
    with pytest.raises(WiltfitError, match="down must have shape"):
        cucumber.deform(np.zeros(cucumber.n_joints), down=np.zeros(2))


class _StandInTemplate:
    """What wiltfit.scan.template_from_scan returns, for a synthetic scan."""

    def __init__(self, image, px_per_cm):
        self.outline = preset("cucumber", length_cm=10.0)
        self.image = image
        self.venation = "pinnate"
        self.px_per_cm = px_per_cm

    def leaf_to_pixel(self, xy):
        xy = np.asarray(xy, dtype=float)
        return np.column_stack([20 + xy[:, 0] * self.px_per_cm, 150 - xy[:, 1] * self.px_per_cm])


def test_from_scan_maps_uvs_to_the_scan_pixels(monkeypatch, rng):
    import wiltfit.scan

    image = rng.integers(0, 255, (300, 260, 3), dtype=np.uint8)
    seen = {}

    def fake(img, *, px_per_cm, base=None, tip=None, **kw):
        seen.update(kw, base=base, tip=tip)
        return _StandInTemplate(img, px_per_cm)

    monkeypatch.setattr(wiltfit.scan, "template_from_scan", fake)
    m = LeafModel.from_scan(image, px_per_cm=20.0, base=(20, 150), binding="smooth")
    assert seen["base"] == (20, 150) and "binding" not in seen
    assert m.binding.mode == "smooth"
    uv = m.mesh.visual.uv
    px = _StandInTemplate(image, 20.0).leaf_to_pixel(m.vertices[:, :2])
    # pixel (u, v) is the centre of its texel: UV (u + 1/2) / W, 1 - (v + 1/2) / H
    np.testing.assert_allclose(uv[:, 0] * 260, px[:, 0] + 0.5, atol=1e-9)
    np.testing.assert_allclose((1 - uv[:, 1]) * 300, px[:, 1] + 0.5, atol=1e-9)
    tex = np.asarray(m.mesh.visual.material.image)
    np.testing.assert_array_equal(tex[..., :3], image)
    d = m.deform(np.full(m.n_joints, 0.1))
    np.testing.assert_array_equal(d.visual.uv, uv)


def test_from_scan_uvs_land_on_the_leaf_in_a_rendered_scan():
    from scipy.ndimage import binary_dilation

    from wiltfit.synth import render_scan

    src = LeafModel.from_preset("cucumber", length_cm=8.0)
    scan, mask, _ = render_scan(src, px_per_cm=16.0)
    m = LeafModel.from_scan(scan, px_per_cm=16.0)
    H, W = mask.shape
    uv = m.mesh.visual.uv
    u = np.clip(np.round(uv[:, 0] * W - 0.5).astype(int), 0, W - 1)
    v = np.clip(np.round((1 - uv[:, 1]) * H - 0.5).astype(int), 0, H - 1)
    assert binary_dilation(mask, iterations=2)[v, u].all()
    assert m.flat_area_cm2 == pytest.approx(src.flat_area_cm2, rel=0.05)


def test_an_outline_whose_midvein_is_tiny_for_its_blade_is_refused_not_meshed_into_millions():
    """The default mesh is spaced by a twelfth of the midvein: a blade around a midvein 0.2 cm
    long (base and tip found or given next to each other) is refused with a message; a spacing
    given by the user is the user's choice."""
    from wiltfit.outline import Outline

    t = np.linspace(0.0, np.pi, 40)
    left = np.column_stack([-2.0 * np.sin(t) + 0.1 * (1.0 - np.cos(t)), 3.0 * np.sin(t)])
    left[0], left[-1] = (0.0, 0.0), (0.2, 0.0)
    o = Outline(left=left, right=left * [1.0, -1.0], midvein=np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0]]))
    o.validate()
    with pytest.raises(WiltfitError, match="midvein is 0.2 cm long for a blade of"):
        LeafModel.from_outline(o)
    m = LeafModel.from_outline(o, spacing_cm=0.3)
    assert 10 < len(m.vertices) < 1000
    assert len(LeafModel.from_outline(preset("cucumber", length_cm=10.0)).vertices) < 1000
