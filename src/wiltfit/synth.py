"""Synthetic photographs of wilted leaves with known ground truth.

:func:`make_case` deforms a leaf model with a random but plausible per-joint wilting ``t`` and a
random placement (azimuth, inclination), then renders

- a photo-like RGB image from an orthographic side or top view (leaf colour from the scan
  texture, Lambert shading, a noisy background, a stem and petiole, optionally an ArUco marker),
- the true silhouette mask and, with ``noise > 0``, a segmentation-like noisy mask,
- the flat top-view scan of the same leaf (what ``LeafModel.from_scan`` takes),

and records the truth (t per joint, pose, joint positions, traits) in a JSON-ready dict. The
truth of a seed does not depend on the view, so ``make_case(s, view="side")`` and
``make_case(s, view="top")`` are two photos of the same wilted leaf.

Rendering is NumPy/OpenCV (painter's algorithm over the mesh triangles at 4x supersampling),
outside traced code. Conventions: cm, degrees, +Z up; images RGB uint8, pixels ``(u, v)``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from jaxtyping import Bool, Float, UInt8

from ._errors import WiltfitError

__all__ = ["SynthCase", "make_case", "make_series", "random_truth", "render_view", "render_scan", "save_case"]

_SS = 4  # supersampling factor of the rasteriser
_VIEWS = ("side", "top")
_LEAF_RGB = np.array([62.0, 138.0, 52.0])
_VEIN_RGB = np.array([150.0, 190.0, 110.0])


@dataclass(frozen=True, eq=False)
class SynthCase:
    """One synthetic photo of a wilted leaf, its flat scan and the ground truth.

    Attributes
    ----------
    photo : (H, W, 3) uint8
        RGB photo-like image.
    mask : (H, W) bool
        True silhouette of the leaf in ``photo`` (without the stem).
    noisy_mask : (H, W) bool
        ``mask`` with segmentation-like errors of about ``noise`` px (equal to ``mask`` when
        ``noise == 0``).
    scan : (Hs, Ws, 3) uint8
        Flat top-view RGB scan of the same leaf on a white background.
    scan_mask : (Hs, Ws) bool
        True silhouette in ``scan``.
    px_per_cm : float
        Scale of ``photo``, px/cm.
    scan_px_per_cm : float
        Scale of ``scan``, px/cm.
    base_px : (2,) float
        Pixel ``(u, v)`` of the leaf base in ``photo``.
    scan_base_px, scan_tip_px : (2,) float
        Pixels of the leaf base and tip in ``scan``.
    view : {"side", "top"}
        The orthographic view of ``photo``.
    camera : OrthographicCamera
        The camera that rendered ``photo`` (world origin = leaf base).
    truth : dict
        JSON-ready ground truth: ``t`` (per joint), ``pose`` (``azimuth_deg``,
        ``inclination_deg``, ``roll_deg``), ``joints_world`` (n, 3) cm, ``traits``,
        ``length_cm``, ``preset``, ``seed``, ``view``, ``px_per_cm``, ``base_px``, ``noise``
        and, with a marker, ``marker``.
    model : LeafModel
        The leaf model that was deformed (rest mesh, skeleton).
    """

    photo: UInt8[np.ndarray, "H W 3"]
    mask: Bool[np.ndarray, "H W"]
    noisy_mask: Bool[np.ndarray, "H W"]
    scan: UInt8[np.ndarray, "Hs Ws 3"]
    scan_mask: Bool[np.ndarray, "Hs Ws"]
    px_per_cm: float
    scan_px_per_cm: float
    base_px: Float[np.ndarray, "2"]
    scan_base_px: Float[np.ndarray, "2"]
    scan_tip_px: Float[np.ndarray, "2"]
    view: str
    camera: Any
    truth: dict
    model: Any = field(repr=False)


# ----------------------------------------------------------------------------------------------
# ground truth


def random_truth(model, rng: np.random.Generator) -> dict:
    """A random, plausible wilting state of ``model``: per-joint t and a placement.

    t grows from the base toward the tips (``t_i = a + b s_i^p`` with ``s_i`` the joint's rest
    distance from the base over the leaf length, plus a little per-joint jitter), scaled by the
    number of bones on the midvein so that leaves of any joint count wilt alike: for the
    cucumber preset the base→tip chord ends about -5..40° below the horizontal and the
    projected area at 80–100 % of the flat leaf. The leaf is inclined 0–30° up at its base and
    turned -25..25° in azimuth, with no roll.

    Returns
    -------
    dict
        ``{"t": (n,) float array, "azimuth_deg", "inclination_deg", "roll_deg"}``.
    """
    rest = np.asarray(model.rest, dtype=float)
    n = rest.shape[0]
    L = float(model.length_cm)
    s = np.clip(np.linalg.norm(rest[:, :2], axis=1) / L, 0.0, 1.0)
    m = max(int(len(model.skeleton.vein_joints(0))) - 1, 1)
    a = rng.uniform(0.0, 0.02)
    b = rng.uniform(1.5, 5.0) / m
    p = rng.uniform(0.8, 2.0)
    t = np.clip(a + b * s**p + rng.normal(0.0, 0.1 * b, n), 0.0, 0.95)
    t[0] = 0.0
    return {
        "t": t,
        "azimuth_deg": float(rng.uniform(-25.0, 25.0)),
        "inclination_deg": float(rng.uniform(0.0, 30.0)),
        "roll_deg": 0.0,
    }


def _world_geometry(model, t, azimuth_deg, inclination_deg, roll_deg):
    """Deformed vertices and joints in the world frame (leaf base at the origin)."""
    import jax.numpy as jnp

    from .camera import gravity_in_leaf, leaf_rotation
    from .kinematics import pose

    R = np.asarray(leaf_rotation(azimuth_deg, inclination_deg, roll_deg))
    down = np.asarray(gravity_in_leaf(R))
    tj = jnp.asarray(t, dtype=float)
    verts = np.asarray(model.deform_vertices(tj, down=jnp.asarray(down)))
    if hasattr(model, "pose"):
        P, _ = model.pose(tj, down=jnp.asarray(down))
    else:
        P, _ = pose(np.asarray(model.rest, dtype=float), np.asarray(model.parent), tj, down=jnp.asarray(down))
    return verts @ R.T, np.asarray(P) @ R.T, R


# ----------------------------------------------------------------------------------------------
# rasterising


def _face_colours(model, scan_rgb: np.ndarray, scan_cam) -> np.ndarray:
    """Per-face colour: the (median-filtered, so veins do not tint whole faces) scan under
    each face's rest centroid."""
    import cv2

    scan_rgb = cv2.medianBlur(scan_rgb, 5)
    rest_v = np.asarray(model.mesh.vertices, dtype=float)
    faces = np.asarray(model.mesh.faces)
    cen = rest_v[faces].mean(axis=1)
    uv = np.asarray(scan_cam.project(cen))
    h, w = scan_rgb.shape[:2]
    u = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    return scan_rgb[v, u].astype(float)


def _raster(shape, tris_px, colours, order):
    """Fill triangles (k, 3, 2) px in ``order`` at supersampling; return (rgb float, coverage)."""
    import cv2

    H, W = shape
    canvas = np.zeros((H * _SS, W * _SS, 3), np.float32)
    cover = np.zeros((H * _SS, W * _SS), np.uint8)
    # Pixel centres sit at integer (u, v); at _SS x the centre of sub-pixel j is (j + 0.5)/_SS - 0.5.
    pts = np.round(((tris_px + 0.5) * _SS - 0.5) * 16).astype(np.int32)
    for f in order:
        c = tuple(float(x) for x in colours[f])
        cv2.fillPoly(canvas, [pts[f]], c, lineType=cv2.LINE_8, shift=4)
        cv2.fillPoly(cover, [pts[f]], 1, lineType=cv2.LINE_8, shift=4)
    rgb = cv2.resize(canvas, (W, H), interpolation=cv2.INTER_AREA)
    cov = cv2.resize(cover.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    return rgb, cov


def _background(rng, shape, *, light: bool) -> np.ndarray:
    """A smooth random backdrop with pixel noise, float RGB."""
    import cv2

    H, W = shape
    if light:
        base = rng.uniform(230, 250) + rng.normal(0, 2, 3)
        low_amp, pix = 4.0, 0.6
    else:
        # A grey-beige or bluish backdrop, never greener than it is red or blue: a backdrop
        # cabinet or wall, not foliage.
        g = rng.uniform(150, 205)
        base = g + np.array([rng.uniform(0, 12), rng.uniform(-10, -2), rng.uniform(-15, 12)])
        low_amp, pix = 18.0, 5.0
    # Mostly grey low-frequency variation with a little tint: a backdrop, not foliage.
    low = rng.normal(0, 1, (4, 4, 1)) + 0.15 * rng.normal(0, 1, (4, 4, 3)) * np.array([1.0, 0.0, 1.0])
    low = cv2.resize(low.astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    img = base[None, None, :] + low_amp * low + rng.normal(0, pix, (H, W, 3))
    return img


def _composite(bg, rgb, cov, rng, pix_noise):
    img = bg * (1 - cov[..., None]) + rgb * cov[..., None]
    img = img + rng.normal(0, pix_noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def render_scan(model, *, px_per_cm: float = 20.0, seed: int = 0, margin_cm: float = 1.0):
    """Flat top-view RGB scan of ``model``'s rest leaf on a white background.

    The leaf lies as in its frame (base on the left, midvein toward image right, +Y up), the
    veins drawn lighter than the blade.

    Returns
    -------
    scan : (Hs, Ws, 3) uint8
    mask : (Hs, Ws) bool
    camera : OrthographicCamera
        Top camera of the scan (``camera.anchor`` is the base pixel).
    """
    import cv2

    from .camera import top_camera

    rng = np.random.default_rng([int(seed), 7])
    v = np.asarray(model.mesh.vertices, dtype=float)
    faces = np.asarray(model.mesh.faces)
    lo, hi = v[:, :2].min(0) - margin_cm, v[:, :2].max(0) + margin_cm
    W = int(np.ceil((hi[0] - lo[0]) * px_per_cm))
    H = int(np.ceil((hi[1] - lo[1]) * px_per_cm))
    cam = top_camera(px_per_cm, np.array([-lo[0] * px_per_cm, hi[1] * px_per_cm]))
    uv = np.asarray(cam.project(v))
    blade = _LEAF_RGB * rng.uniform(0.9, 1.1, 3)
    rgb, cov = _raster((H, W), uv[faces], np.tile(blade, (len(faces), 1)), range(len(faces)))
    # Veins: the skeleton's bones, lighter, thicker for the midvein.
    skel = model.skeleton
    P = np.asarray(cam.project(np.asarray(skel.rest, dtype=float)))
    vein_layer = np.zeros((H, W), np.float32)
    for i in range(1, skel.n_joints):
        j = int(skel.parent[i])
        width = 2 if skel.vein[i] == 0 else 1
        a = tuple(np.round(P[j] * 16).astype(int))
        b = tuple(np.round(P[i] * 16).astype(int))
        cv2.line(vein_layer, a, b, 1.0, width, cv2.LINE_AA, shift=4)
    vein_layer = vein_layer * cov
    rgb = rgb * (1 - 0.7 * vein_layer[..., None]) + 0.7 * vein_layer[..., None] * _VEIN_RGB * cov[..., None]
    bg = _background(rng, (H, W), light=True)
    img = _composite(bg, rgb, cov, rng, 0.6)
    return img, cov >= 0.5, cam


def render_view(
    model,
    vertices_world: Float[np.ndarray, "V 3"],
    camera,
    shape: tuple[int, int],
    *,
    face_rgb: Float[np.ndarray, "F 3"] | None = None,
    rng: np.random.Generator | None = None,
    stem: bool = True,
    marker: dict | None = None,
    pix_noise: float = 3.0,
):
    """Render deformed leaf vertices (world, cm) through an orthographic camera.

    Parameters
    ----------
    model : LeafModel
        Gives the triangles (``model.mesh.faces``).
    vertices_world : (V, 3) float
        Deformed vertices in the world frame, cm (+Z up, base at the origin).
    camera : OrthographicCamera
        Side or top view.
    shape : (H, W)
        Image size, px.
    face_rgb : (F, 3) float, optional
        Colour of each face before shading; default a uniform leaf green.
    stem : bool
        Draw a petiole and stem below the base (not part of the mask).
    marker : dict, optional
        ``{"id", "size_px", "corner_px"}``: paste an ArUco DICT_4X4_50 marker with its top-left
        corner at ``corner_px``.

    Returns
    -------
    photo : (H, W, 3) uint8
    mask : (H, W) bool
    """
    import cv2

    rng = np.random.default_rng(0) if rng is None else rng
    H, W = shape
    faces = np.asarray(model.mesh.faces)
    v = np.asarray(vertices_world, dtype=float)
    uv = np.asarray(camera.project(v))
    tri = v[faces]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    toward_cam = -np.asarray(camera.depth_axis)
    light = toward_cam + np.array([0.3, 0.2, 0.9])
    light /= np.linalg.norm(light)
    shade = 0.45 + 0.55 * np.abs(nrm @ light)
    if face_rgb is None:
        face_rgb = np.tile(_LEAF_RGB, (len(faces), 1))
    colours = face_rgb * shade[:, None]
    depth = tri.mean(axis=1) @ np.asarray(camera.depth_axis)
    order = np.argsort(-depth)  # far faces first, near faces paint over them
    rgb, cov = _raster((H, W), uv[faces], colours, order)

    bg = _background(rng, (H, W), light=False)
    s = float(camera.px_per_cm)
    base = np.asarray(camera.anchor, dtype=float)
    if stem:
        stem_rgb = np.array([125.0, 96.0, 68.0]) * rng.uniform(0.92, 1.08, 3)  # a woody brown
        width = max(int(round(0.25 * s)), 2)
        if camera.view == "side":
            node = base + np.array([-1.2 * s, 1.0 * s])
            ends = [(base, node), (np.array([node[0], -10.0]), np.array([node[0], H + 10.0]))]
        else:
            node = base + np.array([-1.5 * s, 0.0])
            ends = [(base, node)]
        layer = np.zeros((H, W), np.float32)
        for a, b in ends:
            cv2.line(
                layer, tuple(np.round(a * 16).astype(int)), tuple(np.round(b * 16).astype(int)),
                1.0, width, cv2.LINE_AA, shift=4,
            )
        bg = bg * (1 - layer[..., None]) + layer[..., None] * stem_rgb
    if marker is not None:
        d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        size = int(marker["size_px"])
        quiet = max(size // 6, 2)  # one cell of white around the marker
        tile = np.full((size + 2 * quiet,) * 2, 255, np.uint8)
        tile[quiet:quiet + size, quiet:quiet + size] = cv2.aruco.generateImageMarker(d, int(marker["id"]), size)
        # A little optical blur, as in a real photo (hard 0/255 steps plus noise also defeat the
        # detector's contour stage).
        tile = cv2.GaussianBlur(tile.astype(np.float32), (0, 0), 0.7)
        u0, v0 = int(marker["corner_px"][0]) - quiet, int(marker["corner_px"][1]) - quiet
        bg[v0:v0 + tile.shape[0], u0:u0 + tile.shape[1]] = tile[..., None]
    photo = _composite(bg, rgb, cov, rng, pix_noise)
    return photo, cov >= 0.5


def _noisy_mask(mask: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    """Segmentation-like errors: the boundary moved by a smooth random field of ~``noise`` px,
    plus a few small specks and holes near it; the largest component kept."""
    import cv2
    from scipy import ndimage

    if noise <= 0:
        return mask.copy()
    m8 = mask.astype(np.uint8)
    inside = cv2.distanceTransform(m8, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform(1 - m8, cv2.DIST_L2, 5)
    sdf = outside - inside  # negative inside
    H, W = mask.shape
    field = ndimage.gaussian_filter(rng.normal(0, 1, (H, W)), sigma=4.0)
    field *= noise / max(float(field.std()), 1e-12)
    speck = ndimage.gaussian_filter(rng.normal(0, 1, (H, W)), sigma=0.7)
    speck = (np.abs(speck) > 3.5 * speck.std()) & (np.abs(sdf) < 2 * noise + 2)
    out = (sdf + field) < 0
    out ^= speck
    lab, k = ndimage.label(out)
    if k > 1:
        sizes = ndimage.sum(out, lab, index=np.arange(1, k + 1))
        out = lab == (1 + int(np.argmax(sizes)))
    return out


# ----------------------------------------------------------------------------------------------
# public entry point


@functools.lru_cache(maxsize=8)
def _preset_model(preset: str, length_cm: float):
    # Building a model triangulates and binds; many cases share one.
    from .model import LeafModel

    return LeafModel.from_preset(preset, length_cm=length_cm)


def make_case(
    seed: int,
    *,
    preset: str = "cucumber",
    view: str = "side",
    noise: float = 0.0,
    length_cm: float = 10.0,
    model=None,
    image_size: tuple[int, int] = (200, 160),
    px_per_cm: float | None = None,
    scan_px_per_cm: float = 20.0,
    marker: bool = False,
    marker_cm: float = 3.0,
    stem: bool = True,
    truth: dict | None = None,
) -> SynthCase:
    """Render one synthetic case: a wilted leaf photographed from the side or the top.

    Parameters
    ----------
    seed : int
        Seeds the wilting state, the placement and the image noise. The truth of a seed is the
        same for every view.
    preset : {"cucumber", "watermelon"}
        Leaf preset of ``LeafModel.from_preset`` (ignored when ``model`` is given).
    view : {"side", "top"}
        Orthographic view of the photo (side: image right +X, up +Z; top: right +X, up +Y).
    noise : float
        Segmentation noise of ``noisy_mask`` in px (boundary displacement); also adds image
        noise to ``photo``. 0 gives ``noisy_mask == mask``.
    length_cm : float
        Leaf length (base to tip), cm.
    model : LeafModel, optional
        Leaf to deform instead of the preset.
    image_size : (W, H)
        Photo size, px.
    px_per_cm : float, optional
        Photo scale; default: the largest scale (in steps of 1/4 px/cm) that fits both views of
        this wilted leaf in the image with a margin, so side and top photos of a seed share it
        (with the same ``marker`` flag: a marker needs room).
    scan_px_per_cm : float
        Scale of the flat scan, px/cm.
    marker : bool
        Paste an ArUco DICT_4X4_50 marker (id 0) of side ``marker_cm`` into a free corner.
    stem : bool
        Draw a stem and petiole at the base.
    truth : dict, optional
        Use this state (``t``, ``azimuth_deg``, ``inclination_deg``, ``roll_deg``) instead of a
        random one (e.g. a time series of one leaf).

    Returns
    -------
    SynthCase

    Raises
    ------
    WiltfitError
        On an unknown view, negative noise, a bad image size or a leaf that does not fit.
    """
    if view not in _VIEWS:
        raise WiltfitError(f"view must be one of {_VIEWS}; got {view!r}")
    noise = float(noise)
    if not np.isfinite(noise) or noise < 0:
        raise WiltfitError(f"noise must be a non-negative number of pixels; got {noise!r}")
    size = np.asarray(image_size)
    if size.shape != (2,) or not np.all(size >= 32):
        raise WiltfitError(f"image_size must be (W, H) with both >= 32 px; got {image_size!r}")
    W, H = int(size[0]), int(size[1])
    if not (np.isfinite(length_cm) and length_cm > 0):
        raise WiltfitError(f"length_cm must be a positive number; got {length_cm!r}")
    label = preset
    if model is None:
        model = _preset_model(preset, float(length_cm))
    else:
        outline = getattr(model, "outline", None)
        label = getattr(outline, "name", None) or getattr(model, "name", "leaf")
    rng = np.random.default_rng(int(seed))
    state = random_truth(model, rng) if truth is None else dict(truth)
    t = np.asarray(state["t"], dtype=float)
    if t.shape != (np.asarray(model.rest).shape[0],):
        raise WiltfitError(f"truth t must have shape ({np.asarray(model.rest).shape[0]},); got {t.shape}")
    az, inc = float(state["azimuth_deg"]), float(state["inclination_deg"])
    roll = float(state.get("roll_deg", 0.0))
    verts_w, joints_w, R = _world_geometry(model, t, az, inc, roll)
    # Offsets drawn after the state so they do not shift it; same draw for every view.
    place = rng.uniform(-1.0, 1.0, 2)
    img_rng = np.random.default_rng([int(seed), 1 + _VIEWS.index(view)])

    from .camera import side_camera, top_camera

    # Extent in cm of both views, so a default scale is shared by the side and top photos.
    ext_side = np.ptp(verts_w[:, [0, 2]], axis=0)
    ext_top = np.ptp(verts_w[:, [0, 1]], axis=0)
    # Room for a marker (and its clearance from the border, which ArUco detection needs).
    marker_room = (marker_cm * 1.3 + 2.5) if marker else 0.0
    if px_per_cm is None:
        need = np.maximum(ext_side, ext_top) + 2.0 + marker_room
        px_per_cm = float(np.floor(min(0.85 * W / need[0], 0.85 * H / need[1]) * 4) / 4)
    s = float(px_per_cm)
    if not (np.isfinite(s) and s > 0):
        raise WiltfitError(f"px_per_cm must be a positive number; got {px_per_cm!r}")
    axes = [0, 2] if view == "side" else [0, 1]
    lo, hi = verts_w[:, axes].min(0), verts_w[:, axes].max(0)
    # Leaf box in px relative to the base pixel: u in [lo_x s, hi_x s], v in [-hi_up s, -lo_up s].
    box_u = np.array([lo[0], hi[0]]) * s
    box_v = np.array([-hi[1], -lo[1]]) * s
    margin = 0.6 * s
    room_u = W - (box_u[1] - box_u[0]) - 2 * margin - marker_room * s
    room_v = H - (box_v[1] - box_v[0]) - 2 * margin
    if room_u < 0 or room_v < 0:
        raise WiltfitError(
            f"the leaf ({(box_u[1] - box_u[0]):.0f} x {(box_v[1] - box_v[0]):.0f} px) does not fit "
            f"image_size {W}x{H} at px_per_cm={s}; use a larger image or a smaller scale"
        )
    base_u = margin + marker_room * s - box_u[0] + room_u * (0.5 + 0.4 * place[0])
    base_v = margin - box_v[0] + room_v * (0.5 + 0.4 * place[1])
    base_px = np.array([base_u, base_v])
    cam = (side_camera if view == "side" else top_camera)(s, base_px)

    scan, scan_mask, scan_cam = render_scan(model, px_per_cm=scan_px_per_cm, seed=seed)
    face_rgb = _face_colours(model, scan, scan_cam)
    mk = None
    if marker:
        # Whole pixels per marker cell (4x4 bits + border = 6 cells) keep it crisp and detectable;
        # the truth records the size actually drawn.
        msize = 6 * max(int(round(marker_cm * s / 6)), 4)
        # ArUco detection ignores candidates near the image border: keep clear of it.
        pad = max(msize // 6, 2) + max(int(0.8 * s), 14)
        mk = {"id": 0, "size_px": msize, "corner_px": (pad, H - msize - pad)}
    photo, mask = render_view(
        model, verts_w, cam, (H, W), face_rgb=face_rgb, rng=img_rng, stem=stem, marker=mk,
        pix_noise=3.0 + noise,
    )
    if not mask.any():
        raise WiltfitError("the rendered leaf covers no pixel; check px_per_cm and image_size")
    noisy = _noisy_mask(mask, noise, np.random.default_rng([int(seed), 11 + _VIEWS.index(view)]))

    from .traits import leaf_traits

    traits = leaf_traits(verts_w, model, joints=joints_w).as_dict()
    truth_out = {
        "seed": int(seed),
        "preset": label,
        "length_cm": float(model.length_cm),
        "view": view,
        "px_per_cm": s,
        "base_px": [float(base_px[0]), float(base_px[1])],
        "noise": noise,
        "t": [float(x) for x in t],
        "pose": {"azimuth_deg": az, "inclination_deg": inc, "roll_deg": roll},
        "joints_world": np.asarray(joints_w).round(6).tolist(),
        "traits": traits,
        "scan_px_per_cm": float(scan_px_per_cm),
        "scan_base_px": [float(x) for x in np.asarray(scan_cam.anchor)],
        "scan_tip_px": [float(x) for x in np.asarray(scan_cam.project(np.array([[model.length_cm, 0.0, 0.0]])))[0]],
    }
    if mk is not None:
        q = mk["corner_px"]
        m = mk["size_px"]
        truth_out["marker"] = {
            "dictionary": "DICT_4X4_50",
            "id": 0,
            "size_cm": float(m / s),
            # Outer corners (pixel edges, so half a pixel before the first marker pixel's centre),
            # in ArUco's order: top-left, top-right, bottom-right, bottom-left.
            "corners_px": [
                [q[0] - 0.5, q[1] - 0.5],
                [q[0] + m - 0.5, q[1] - 0.5],
                [q[0] + m - 0.5, q[1] + m - 0.5],
                [q[0] - 0.5, q[1] + m - 0.5],
            ],
        }
    return SynthCase(
        photo=photo,
        mask=mask,
        noisy_mask=noisy,
        scan=scan,
        scan_mask=scan_mask,
        px_per_cm=s,
        scan_px_per_cm=float(scan_px_per_cm),
        base_px=base_px,
        scan_base_px=np.asarray(truth_out["scan_base_px"]),
        scan_tip_px=np.asarray(truth_out["scan_tip_px"]),
        view=view,
        camera=cam,
        truth=truth_out,
        model=model,
    )


def make_series(seed: int, *, frames: int = 5, view: str = "side", **kw) -> list[SynthCase]:
    """A time series of one wilting leaf: the state of ``make_case(seed)`` reached step by step.

    Frame ``k`` (0-based) has ``t = t_final * (k + 1) / frames`` with the same placement (pose)
    and the same photo scale throughout (that of the last, most wilted frame, unless
    ``px_per_cm`` is given). Other keyword arguments go to :func:`make_case`.

    Returns
    -------
    list of SynthCase
        In time order; each ``truth`` also has ``frame`` and ``frames``.
    """
    if int(frames) < 1:
        raise WiltfitError(f"frames must be at least 1; got {frames!r}")
    model = kw.pop("model", None)
    if model is None:
        model = _preset_model(kw.pop("preset", "cucumber"), float(kw.pop("length_cm", 10.0)))
    final = random_truth(model, np.random.default_rng(int(seed)))
    last = make_case(seed, view=view, model=model, truth=final, **kw)
    kw["px_per_cm"] = last.px_per_cm
    out = []
    for k in range(int(frames)):
        state = dict(final, t=np.asarray(final["t"]) * (k + 1) / int(frames))
        c = last if k == int(frames) - 1 else make_case(seed, view=view, model=model, truth=state, **kw)
        c.truth.update(frame=k, frames=int(frames))
        out.append(c)
    return out


def save_case(case: SynthCase, directory, *, mask: bool = True) -> None:
    """Write ``photo.png``, ``scan.png``, ``truth.json`` (and ``mask.png``) into ``directory``.

    Files are written to temporary names and renamed into place.
    """
    import json
    import os
    from pathlib import Path

    import cv2

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)

    def _png(name, img):
        tmp = d / f".{name}.tmp.png"
        arr = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(tmp), arr, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
            raise WiltfitError(f"could not write {d / name}")
        os.replace(tmp, d / name)

    _png("photo.png", case.photo)
    _png("scan.png", case.scan)
    if mask:
        _png("mask.png", case.mask.astype(np.uint8) * 255)
    tmp = d / ".truth.json.tmp"
    tmp.write_text(json.dumps(case.truth, indent=1) + "\n")
    os.replace(tmp, d / "truth.json")
