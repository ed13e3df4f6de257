"""Segmentation: which pixels of a photo or scan are leaf (or plant), and which are background.

The default (``method="auto"``) thresholds a chromatic greenness index — Lab chroma within the
green hue range divided by lightness, so a pale green tint on a bright cabinet backdrop scores low
while a dark green leaf in shadow still scores high — with Otsu's method and a floor. Where the
image border is a uniform backdrop (paper, cloth, a painted board), pixels far in colour from that
backdrop are added, which recovers glossy highlights, lesions and non-green tissue. Grey cast
shadows, white or black pots, blue carriers and black cabinet frames have no green chroma and are
left out. The mask is then cleaned up (opening, small specks removed, holes filled) and one
component (or all of them) is kept. Optional GrabCut refinement (OpenCV) snaps the boundary to
colour edges.

All functions take ``(H, W, 3)`` uint8 RGB images and return ``(H, W)`` bool masks; pixel
``(u, v) = (column, row)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from jaxtyping import Bool, Float, UInt8

from ._errors import WiltfitError
from .images import check_pixel, finite_vector, load_image

__all__ = [
    "segment_leaf",
    "segment_components",
    "green_index",
    "excess_green",
    "background_distance",
    "METHODS",
]

METHODS = ("auto", "green", "exg", "lab", "background")

# Floors under the Otsu thresholds: an image with no plant in it must give an (almost) empty mask,
# not the greener half of the backdrop. Values are in the units of each index.
_FLOOR = {"green": 12.0, "exg": 0.06, "lab": 6.0, "background": 18.0}
# A border ring counts as a uniform backdrop if its colours spread less than this (Lab ΔE, the
# of the distance to their median).
_UNIFORM_BORDER_DE = 22.0
# On a uniform backdrop, off-backdrop pixels touching green tissue are added to the greenness
# mask unless they would grow it by more than this fraction.
_MAX_BACKGROUND_GAIN = 0.15
# Holes up to this fraction of their component's (filled) area are filled.
_MAX_HOLE_FRACTION = 0.1


def _lab(image: np.ndarray) -> np.ndarray:
    from skimage.color import rgb2lab

    return rgb2lab(image)


def green_index(image: UInt8[np.ndarray, "H W 3"]) -> Float[np.ndarray, "H W"]:
    """Chromatic greenness: Lab chroma in the green hue range per unit lightness (×100).

    Hues between about 95° and 200° (yellow-green through green to cyan-green) count fully,
    fading to zero over 20° on either side; the chroma is divided by ``L* + 15`` so that a faint
    green cast on a bright backdrop scores far below a leaf of the same hue. Grey, white, black,
    blue, brown and red pixels score 0. Typical values: backdrops 0–10, leaves 20–120.
    """
    image = load_image(image)
    lab = _lab(image)
    L, a, b = lab[..., 0], lab[..., 1], lab[..., 2]
    chroma = np.hypot(a, b)
    hue = np.degrees(np.arctan2(b, a)) % 360.0
    weight = np.clip(np.minimum((hue - 75.0) / 20.0, (220.0 - hue) / 20.0), 0.0, 1.0)
    return 100.0 * chroma * weight / (L + 15.0)


def excess_green(image: UInt8[np.ndarray, "H W 3"]) -> Float[np.ndarray, "H W"]:
    """The excess-green index ``2g - r - b`` on chromatic coordinates (r = R / (R + G + B), …).

    Pixels darker than about 10 % grey get 0: their chromaticity is noise.
    """
    image = load_image(image)
    rgb = image.astype(np.float64)
    s = rgb.sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        exg = (2.0 * rgb[..., 1] - rgb[..., 0] - rgb[..., 2]) / s
    return np.where(s > 75.0, exg, 0.0)


def _border_ring(h: int, w: int) -> np.ndarray:
    k = max(2, round(0.02 * min(h, w)))
    ring = np.zeros((h, w), bool)
    ring[:k] = ring[-k:] = True
    ring[:, :k] = ring[:, -k:] = True
    return ring


def background_distance(
    image: UInt8[np.ndarray, "H W 3"], background=None
) -> tuple[Float[np.ndarray, "H W"], float]:
    """Colour distance (CIE76 ΔE in Lab) of every pixel from the background colour.

    Parameters
    ----------
    image : (H, W, 3) uint8
        RGB image.
    background : (3,) uint8-like, optional
        The backdrop's RGB colour. Default: the median colour of a thin ring along the image
        border.

    Returns
    -------
    distance : (H, W) float
        ΔE of each pixel from the backdrop colour.
    spread : float
        75th percentile of the border ring's ΔE from the backdrop colour: small (< ~12) for a
        uniform backdrop, large where the border holds several materials.
    """
    image = load_image(image)
    lab = _lab(image)
    ring = _border_ring(*image.shape[:2])
    if background is None:
        ref = np.median(lab[ring], axis=0)
    else:
        bg = np.asarray(background)
        if bg.ndim != 1:
            raise WiltfitError(f"background must be an RGB triple; got ndim {bg.ndim}")
        if bg.shape != (3,):
            raise WiltfitError(f"background must be an RGB triple; got shape {bg.shape}")
        if not np.issubdtype(bg.dtype, np.number) or np.any(bg < 0) or np.any(bg > 255):
            raise WiltfitError(f"background must be an RGB triple of values 0..255; got {bg}")
        ref = _lab(np.asarray(bg, np.uint8).reshape(1, 1, 3))[0, 0]
    dist = np.linalg.norm(lab - ref, axis=2)
    spread = float(np.percentile(dist[ring], 75))
    return dist, spread


def _otsu(values: np.ndarray, floor: float) -> float:
    from skimage.filters import threshold_otsu

    v = values[np.isfinite(values)]
    if v.size == 0 or np.ptp(v) == 0:
        return floor
    return max(float(threshold_otsu(v)), floor)


def _raw_mask(image, method, background) -> np.ndarray:
    if method == "green":
        return _green_mask(image)
    if method == "exg":
        idx = excess_green(image)
        return idx > _otsu(idx, _FLOOR["exg"])
    if method == "lab":
        idx = -_lab(image)[..., 1]
        return idx > _otsu(idx, _FLOOR["lab"])
    if method == "background":
        dist, _ = background_distance(image, background)
        return dist > _otsu(dist, _FLOOR["background"])
    # auto
    mask = _green_mask(image)
    dist, spread = background_distance(image, background)
    if background is not None or spread < _UNIFORM_BORDER_DE:
        # Uniform backdrop: anything clearly unlike it is foreground too, but only where it
        # touches green tissue (lesions, glossy highlights), not dust or the scanner lid edge.
        # A cast shadow is the backdrop's colour, somewhat darker: unlike it in lightness only
        # (ΔE below 30, lightness 0.4-0.95 of the backdrop's). Darker grey or brown tissue
        # (a petiole) is kept.
        cd, ratio = _shadow_invariant_distance(image, background)
        shadow = (cd < 8.0) & (ratio > 0.4) & (ratio < 0.95) & (dist < 30.0)
        far = (dist > _otsu(dist, _FLOOR["background"])) & ~shadow
        grown = _keep_touching(mask | far, mask)
        # A large gain is not leaf margin or lesions but soil, a pot or a tray around a plant.
        if grown.sum() <= (1.0 + _MAX_BACKGROUND_GAIN) * mask.sum():
            mask = grown
    return mask


def _shadow_invariant_distance(image, background=None) -> tuple[np.ndarray, np.ndarray]:
    """Distance in Lab (a*, b*) from the backdrop's chroma scaled to each pixel's lightness,
    and each pixel's lightness relative to the backdrop.

    Shading a surface scales its a* and b* roughly with L*, so a shadow on the backdrop stays
    near ``ab_ref * L / L_ref`` while a leaf, a lesion or a highlight does not.
    """
    lab = _lab(image)
    if background is None:
        ref = np.median(lab[_border_ring(*lab.shape[:2])], axis=0)
    else:
        ref = _lab(np.asarray(background, np.uint8).reshape(1, 1, 3))[0, 0]
    scale = lab[..., 0] / max(float(ref[0]), 1.0)
    da = lab[..., 1] - ref[1] * scale
    db = lab[..., 2] - ref[2] * scale
    return np.hypot(da, db), scale


def _green_mask(image) -> np.ndarray:
    """Greenness above Otsu's threshold, grown by hysteresis into weakly green pixels.

    The hysteresis recovers glossy or dim parts of a leaf (a specular sheen on a dark leaf scores
    about half of the leaf) that touch clearly green tissue, without taking in an isolated green
    cast elsewhere on the backdrop.
    """
    from skimage.filters import apply_hysteresis_threshold

    idx = green_index(image)
    high = _otsu(idx, _FLOOR["green"])
    low = max(0.6 * high, 0.85 * _FLOOR["green"])
    return apply_hysteresis_threshold(idx, low, high)


def _keep_touching(mask: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Components of ``mask`` that contain a pixel of ``core``."""
    from scipy import ndimage

    lab, n = ndimage.label(mask)
    if n == 0:
        return mask
    hit = np.zeros(n + 1, bool)
    hit[np.unique(lab[core & mask])] = True
    hit[0] = False
    return hit[lab]


def _disk(r: int) -> np.ndarray:
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return x * x + y * y <= r * r


def _fill_holes(mask: np.ndarray, max_fraction: float) -> np.ndarray:
    """Fill holes smaller than ``max_fraction`` of the foreground they lie in.

    Holes in a leaf (insect damage, lesions, specular spots) are small against the leaf; the soil
    showing between the leaves of a rosette, enclosed by leaves and a green pot rim, is not.
    """
    from scipy import ndimage

    filled = ndimage.binary_fill_holes(mask)
    holes = filled & ~mask
    if not holes.any():
        return mask
    hl, nh = ndimage.label(holes)
    fl, _ = ndimage.label(filled)
    hole_area = np.bincount(hl.ravel(), minlength=nh + 1)
    comp_area = np.bincount(fl.ravel())
    # The component of the filled mask each hole lies in (any of its pixels will do).
    idx = ndimage.labeled_comprehension(fl, hl, np.arange(1, nh + 1), np.max, np.int64, 0)
    small = np.zeros(nh + 1, bool)
    small[1:] = hole_area[1:] <= max_fraction * comp_area[idx]
    return mask | small[hl]


def _clean(
    mask: np.ndarray,
    *,
    open_radius: int,
    min_area: int,
    fill_holes: bool,
    min_thickness: float = 0.0,
) -> np.ndarray:
    from scipy import ndimage

    if open_radius > 0:
        mask = ndimage.binary_opening(mask, structure=_disk(open_radius))
    if min_area > 0 or min_thickness > 0:
        lab, n = ndimage.label(mask)
        if n:
            sizes = np.bincount(lab.ravel(), minlength=n + 1)
            keep = sizes >= min_area
            if min_thickness > 0:
                # Thin strips on their own are edges of the cabinet frame or of a tray, not
                # plant: a leaf fragment is thicker than its petiole ever is.
                edt = ndimage.distance_transform_edt(mask)
                thick = ndimage.maximum(edt, lab, np.arange(n + 1))
                keep &= 2.0 * np.asarray(thick) - 1.0 >= min_thickness
            keep[0] = False
            mask = keep[lab]
    if fill_holes:
        mask = _fill_holes(mask, _MAX_HOLE_FRACTION)
    return mask


def _grabcut(image: np.ndarray, mask: np.ndarray, iterations: int) -> np.ndarray:
    import cv2
    from scipy import ndimage

    if not mask.any() or mask.all():
        return mask
    h, w = mask.shape
    r = max(2, round(0.01 * max(h, w)))
    sure_fg = ndimage.binary_erosion(mask, structure=_disk(r))
    maybe_bg = ndimage.binary_dilation(mask, structure=_disk(2 * r))
    gc = np.full((h, w), cv2.GC_BGD, np.uint8)
    gc[maybe_bg] = cv2.GC_PR_BGD
    gc[mask] = cv2.GC_PR_FGD
    gc[sure_fg] = cv2.GC_FGD
    bgd = np.zeros((1, 65), np.float64)
    fgd = np.zeros((1, 65), np.float64)
    bgr = np.ascontiguousarray(image[:, :, ::-1])
    try:
        cv2.grabCut(bgr, gc, None, bgd, fgd, int(iterations), cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # degenerate colour models (e.g. a flat image): keep the input
        return mask
    return (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)


def _check_point(p, name: str, h: int, w: int) -> tuple[float, float]:
    u, v = check_pixel(p, name, (h, w), index=True)
    return float(u), float(v)


def _check_roi(roi, h: int, w: int) -> tuple[int, int, int, int]:
    a = finite_vector(roi, "roi", 4, "a box (u0, v0, u1, v1)")
    u0, v0, u1, v1 = (int(round(float(x))) for x in a)
    u0, u1 = max(0, u0), min(w, u1)
    v0, v1 = max(0, v0), min(h, v1)
    if u1 - u0 < 2 or v1 - v0 < 2:
        raise WiltfitError(f"roi {tuple(a.tolist())} leaves less than 2x2 px of the {w}x{h} image")
    return u0, v0, u1, v1


def _foreground(
    image,
    *,
    method: str,
    background,
    roi,
    grabcut: bool,
    grabcut_iterations: int,
    open_radius: int | None,
    min_area: int | float | None,
    fill_holes: bool,
) -> tuple[np.ndarray, np.ndarray]:
    image = load_image(image)
    if method not in METHODS:
        raise WiltfitError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    h, w = image.shape[:2]
    box = (0, 0, w, h) if roi is None else _check_roi(roi, h, w)
    u0, v0, u1, v1 = box
    sub = image[v0:v1, u0:u1]
    raw = _raw_mask(sub, method, background)
    side = min(sub.shape[:2])
    r = max(1, round(side / 400)) if open_radius is None else int(open_radius)
    if min_area is None:
        amin = max(16, int(2e-4 * sub.shape[0] * sub.shape[1]))
    else:
        amin = int(min_area)
    tmin = max(4.0, 0.008 * side)
    mask = _clean(raw, open_radius=r, min_area=amin, fill_holes=fill_holes, min_thickness=tmin)
    if grabcut:
        mask = _grabcut(sub, mask, grabcut_iterations)
        mask = _clean(mask, open_radius=r, min_area=amin, fill_holes=fill_holes, min_thickness=tmin)
    full = np.zeros((h, w), bool)
    full[v0:v1, u0:u1] = mask
    return image, full


def segment_components(
    image,
    *,
    method: str = "auto",
    background=None,
    roi=None,
    grabcut: bool = False,
    grabcut_iterations: int = 3,
    open_radius: int | None = None,
    min_area: int | float | None = None,
    min_fraction: float = 0.05,
    fill_holes: bool = True,
) -> list[Bool[np.ndarray, "H W"]]:
    """The separate leaves (foreground components) of an image, largest first.

    Parameters
    ----------
    image : path or (H, W, 3) uint8
        RGB image or a file :func:`~wiltfit.images.load_image` reads.
    method : {"auto", "green", "exg", "lab", "background"}
        Foreground index: ``"green"`` chromatic greenness (:func:`green_index`), ``"exg"`` excess
        green, ``"lab"`` minus Lab a*, ``"background"`` colour distance from the backdrop
        (``background`` or the border colour; for leaves that are not green), ``"auto"`` the
        greenness plus, on a uniform backdrop, what differs from it. Thresholds by Otsu's method.
    background : (3,) RGB, optional
        Backdrop colour for ``"background"`` / ``"auto"``; default the image border's median.
    roi : (u0, v0, u1, v1), optional
        Only pixels in this box (px, end exclusive) can be foreground.
    grabcut : bool
        Refine the boundary with OpenCV's GrabCut (slower; snaps to colour edges).
    open_radius : int, optional
        Radius (px) of the morphological opening that removes specks and thin noise; default
        scales with the image (1 px per 400 px of the shorter side).
    min_area : int, optional
        Components smaller than this (px) are dropped during cleanup; default 0.02 % of the image.
        So are components nowhere thicker than 0.8 % of the image's shorter side (at least 4 px):
        frame edges and tray rims, not leaves.
    min_fraction : float
        Components smaller than this fraction of the largest one are not returned.
    fill_holes : bool
        Fill holes (insect damage, lesions, specular spots) inside each component; holes larger
        than a tenth of the component (soil between rosette leaves) stay open.

    Returns
    -------
    list of (H, W) bool
        One mask per component, largest first; empty if nothing was found.

    Raises
    ------
    WiltfitError
        Bad image, unknown method, or an ``roi`` / ``background`` of the wrong shape.
    """
    from scipy import ndimage

    _, mask = _foreground(
        image,
        method=method,
        background=background,
        roi=roi,
        grabcut=grabcut,
        grabcut_iterations=grabcut_iterations,
        open_radius=open_radius,
        min_area=min_area,
        fill_holes=fill_holes,
    )
    lab, n = ndimage.label(mask)
    if n == 0:
        return []
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    sizes[0] = 0
    order = np.argsort(sizes)[::-1]
    big = sizes[order[0]]
    return [lab == k for k in order if sizes[k] > 0 and sizes[k] >= min_fraction * big]


def segment_leaf(
    image,
    *,
    method: str = "auto",
    background=None,
    seed: Sequence[float] | None = None,
    roi=None,
    component: str = "largest",
    grabcut: bool = False,
    grabcut_iterations: int = 3,
    open_radius: int | None = None,
    min_area: int | float | None = None,
    fill_holes: bool = True,
) -> Bool[np.ndarray, "H W"]:
    """Mask of the leaf (or plant) in an image.

    Parameters
    ----------
    image : path or (H, W, 3) uint8
        RGB image or a file :func:`~wiltfit.images.load_image` reads.
    method, background, roi, grabcut, open_radius, min_area, fill_holes
        As in :func:`segment_components`.
    seed : (u, v), optional
        A pixel on the leaf of interest (column, row): the component containing it (or, if it
        falls just off the leaf, the nearest component) is kept. Overrides ``component``.
    component : {"largest", "all"}
        Keep the largest component (a single leaf) or every component (a whole plant whose thin
        stems may break into pieces).
    grabcut_iterations : int
        GrabCut iterations when ``grabcut`` is set.

    Returns
    -------
    (H, W) bool
        True on the leaf. Backdrop, shadows, pots, carriers and cabinet frames are False.

    Raises
    ------
    WiltfitError
        Bad image or parameters (each named), or no foreground found at all.
    """
    from scipy import ndimage

    if component not in ("largest", "all"):
        raise WiltfitError(f"component must be 'largest' or 'all'; got {component!r}")
    img = load_image(image)
    h, w = img.shape[:2]
    if seed is not None:
        su, sv = _check_point(seed, "seed", h, w)
    _, mask = _foreground(
        img,
        method=method,
        background=background,
        roi=roi,
        grabcut=grabcut,
        grabcut_iterations=grabcut_iterations,
        open_radius=open_radius,
        min_area=min_area,
        fill_holes=fill_holes,
    )
    if not mask.any():
        raise WiltfitError(
            f"no leaf found in the image (method {method!r}); try another method, a background "
            "colour, an roi, or check the photo"
        )
    lab, n = ndimage.label(mask)
    if seed is not None:
        r, c = min(int(round(sv)), h - 1), min(int(round(su)), w - 1)
        k = lab[r, c]
        if k == 0:  # just off the leaf: the nearest component
            _, (iv, iu) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
            k = lab[iv[r, c], iu[r, c]]
        return lab == k
    if component == "all":
        return mask
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


def split_stem(mask: Bool[np.ndarray, "H W"], *, max_width_ratio: float = 0.6) -> tuple[np.ndarray, np.ndarray | None]:
    """Split a stem (or petiole) off a leaf's silhouette, and where it met the leaf.

    A stem is a thin part of the silhouette that runs off the image (toward the plant and its
    pot): the part that an opening removes, connected to the image border, at least three times
    as long as it is wide. The opening's radius grows until such a part separates, up to
    ``max_width_ratio`` of the leaf's half-thickness (the leaf's own thin tip is thinner still,
    but it ends inside the image). Where the stem meets what is left is the leaf's base.

    Parameters
    ----------
    mask : (H, W) bool
        The silhouette of a leaf, maybe with its stem.
    max_width_ratio : float
        The widest stem tried, as a fraction of the leaf's half-thickness (the largest value of
        the silhouette's distance transform).

    Returns
    -------
    leaf : (H, W) bool
        The silhouette without the stem (``mask`` itself when no stem is found).
    base : (2,) float or None
        Pixel ``(u, v)`` where the stem met the leaf, or None.
    """
    from scipy import ndimage

    from .images import check_mask

    m = check_mask(mask, "mask", min_pixels=1)
    H, W = m.shape
    edt = ndimage.distance_transform_edt(m)
    R = float(edt.max())
    border = np.zeros_like(m)
    border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
    if not (m & border).any():
        return m, None
    for r in range(1, max(1, int(max_width_ratio * R)) + 1):
        pad = r + 1
        opened = ndimage.binary_opening(np.pad(m, pad), structure=_disk(r))[pad:-pad, pad:-pad]
        if not opened.any():
            break
        lab_core, n_core = ndimage.label(opened)
        if n_core == 0:
            break
        sizes = np.bincount(lab_core.ravel())
        sizes[0] = 0
        core = lab_core == int(np.argmax(sizes))
        if (core & border).any():
            continue  # the leaf itself reaches the border at this radius: no stem to split yet
        thin = m & ~ndimage.binary_dilation(core, structure=_disk(1), iterations=1)
        lab, n = ndimage.label(thin, structure=np.ones((3, 3)))
        for k in range(1, n + 1):
            part = lab == k
            if not (part & border).any():
                continue
            width = 2.0 * float(edt[part].max())
            length = float(np.ptp(np.nonzero(part)[0])) + float(np.ptp(np.nonzero(part)[1]))
            if length < 3.0 * width:
                continue
            contact = ndimage.binary_dilation(part, structure=np.ones((3, 3))) & m & ~part
            if not contact.any():
                continue
            leaf = m & ~part
            lab2, n2 = ndimage.label(leaf)
            if n2 > 1:
                s2 = np.bincount(lab2.ravel())
                s2[0] = 0
                leaf = lab2 == int(np.argmax(s2))
            cv, cu = np.nonzero(contact & leaf)
            if cu.size == 0:
                continue
            return leaf, np.array([float(cu.mean()), float(cv.mean())])
        break
    return m, None
