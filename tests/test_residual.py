"""The silhouette residual: signed distances, its minimum at the truth, its Jacobian."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wiltfit import WiltfitError
from wiltfit.camera import side_camera
from wiltfit.residual import ViewTarget, sample_sdf, signed_distance, silhouette_residual


def disc(shape=(80, 100), centre=(50, 40), radius=20):
    v, u = np.mgrid[: shape[0], : shape[1]]
    return (u - centre[0]) ** 2 + (v - centre[1]) ** 2 <= radius**2


def ring_points(centre, radius, n=60):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = np.sqrt(np.linspace(0, 1, 7))[:, None] * radius
    pts = np.stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a)], -1).reshape(-1, 2)
    return jnp.asarray(pts)


def test_signed_distance_is_negative_inside_and_grows_outside():
    m = disc()
    sd = signed_distance(m)
    assert np.all(sd[m] < 0) and np.all(sd[~m] > 0)
    assert sd[40, 50] == pytest.approx(-20, abs=1.0)
    assert sd[40, 90] == pytest.approx(20, abs=1.0)  # 40 px from the centre, 20 beyond the edge


def test_sampled_sdf_matches_the_exact_one_inside_and_beyond_the_grid():
    m = disc()
    tg = ViewTarget.from_mask(m, side_camera(10.0, (30, 40)))
    rng = np.random.default_rng(0)
    px = rng.uniform([10, 5], [90, 75], (50, 2))
    exact = np.hypot(px[:, 0] - 50, px[:, 1] - 40) - 20
    np.testing.assert_allclose(np.asarray(sample_sdf(tg, jnp.asarray(px))), exact, atol=1.5)
    far = np.asarray(sample_sdf(tg, jnp.asarray([[500.0, 40.0]])))[0]
    assert far == pytest.approx(430, rel=0.05)


def test_residual_is_smallest_where_the_model_matches_the_silhouette():
    m = disc()
    tg = ViewTarget.from_mask(m, side_camera(10.0, (30, 40)))
    cost = lambda c, r: float(jnp.sum(silhouette_residual(ring_points(c, r), tg) ** 2))
    best = cost((50, 40), 20)
    for c, r in [((54, 40), 20), ((50, 44), 20), ((50, 40), 16), ((50, 40), 24)]:
        assert cost(c, r) > best * 1.5


def test_residual_jacobian_equals_finite_differences():
    m = disc()
    tg = ViewTarget.from_mask(m, side_camera(10.0, (30, 40)))
    rng = np.random.default_rng(3)
    # points off the grid nodes and away from ties between nearest points
    px = ring_points((51.3, 39.2), 18.7, n=23) + rng.normal(0, 0.3, (7 * 23, 2))
    f = lambda p: silhouette_residual(p, tg)
    J = np.asarray(jax.jacfwd(f)(px)).reshape(-1, px.size)
    h = 1e-6
    cols = rng.choice(px.size, 12, replace=False)
    flat = np.asarray(px).ravel()
    for c in cols:
        e = np.zeros_like(flat)
        e[c] = h
        fd = (np.asarray(f(jnp.asarray((flat + e).reshape(px.shape)))) - np.asarray(f(jnp.asarray((flat - e).reshape(px.shape))))) / (2 * h)
        np.testing.assert_allclose(J[:, c], fd, rtol=1e-5, atol=1e-7)


def test_bad_targets_raise_naming_the_problem():
    cam = side_camera(10.0, (0, 0))
    with pytest.raises(WiltfitError, match="mask"):
        ViewTarget.from_mask(np.zeros((10, 10, 3), bool), cam)
    with pytest.raises(WiltfitError, match="bool"):
        ViewTarget.from_mask(np.zeros((10, 10), np.uint8), cam)
    with pytest.raises(WiltfitError, match="silhouette"):
        ViewTarget.from_mask(np.zeros((10, 10), bool), cam)
    with pytest.raises(WiltfitError, match="camera"):
        ViewTarget.from_mask(disc(), "side")


def _grid_mesh(nx=7, ny=5, origin=(36.0, 28.0), step=(4.1, 4.3)):
    """A small triangulated rectangle: vertices (px), faces, and the faces within one edge of
    each vertex (as the fit's templates list them)."""
    from wiltfit.fit._template import _faces_near_vertices

    u, v = np.meshgrid(origin[0] + step[0] * np.arange(nx), origin[1] + step[1] * np.arange(ny))
    verts = np.c_[u.ravel(), v.ravel()]
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b, c, d = j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1
            faces += [(a, b, d), (a, d, c)]
    faces = np.array(faces)
    near = _faces_near_vertices(faces, len(verts), len(verts), 0, False)
    return verts, faces, near


@pytest.mark.parametrize("near", [False, True], ids=["all faces", "faces around the nearest vertices"])
def test_mesh_residual_jacobian_equals_finite_differences_forward_and_reverse(near):
    """The coverage term's distances to triangles and the inside term's SDF lookups have
    custom derivatives (a gradient per point): they must equal finite differences, in
    forward and in reverse mode."""
    m = disc()
    tg = ViewTarget.from_mask(m, side_camera(10.0, (30, 40)))
    verts, faces, vf = _grid_mesh()
    rng = np.random.default_rng(5)
    px = jnp.asarray(verts + rng.normal(0, 0.4, verts.shape))
    kw = dict(faces=faces, vertex_faces=vf if near else None, sharpness=2.0, robust_px=30.0)
    f = lambda p: silhouette_residual(p, tg, **kw)
    J = np.asarray(jax.jacfwd(f)(px)).reshape(-1, px.size)
    Jr = np.asarray(jax.jacrev(f)(px)).reshape(-1, px.size)
    np.testing.assert_allclose(Jr, J, rtol=1e-10, atol=1e-12)
    assert np.count_nonzero(J) > 0.1 * J.shape[0]  # it depends on the vertices at all
    h = 1e-6
    flat = np.asarray(px).ravel()
    for c in rng.choice(px.size, 16, replace=False):
        e = np.zeros_like(flat)
        e[c] = h
        fd = (np.asarray(f(jnp.asarray((flat + e).reshape(px.shape)))) - np.asarray(f(jnp.asarray((flat - e).reshape(px.shape))))) / (2 * h)
        np.testing.assert_allclose(J[:, c], fd, rtol=1e-4, atol=1e-6)


def test_the_nearest_vertices_faces_find_the_nearest_triangle():
    """Measured against the faces around its four nearest vertices only, each sample's
    distance is the one against every face (a rectangle's mesh, samples inside, on and beyond
    it)."""
    from wiltfit.residual import nearest_faces, triangle_distance

    verts, faces, vf = _grid_mesh()
    rng = np.random.default_rng(2)
    S = jnp.asarray(rng.uniform([20, 15], [80, 60], (300, 2)))
    tri = jnp.asarray(verts)[faces]
    d_all = np.min(np.asarray(triangle_distance(S[:, None, :], tri[None])), axis=1)
    cand = nearest_faces(S, jnp.asarray(verts), jnp.asarray(vf), 4)
    d_near = np.min(np.asarray(triangle_distance(S[:, None, :], tri[cand])), axis=1)
    np.testing.assert_allclose(d_near, d_all, atol=1e-9)


@pytest.mark.parametrize("V", [40, 512, 517, 1024])
def test_the_grouped_search_returns_top_ks_indices_ties_included(V):
    """``smallest_k`` gives ``lax.top_k(-d2, k)``'s indices exactly: the same order, ties to the
    lower index, on rows with many ties (small integers), on distinct values, with infinities,
    and on widths that are no multiple of the group."""
    from wiltfit.residual import smallest_k

    rng = np.random.default_rng(V)
    rows = [
        rng.integers(0, 6, (200, V)).astype(np.float32),  # ties everywhere
        rng.normal(size=(200, V)).astype(np.float32) * 1e5,
        np.where(rng.random((200, V)) < 0.5, np.inf, rng.integers(0, 50, (200, V))).astype(np.float32),
    ]
    for d2 in rows:
        for k in (1, 2, 4, 6):
            want = np.asarray(jax.lax.top_k(-jnp.asarray(d2), k)[1])
            got = np.asarray(jax.jit(smallest_k, static_argnums=1)(jnp.asarray(d2), k))
            np.testing.assert_array_equal(got, want)
