"""Image scale and camera pose from ArUco markers (OpenCV ``cv2.aruco``).

Put a printed ArUco marker of known side length next to the leaf, in the leaf's plane:
:func:`detect_aruco_scale` measures pixels per centimetre from its corners (with an uncertainty
from how much its sides and diagonals disagree, i.e. perspective, plus the corner localisation
error), and :func:`estimate_camera` recovers a pinhole camera (intrinsics and pose) the fit can
use. :func:`render_marker_image` draws a marker into a synthetic photo with known corners, for
tests and synthetic data.

Marker frame (the world frame of :func:`estimate_camera`): origin at the marker's centre, +X to
the right of the printed marker, +Y toward its top edge, +Z out of the paper (up, for a marker
lying on a table). Corners are in OpenCV's order: top-left, top-right, bottom-right, bottom-left
of the printed marker. Pixels are ``(u, v) = (column, row)``, pixel centres on integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int, UInt8

from ._errors import WiltfitError
from .images import check_positive, load_image

__all__ = [
    "MarkerScale",
    "CameraEstimate",
    "detect_markers",
    "detect_aruco_scale",
    "estimate_camera",
    "render_marker_image",
]

# Corner localisation error assumed for sub-pixel refined ArUco corners, px (1-sigma).
CORNER_SIGMA_PX = 0.1


def _dictionary(name: str):
    import cv2

    if not isinstance(name, str) or not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise WiltfitError(
            f"dictionary must name an OpenCV ArUco dictionary such as 'DICT_4X4_50'; got {name!r}"
        )
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


@dataclass(frozen=True, eq=False)
class MarkerScale:
    """Image scale measured from ArUco markers.

    Attributes
    ----------
    px_per_cm : float
        Pixels per centimetre in the markers' plane.
    px_per_cm_std : float
        Its standard uncertainty (1-sigma), px/cm.
    corners : (k, 4, 2) float
        Detected corners of each marker used, ``(u, v)`` px, OpenCV order.
    ids : (k,) int
        Their marker ids.
    marker_length_cm : float
        The printed side length, cm.
    """

    px_per_cm: float
    px_per_cm_std: float
    corners: Float[np.ndarray, "k 4 2"]
    ids: Int[np.ndarray, " k"]
    marker_length_cm: float

    @property
    def relative_std(self) -> float:
        """``px_per_cm_std / px_per_cm``."""
        return self.px_per_cm_std / self.px_per_cm


@dataclass(frozen=True, eq=False)
class CameraEstimate:
    """A pinhole camera recovered from a marker (OpenCV convention, world = marker frame).

    Attributes
    ----------
    K : (3, 3) float
        Intrinsics, px.
    rvec, tvec : (3,) float
        Marker-to-camera rotation (Rodrigues vector) and translation (cm).
    R : (3, 3) float
        The rotation as a matrix: ``x_cam = R x_marker + tvec``.
    reprojection_error_px : float
        RMS distance between detected and reprojected corners, px.
    focal_from_marker : bool
        True if the focal length was estimated from the marker's perspective rather than
        given (``K``) or assumed (image width).
    """

    K: Float[np.ndarray, "3 3"]
    rvec: Float[np.ndarray, "3"]
    tvec: Float[np.ndarray, "3"]
    R: Float[np.ndarray, "3 3"]
    reprojection_error_px: float
    focal_from_marker: bool

    def camera(self):
        """The :class:`wiltfit.camera.PinholeCamera` (world = marker frame, cm)."""
        from .camera import PinholeCamera

        return PinholeCamera.from_matrices(self.K, self.R, self.tvec)

    @property
    def center_cm(self) -> Float[np.ndarray, "3"]:
        """Camera centre in the marker frame, cm."""
        return -self.R.T @ self.tvec


def detect_markers(
    image, *, dictionary: str = "DICT_4X4_50", marker_id: int | None = None
) -> tuple[Float[np.ndarray, "k 4 2"], Int[np.ndarray, " k"]]:
    """Detect ArUco markers with sub-pixel corner refinement.

    Returns ``(corners (k, 4, 2), ids (k,))``; raises :class:`WiltfitError` if none is found
    (or none with ``marker_id``).
    """
    import cv2

    img = load_image(image)
    d = _dictionary(dictionary)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 5
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.01
    det = cv2.aruco.ArucoDetector(d, params)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    corners, ids, _ = det.detectMarkers(gray)
    if ids is None or len(ids) == 0:
        raise WiltfitError(f"no ArUco marker of dictionary {dictionary} found in the image")
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    i = np.asarray(ids).reshape(-1).astype(np.int64)
    c = np.stack([_refine_by_edges(gray, q) for q in c])
    if marker_id is not None:
        keep = i == int(marker_id)
        if not keep.any():
            raise WiltfitError(
                f"ArUco marker id {marker_id} not found (found ids {sorted(i.tolist())})"
            )
        c, i = c[keep], i[keep]
    return c, i


def _refine_by_edges(gray: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Corners as intersections of lines fitted to the marker's four edges.

    Blur rounds a square's corners, pulling corner detectors inward, but leaves the mid-grey
    level of a straight edge where the edge is. Each edge is sampled along its middle 70 %;
    at each sample the grey profile across the edge gives the sub-pixel crossing of the level
    halfway between the black border and the white paper; a line is fitted to the crossings
    and adjacent lines are intersected. Falls back to the input corners where a fit fails.
    """
    from scipy import ndimage

    g = gray.astype(np.float64)
    side = float(np.mean(np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1)))
    reach = max(3.0, min(0.12 * side, 8.0))
    offs = np.linspace(-reach, reach, int(8 * reach) + 1)
    centre = q.mean(axis=0)
    lines = []
    for k in range(4):
        a, b = q[k], q[(k + 1) % 4]
        t = b - a
        ln = np.linalg.norm(t)
        if ln < 8:
            return q
        t /= ln
        n = np.array([-t[1], t[0]])
        if np.dot(centre - a, n) > 0:  # n points outward (to the paper)
            n = -n
        ss = np.linspace(0.15, 0.85, max(8, int(0.7 * ln / 2)))
        pts = []
        for sv in ss:
            p0 = a + sv * (b - a)
            prof_pts = p0[None] + offs[:, None] * n[None]
            prof = ndimage.map_coordinates(g, [prof_pts[:, 1], prof_pts[:, 0]], order=1, mode="nearest")
            dark, light = prof[: len(prof) // 4].mean(), prof[-len(prof) // 4 :].mean()
            if light - dark < 20:
                continue
            level = 0.5 * (dark + light)
            above = np.flatnonzero((prof[:-1] < level) & (prof[1:] >= level))
            if above.size == 0:
                continue
            j = above[np.argmin(np.abs(offs[above]))]
            fr = (level - prof[j]) / (prof[j + 1] - prof[j])
            pts.append(p0 + (offs[j] + fr * (offs[j + 1] - offs[j])) * n)
        if len(pts) < 4:
            return q
        P = np.array(pts)
        c = P.mean(axis=0)
        _, _, vt = np.linalg.svd(P - c)
        lines.append((c, vt[0]))
    out = np.empty_like(q)
    for k in range(4):
        (c1, d1), (c2, d2) = lines[(k - 1) % 4], lines[k]
        A = np.column_stack([d1, -d2])
        if abs(np.linalg.det(A)) < 1e-6:
            return q
        s1, _ = np.linalg.solve(A, c2 - c1)
        out[k] = c1 + s1 * d1
    if np.max(np.linalg.norm(out - q, axis=1)) > 0.1 * side:
        return q
    return out


def detect_aruco_scale(
    image,
    *,
    marker_length_cm: float,
    dictionary: str = "DICT_4X4_50",
    marker_id: int | None = None,
) -> MarkerScale:
    """Pixels per centimetre from ArUco markers of known side length.

    Parameters
    ----------
    image : path or (H, W, 3) uint8
        RGB photo or scan showing one or more markers in the leaf's plane.
    marker_length_cm : float
        Side of the printed marker's black square, cm.
    dictionary : str
        OpenCV dictionary name, e.g. ``"DICT_4X4_50"``.
    marker_id : int, optional
        Use only the marker with this id; default all found.

    Returns
    -------
    MarkerScale
        ``px_per_cm`` is the mean over the markers' four sides and two diagonals (divided by
        √2); ``px_per_cm_std`` combines the standard error of that mean (which grows with
        perspective foreshortening) with a 0.1 px corner localisation error.

    Raises
    ------
    WiltfitError
        Bad image, length or dictionary; no marker found.
    """
    L = check_positive(marker_length_cm, "marker_length_cm", "cm")
    corners, ids = detect_markers(image, dictionary=dictionary, marker_id=marker_id)
    meas = []
    for q in corners:
        sides = np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1)
        diags = np.linalg.norm(q[:2] - q[2:], axis=1) / np.sqrt(2.0)
        meas.append(np.concatenate([sides, diags]))
    m = np.concatenate(meas) / L
    scale = float(m.mean())
    spread = float(m.std(ddof=1) / np.sqrt(m.size)) if m.size > 1 else 0.0
    # Each length comes from two corners: sigma_len = sqrt(2) * sigma_corner; independent per
    # marker side, averaged over 4 sides per marker.
    loc = np.sqrt(2.0) * CORNER_SIGMA_PX / L / np.sqrt(4.0 * len(corners))
    return MarkerScale(
        px_per_cm=scale,
        px_per_cm_std=float(np.hypot(spread, loc)),
        corners=corners,
        ids=ids,
        marker_length_cm=L,
    )


def _marker_object_points(L: float) -> np.ndarray:
    h = L / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _focal_from_homography(Hm: np.ndarray, cx: float, cy: float) -> float | None:
    """Focal length (px) from one plane homography, square pixels and a known principal point
    (Zhang's orthogonality constraint); None when the view is too close to fronto-parallel."""
    T = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
    h = T @ Hm
    h = h / np.linalg.norm(h[:, 0])
    h1, h2 = h[:, 0], h[:, 1]
    den = h1[2] * h2[2]
    num = -(h1[0] * h2[0] + h1[1] * h2[1])
    # Second constraint: |h1| = |h2| under omega: (h1x²+h1y²-h2x²-h2y²)/f² + (h1z²-h2z²) = 0
    den2 = h1[2] ** 2 - h2[2] ** 2
    num2 = -(h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2)
    cands = []
    for n_, d_ in ((num, den), (num2, den2)):
        if abs(d_) > 1e-12 and n_ / d_ > 0:
            cands.append((abs(d_), n_ / d_))
    if not cands:
        return None
    # Weight by how well each constraint is conditioned.
    w = np.array([c[0] for c in cands])
    f2 = float(np.dot(w, [c[1] for c in cands]) / w.sum())
    f = np.sqrt(f2)
    return f if np.isfinite(f) else None


def estimate_camera(
    image,
    marker_length_cm: float,
    K: Float[np.ndarray, "3 3"] | None = None,
    *,
    dictionary: str = "DICT_4X4_50",
    marker_id: int | None = None,
) -> CameraEstimate:
    """A pinhole camera (intrinsics and pose) from one ArUco marker of known size.

    Parameters
    ----------
    image : path or (H, W, 3) uint8
        RGB photo showing the marker.
    marker_length_cm : float
        Side of the printed marker, cm.
    K : (3, 3) float, optional
        Camera intrinsics, px, if calibrated. Otherwise the principal point is taken at the
        image centre and the focal length is estimated from the marker's perspective (needs a
        marker seen at an angle; a nearly fronto-parallel marker falls back to a focal length
        of the image width, about a 53° field of view).
    dictionary : str
        OpenCV ArUco dictionary name.
    marker_id : int, optional
        Which marker to use; default the first found.

    Returns
    -------
    CameraEstimate
        World frame = marker frame (cm; +Z out of the marker). ``.camera()`` gives a
        :class:`wiltfit.camera.PinholeCamera`.
    """
    import cv2

    L = check_positive(marker_length_cm, "marker_length_cm", "cm")
    img = load_image(image)
    h, w = img.shape[:2]
    corners, ids = detect_markers(img, dictionary=dictionary, marker_id=marker_id)
    q = corners[0]
    obj = _marker_object_points(L)
    from_marker = False
    if K is None:
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        Hm, _ = cv2.findHomography(obj[:, :2], q)
        f = _focal_from_homography(Hm, cx, cy) if Hm is not None else None
        if f is None or not (0.2 * max(w, h) < f < 20.0 * max(w, h)):
            f = float(max(w, h))
        else:
            from_marker = True
        Kn = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    else:
        Kn = np.asarray(K, dtype=np.float64)
        if Kn.ndim != 2:
            raise WiltfitError(f"K must be a (3, 3) matrix; got ndim {Kn.ndim}")
        if Kn.shape != (3, 3):
            raise WiltfitError(f"K must be a (3, 3) matrix; got shape {Kn.shape}")
        if not np.all(np.isfinite(Kn)) or Kn[0, 0] <= 0 or Kn[1, 1] <= 0:
            raise WiltfitError("K must be finite with positive focal lengths K[0,0], K[1,1]")
    ok, rvec, tvec = cv2.solvePnP(obj, q, Kn, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise WiltfitError("could not estimate the camera pose from the marker")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, Kn, None)
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - q) ** 2, axis=1))))
    R = cv2.Rodrigues(rvec)[0]
    return CameraEstimate(
        K=Kn, rvec=rvec.reshape(3), tvec=tvec.reshape(3), R=R,
        reprojection_error_px=err, focal_from_marker=from_marker,
    )


def render_marker_image(
    *,
    marker_length_cm: float = 5.0,
    px_per_cm: float = 20.0,
    image_size: tuple[int, int] = (480, 640),
    center: tuple[float, float] | None = None,
    angle_deg: float = 0.0,
    perspective: float = 0.0,
    blur_sigma: float = 0.0,
    noise_std: float = 0.0,
    marker_id: int = 0,
    dictionary: str = "DICT_4X4_50",
    background: tuple[int, int, int] = (235, 235, 228),
    seed: int | None = None,
    supersample: int = 4,
    camera: tuple | None = None,
) -> tuple[UInt8[np.ndarray, "H W 3"], Float[np.ndarray, "4 2"]]:
    """Draw an ArUco marker on white paper into a synthetic photo with known corners.

    Parameters
    ----------
    marker_length_cm, px_per_cm : float
        Marker side (cm) and the scale at the marker's centre, so its side is about
        ``marker_length_cm * px_per_cm`` px.
    image_size : (H, W)
        Image size, px.
    center : (u, v), optional
        Marker centre, px; default the image centre.
    angle_deg : float
        In-plane rotation, degrees (counter-clockwise on screen).
    perspective : float
        Keystone: the top edge is shortened and the bottom lengthened by this fraction (0 = a
        fronto-parallel view).
    blur_sigma, noise_std : float
        Gaussian blur (px) and additive Gaussian noise (grey levels).
    marker_id : int
        Marker id in ``dictionary``.
    background : RGB
        Colour around the paper.
    seed : int, optional
        Noise seed.
    supersample : int
        Render at this factor and average down (anti-aliasing).
    camera : (K, rvec, tvec), optional
        Instead of ``px_per_cm``/``center``/``angle_deg``/``perspective``, image the marker
        (lying at the origin of its frame, side ``marker_length_cm``) through this pinhole
        camera: intrinsics (3, 3) px, Rodrigues rotation (3,) and translation (3,) cm.

    Returns
    -------
    image : (H, W, 3) uint8
        RGB.
    corners : (4, 2) float
        True outer corners of the marker's black square, ``(u, v)`` px, OpenCV order.
    """
    import cv2

    L = check_positive(marker_length_cm, "marker_length_cm", "cm")
    s = check_positive(px_per_cm, "px_per_cm", "px/cm")
    H, W = (int(x) for x in image_size)
    if H < 8 or W < 8:
        raise WiltfitError(f"image_size must be at least 8x8; got {image_size}")
    cu, cv_ = ((W - 1) / 2.0, (H - 1) / 2.0) if center is None else (float(center[0]), float(center[1]))
    side = L * s
    a = np.radians(angle_deg)
    # Square corners around the centre (TL, TR, BR, BL), keystone then rotation.
    half = side / 2.0
    k = float(perspective)
    local = np.array(
        [[-half * (1 - k), -half], [half * (1 - k), -half], [half * (1 + k), half], [-half * (1 + k), half]]
    )
    rot = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])  # CCW on screen (v down)
    corners = local @ rot.T + np.array([cu, cv_])
    if camera is not None:
        Kc, rv, tv = (np.asarray(x, dtype=np.float64) for x in camera)
        proj, _ = cv2.projectPoints(_marker_object_points(L), rv.reshape(3, 1), tv.reshape(3, 1), Kc, None)
        corners = proj.reshape(4, 2)
    # Marker bitmap: generateImageMarker draws the black square edge to edge.
    d = _dictionary(dictionary)
    bits = 8 * (d.markerSize + 2)
    marker = cv2.aruco.generateImageMarker(d, int(marker_id), bits)
    # White paper: the marker plus a margin of one marker side / 3 all round (quiet zone).
    m = bits // 3
    paper = np.full((bits + 2 * m, bits + 2 * m), 255, np.uint8)
    paper[m : m + bits, m : m + bits] = marker
    src_sq = np.array([[m - 0.5, m - 0.5], [m + bits - 0.5, m - 0.5], [m + bits - 0.5, m + bits - 0.5], [m - 0.5, m + bits - 0.5]])
    f = max(1, int(supersample))
    dst_hi = (corners + 0.5) * f - 0.5
    Hm = cv2.getPerspectiveTransform(src_sq.astype(np.float32), dst_hi.astype(np.float32))
    # Rendering: the paper warped onto a background; coverage from a warped all-white mask.
    paper_rgb = np.repeat(paper[:, :, None], 3, axis=2)
    hi = cv2.warpPerspective(paper_rgb, Hm, (W * f, H * f), flags=cv2.INTER_LINEAR, borderValue=0)
    cov = cv2.warpPerspective(np.full(paper.shape, 255, np.uint8), Hm, (W * f, H * f), flags=cv2.INTER_LINEAR, borderValue=0)
    bg = np.empty_like(hi)
    bg[:] = np.asarray(background, np.uint8)
    alpha = cov.astype(np.float32)[:, :, None] / np.float32(255.0)
    hi = alpha * hi.astype(np.float32) + (1 - alpha) * bg.astype(np.float32)
    img = cv2.resize(hi, (W, H), interpolation=cv2.INTER_AREA) if f > 1 else hi
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma))
    if noise_std > 0:
        rng = np.random.default_rng(seed)
        img = img + rng.normal(0.0, float(noise_std), img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), corners
