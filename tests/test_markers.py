"""ArUco markers: scale within 1 % on rendered photos, camera pose, bad input."""

import cv2
import numpy as np
import pytest

from wiltfit import WiltfitError
from wiltfit.markers import detect_aruco_scale, estimate_camera, render_marker_image

RENDERS = {
    "fronto": dict(),
    "rotated_blurred": dict(angle_deg=23.0, blur_sigma=1.2, noise_std=4.0, seed=1),
    "small_strong_blur": dict(angle_deg=-40.0, blur_sigma=1.4, noise_std=5.0, seed=2, px_per_cm=12.0, marker_length_cm=4.0),
    "keystone": dict(angle_deg=8.0, perspective=0.04, blur_sigma=1.0, noise_std=3.0, seed=3, px_per_cm=18.0),
}


@pytest.mark.parametrize("case", sorted(RENDERS))
def test_scale_from_a_rendered_marker_is_within_one_percent(case):
    kw = RENDERS[case]
    img, corners = render_marker_image(image_size=(300, 400), **kw)
    true = kw.get("px_per_cm", 20.0)
    ms = detect_aruco_scale(img, marker_length_cm=kw.get("marker_length_cm", 5.0))
    assert abs(ms.px_per_cm / true - 1.0) < 0.01
    assert np.max(np.linalg.norm(ms.corners[0] - corners, axis=1)) < 0.5
    assert ms.ids.tolist() == [0]
    # the stated uncertainty is honest: the true error is within three of it (or tiny)
    assert abs(ms.px_per_cm - true) <= max(3 * ms.px_per_cm_std, 0.002 * true)


def test_uncertainty_grows_with_perspective():
    size = (300, 400)
    flat = detect_aruco_scale(render_marker_image(image_size=size)[0], marker_length_cm=5.0)
    tilted = detect_aruco_scale(render_marker_image(image_size=size, perspective=0.08)[0], marker_length_cm=5.0)
    assert tilted.px_per_cm_std > 5 * flat.px_per_cm_std


def _tilted_camera():
    K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
    # looking down at a marker on a table: marker +Z toward the camera, tilted by ~30 degrees
    R = cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([0.5, -0.2, 0.1]))[0]
    return K, cv2.Rodrigues(R)[0].ravel(), np.array([1.0, -0.5, 30.0])


def test_camera_pose_from_a_marker_with_known_intrinsics():
    K, rv, tv = _tilted_camera()
    img, corners = render_marker_image(marker_length_cm=6.0, camera=(K, rv, tv), blur_sigma=0.8, noise_std=2, seed=4)
    est = estimate_camera(img, 6.0, K=K)
    assert np.linalg.norm(est.tvec - tv) < 0.01 * np.linalg.norm(tv)
    R_true = cv2.Rodrigues(rv)[0]
    angle = np.degrees(np.arccos(np.clip((np.trace(est.R.T @ R_true) - 1) / 2, -1, 1)))
    assert angle < 0.5
    assert est.reprojection_error_px < 0.5
    cam = est.camera()
    assert np.allclose(np.asarray(cam.project(np.zeros((1, 3))))[0], cv2.projectPoints(np.zeros((1, 3)), rv, tv, K, None)[0].ravel(), atol=0.5)


def test_focal_length_is_estimated_from_a_tilted_marker():
    K, rv, tv = _tilted_camera()
    img, _ = render_marker_image(marker_length_cm=6.0, camera=(K, rv, tv), blur_sigma=0.8, noise_std=2, seed=5)
    est = estimate_camera(img, 6.0)
    assert est.focal_from_marker
    assert abs(est.K[0, 0] / 800.0 - 1) < 0.05
    assert np.linalg.norm(est.tvec - tv) < 0.05 * np.linalg.norm(tv)


def test_marker_errors_are_reported():
    blank = np.full((100, 120, 3), 240, np.uint8)
    with pytest.raises(WiltfitError, match="no ArUco marker"):
        detect_aruco_scale(blank, marker_length_cm=5.0)
    img, _ = render_marker_image(marker_id=7)
    with pytest.raises(WiltfitError, match="id 3 not found.*7"):
        detect_aruco_scale(img, marker_length_cm=5.0, marker_id=3)
    with pytest.raises(WiltfitError, match="marker_length_cm"):
        detect_aruco_scale(img, marker_length_cm=0.0)
    with pytest.raises(WiltfitError, match="dictionary"):
        detect_aruco_scale(img, marker_length_cm=5.0, dictionary="DICT_9X9_1")
    with pytest.raises(WiltfitError, match="K must"):
        estimate_camera(img, 5.0, K=np.eye(2))
