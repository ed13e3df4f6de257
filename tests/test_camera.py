"""Camera properties: axes and scale of the orthographic views, pinhole round trip, leaf pose."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wiltfit import WiltfitError
from wiltfit.camera import (
    PinholeCamera,
    gravity_in_leaf,
    leaf_rotation,
    project,
    side_camera,
    top_camera,
)


def test_side_view_maps_x_right_and_z_up_with_the_scale():
    cam = side_camera(20.0, (100.0, 80.0))
    uv = np.asarray(project(cam, np.array([[0.0, 0, 0], [1, 0, 0], [0, 0, 1], [0, 5, 0]])))
    np.testing.assert_allclose(uv[0], [100, 80])
    np.testing.assert_allclose(uv[1], [120, 80])  # +X is image right
    np.testing.assert_allclose(uv[2], [100, 60])  # +Z is image up (v decreases)
    np.testing.assert_allclose(uv[3], [100, 80])  # depth (+Y) is invisible


def test_top_view_maps_x_right_and_y_up_with_the_scale():
    cam = top_camera(10.0, (50.0, 50.0))
    uv = np.asarray(cam.project(np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 3]])))
    np.testing.assert_allclose(uv, [[60, 50], [50, 40], [50, 50]])


def test_orthographic_unproject_inverts_project(rng):
    for view in ("side", "top"):
        cam = (side_camera if view == "side" else top_camera)(13.0, (40.0, 70.0))
        px = rng.uniform(0, 200, (20, 2))
        np.testing.assert_allclose(np.asarray(cam.project(cam.unproject(px))), px, atol=1e-9)


def test_pinhole_recovers_its_pose_from_projected_points(rng):
    import cv2

    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    rvec = np.array([0.3, -0.2, 0.1])
    R = cv2.Rodrigues(rvec)[0]
    t = np.array([1.0, -2.0, 40.0])
    cam = PinholeCamera.from_matrices(K, R, t)
    pts = rng.uniform(-5, 5, (12, 3))
    uv = np.asarray(cam.project(pts))
    ref, _ = cv2.projectPoints(pts, rvec, t, K, None)
    np.testing.assert_allclose(uv, ref[:, 0, :], atol=1e-8)
    fitted = PinholeCamera.from_correspondences(pts, uv, K)
    np.testing.assert_allclose(np.asarray(fitted.R), R, atol=1e-6)
    np.testing.assert_allclose(np.asarray(fitted.t), t, atol=1e-5)


def test_projection_is_differentiable_and_jittable():
    cam = side_camera(20.0, (0.0, 0.0))
    f = jax.jit(lambda p: cam.project(p).sum())
    g = jax.grad(f)(jnp.ones((4, 3)))
    np.testing.assert_allclose(np.asarray(g), np.tile([20.0, 0.0, -20.0], (4, 1)))


def test_leaf_rotation_is_a_rotation_with_the_documented_axes(rng):
    for _ in range(5):
        az, inc, roll = rng.uniform(-90, 90, 3)
        R = np.asarray(leaf_rotation(az, inc, roll))
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    # inclination raises the tip; azimuth turns +X toward +Y; roll lifts the left (+Y) edge
    np.testing.assert_allclose(np.asarray(leaf_rotation(0, 30)) @ [1, 0, 0], [np.cos(np.pi / 6), 0, 0.5], atol=1e-12)
    np.testing.assert_allclose(np.asarray(leaf_rotation(90, 0)) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert (np.asarray(leaf_rotation(0, 0, 20)) @ [0, 1, 0])[2] > 0


def test_gravity_in_leaf_is_world_down_seen_from_the_leaf(rng):
    az, inc, roll = rng.uniform(-60, 60, 3)
    R = leaf_rotation(az, inc, roll)
    d = np.asarray(gravity_in_leaf(R))
    np.testing.assert_allclose(np.asarray(R) @ d, [0, 0, -1], atol=1e-12)


def test_bad_camera_input_raises_naming_the_parameter():
    with pytest.raises(WiltfitError, match="px_per_cm"):
        side_camera(-1.0, (0, 0))
    with pytest.raises(WiltfitError, match="anchor"):
        top_camera(1.0, (0, 0, 0))
    with pytest.raises(WiltfitError, match="points"):
        side_camera(1.0, (0, 0)).project(np.zeros((4, 2)))
    with pytest.raises(WiltfitError, match="K"):
        PinholeCamera.from_matrices(np.eye(2), np.eye(3), np.zeros(3))
    with pytest.raises(WiltfitError, match="view"):
        from wiltfit.camera import OrthographicCamera

        OrthographicCamera(jnp.asarray(1.0), jnp.zeros(2), view="front")
