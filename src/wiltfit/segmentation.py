"""Segmentation: which pixels of a photo or scan are leaf (or plant), and which are background.

The default (``method="auto"``) thresholds a chromatic greenness index — Lab chroma within the
green hue range divided by lightness, so a pale green tint on a bright cabinet backdrop scores low
while a dark green leaf in shadow still scores high — with Otsu's method and a floor. Where the
image border is a uniform backdrop (paper, cloth, a painted board), pixels far in colour from that
backdrop are added, which recovers glossy highlights, lesions, non-green tissue and dark or
shaded parts whose green is lost in noise. Grey cast shadows, white or black pots, blue carriers
and black cabinet frames have no green chroma and are left out.

The mask keeps the leaf whole: a strict core (above the thresholds, opened and rid of specks and
frame strips) is grown into a permissive mask connected to it (hysteresis, pixels touching at a
corner connected), so no opening erases a thin part; thin parts (a tapering tip 1-3 px wide) are
taken at a fainter level still and followed to their very end; on a uniform backdrop the edge is
put where the contrast reaches about half the nearby leaf's. Holes are filled and one component
(or all of them) is kept. A stem or petiole attached to a single leaf is cut off by width
(:func:`remove_stem`). Optional GrabCut refinement (OpenCV) snaps the boundary to colour edges.

All functions take ``(H, W, 3)`` uint8 RGB images and return ``(H, W)`` bool masks; pixel
``(u, v) = (column, row)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from jaxtyping import Bool, Float, UInt8

from ._errors import WiltfitError
from .images import check_mask, check_pixel, finite_vector, load_image
from .silhouette import disk_opening, edt as _edt

__all__ = [
    "segment_leaf",
    "segment_leaf_with_stem",
    "segment_components",
    "green_index",
    "excess_green",
    "background_distance",
    "remove_stem",
    "split_stem",
    "METHODS",
]

METHODS = ("auto", "green", "exg", "lab", "background")

# Floors under the Otsu thresholds: an image with no plant in it must give an (almost) empty mask,
# not the greener half of the backdrop. Values are in the units of each index.
_FLOOR = {"green": 12.0, "exg": 0.06, "lab": 6.0, "background": 18.0}
# A border ring counts as a uniform backdrop if its colours spread less than this (Lab ΔE, the
# 75th percentile of the distance to their median).
_UNIFORM_BORDER_DE = 22.0
# On a uniform backdrop, off-backdrop pixels touching green tissue are added to the greenness
# mask unless those of them in solid pieces (5 px wide or more) would grow it by more than this
# fraction.
_MAX_BACKGROUND_GAIN = 0.15
# Holes up to this fraction of their component's (filled) area are filled.
_MAX_HOLE_FRACTION = 0.1
# Hysteresis: pixels whose greenness exceeds this fraction of Otsu's threshold are leaf where
# they connect to pixels above it (never below what the backdrop itself reaches).
_LOW_FRACTION = 0.6
# Thin parts (under about 5 px wide) are taken where the backdrop distance exceeds this fraction
# of its threshold.
_FAR_FRACTION = 0.6
# A thin part at least _TIP_MIN_LENGTH px long (a tip, not a tooth of the margin) is followed at
# its end, up to _FOLLOW_STEPS px, into pixels above this fraction of the threshold: the last
# pixels of a tapering tip are blurred into the backdrop.
_FAINT_FRACTION = 0.35
_FOLLOW_STEPS = 10
_TIP_MIN_LENGTH = 10.0
# On a uniform backdrop, a leaf pixel reaches at least this fraction of the nearby leaf's
# contrast with it (about half covered).
_EDGE_FRACTION = 0.45
# Stems (see remove_stem): at most this fraction of the blade's thickness where they run off
# the image or into a pot, at least this many of their widths long, followed along their
# skeleton while they turn by less than this (degrees).
_STEM_MAX_WIDTH = 0.75
_STEM_MIN_ELONGATION = 4.0
# ... or, where it runs straight for twice that, as thick as this times the blade's thickness
_STEM_THICK_MAX = 1.5
_STEM_MAX_TURN_DEG = 35.0
# Pixels touching diagonally are connected: a tip one pixel wide often runs diagonally.
_EIGHT = np.ones((3, 3), bool)


_LAB_LAST: list = []  # [(key, lab)] of the last image converted
_SRGB_LINEAR: list = []  # [the 256 linearised sRGB levels]


def _rgb2lab(img: np.ndarray) -> np.ndarray:
    """``skimage.color.rgb2lab`` (D65, 2°), bit for bit, twice as fast for uint8: the sRGB
    linearisation (a power per channel value) is looked up among the 256 levels."""
    from skimage.color import rgb2lab

    if img.dtype != np.uint8 or img.ndim < 2 or img.shape[-1] != 3:
        return rgb2lab(img)
    from skimage.color.colorconv import xyz_from_rgb, xyz_tristimulus_values
    from skimage.util import img_as_float

    if not _SRGB_LINEAR:
        v = img_as_float(np.arange(256, dtype=np.uint8))
        m = v > 0.04045
        v[m] = np.power((v[m] + 0.055) / 1.055, 2.4)
        v[~m] /= 12.92
        _SRGB_LINEAR.append(v)
    arr = _SRGB_LINEAR[0][img]
    arr = arr @ xyz_from_rgb.T.astype(arr.dtype)
    arr /= xyz_tristimulus_values(illuminant="D65", observer="2", dtype=arr.dtype)
    m = arr > 0.008856
    arr[m] = np.cbrt(arr[m])
    arr[~m] = 7.787 * arr[~m] + 16.0 / 116.0
    x, y, z = arr[..., 0], arr[..., 1], arr[..., 2]
    out = np.empty(arr.shape)
    out[..., 0] = 116.0 * y - 16.0
    out[..., 1] = 500.0 * (x - y)
    out[..., 2] = 200.0 * (y - z)
    return out


def _lab(image: np.ndarray) -> np.ndarray:
    """``rgb2lab(image)``, read-only. The last image's is kept: one photo's segmentation asks
    for it several times (greenness, the backdrop's distance, the shadow test), and a 960x720
    conversion costs about 0.1 s, its key (a hash of the pixels) 2 ms."""
    import hashlib

    img = np.ascontiguousarray(image)
    if img.size < 4096:  # a colour or two: not worth keeping
        return _rgb2lab(img)
    key = (img.shape, img.dtype.str, hashlib.blake2b(img.data, digest_size=16).digest())
    last = _LAB_LAST[-1] if _LAB_LAST else None  # one read: threads of a batch share it
    if last is not None and last[0] == key:
        return last[1]
    lab = _rgb2lab(img)
    lab.setflags(write=False)
    _LAB_LAST[:] = [(key, lab)]
    return lab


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


@dataclass(frozen=True)
class _Levels:
    """Foreground at three levels of confidence, each within the next.

    ``core``: what the index is sure of (above Otsu's threshold). ``grow``: what is likely
    (weakly green rims, dim or glossy parts, a shaded part, thin parts blurred into the
    backdrop), kept where it connects to a solid part of ``core``. ``faint``: barely
    foreground, used only to follow a thin tip to its very end; ``score`` ranks those pixels
    (the index in units of its threshold). ``contrast``: on a uniform backdrop, the colour
    distance from it, to put the leaf's edge at half contrast; ``unlike``, what clearly differs
    from it (leaf, stems, pots: where a stem may end); and ``thin``, a level between ``grow``
    and ``faint`` taken only where it adds thin parts (under about 5 px wide) to the mask.
    """

    core: np.ndarray
    grow: np.ndarray
    faint: np.ndarray
    score: np.ndarray
    contrast: np.ndarray | None = None
    unlike: np.ndarray | None = None
    thin: np.ndarray | None = None


def _backdrop_level(values: np.ndarray, sure: np.ndarray) -> float:
    """What the backdrop itself reaches on an index: its 99th percentile on the image border
    (leaving out pixels that are surely foreground). A permissive threshold below it would let
    the mask percolate through the backdrop's noise."""
    ring = _border_ring(*values.shape) & ~sure
    return float(np.percentile(values[ring], 99)) if ring.any() else 0.0


def _line_mean(values: np.ndarray, length: int) -> np.ndarray:
    """The largest mean of ``values`` along a straight line of ``length`` px through each
    pixel, over 8 directions: high on a thin line (however faint its pixels are on their own),
    low on scattered specks."""
    import cv2

    c = length // 2
    v = values.astype(np.float32)
    out = np.full(values.shape, -np.inf, np.float32)
    for k in range(8):
        a = np.pi * k / 8
        kernel = np.zeros((length, length), np.float32)
        dx, dy = c * np.cos(a), c * np.sin(a)
        p0 = (int(round(c - dx)), int(round(c - dy)))
        p1 = (int(round(c + dx)), int(round(c + dy)))
        cv2.line(kernel, p0, p1, 1.0, 1)
        kernel /= kernel.sum()
        out = np.maximum(out, cv2.filter2D(v, -1, kernel, borderType=cv2.BORDER_REFLECT))
    return out


def _raw_mask(image, method, background) -> _Levels:
    from scipy import ndimage

    if method in ("green", "auto"):
        idx = green_index(image)
        high = _otsu(idx, _FLOOR["green"])
        floor = 0.85 * _FLOOR["green"]
    elif method == "exg":
        idx = excess_green(image)
        high = _otsu(idx, _FLOOR["exg"])
        floor = _FLOOR["exg"]
    elif method == "lab":
        idx = -_lab(image)[..., 1]
        high = _otsu(idx, _FLOOR["lab"])
        floor = _FLOOR["lab"]
    else:
        idx = background_distance(image, background)[0]
        high = _otsu(idx, _FLOOR["background"])
        floor = _FLOOR["background"]
    core = idx > high
    noise = _backdrop_level(idx, core)
    if method in ("green", "auto"):
        low = min(high, max(_LOW_FRACTION * high, floor, noise))
        grow = idx > low
        # Weakly green pixels count next to clearly green ones (a leaf's rim) or along a line
        # of them (a faint thin tip), not as a sparse net of noise specks over a brownish
        # stem or a tinted backdrop.
        near = _edt(~core) <= 2.0
        grow &= near | (_line_mean(idx, 7) > low)
    else:
        grow = core
    faint = idx > min(high, max(_FAINT_FRACTION * high, 0.6 * floor, noise))
    score = idx / high
    if method == "auto":
        dist, spread = background_distance(image, background)
        if background is not None or spread < _UNIFORM_BORDER_DE:
            # Uniform backdrop: anything clearly unlike it is foreground too, but only where it
            # touches green tissue (lesions, glossy highlights, a dark shaded part whose colour
            # is lost in noise), not dust or the scanner lid edge. A cast shadow is the
            # backdrop's colour, somewhat darker: unlike it in lightness only (ΔE below 30,
            # lightness 0.4-0.95 of the backdrop's). Darker grey or brown tissue (a petiole) is
            # kept, and so is a shadow-coloured part only a few pixels wide: a shadow is as
            # broad as what casts it, but a dark leaf tip blurred into a grey backdrop looks
            # just like one.
            cd, ratio = _shadow_invariant_distance(image, background)
            shadow = (cd < 8.0) & (ratio > 0.4) & (ratio < 0.95) & (dist < 30.0)
            shadow = _keep_touching(shadow, disk_opening(shadow, 3.0))
            t = _otsu(dist, _FLOOR["background"])
            noise = _backdrop_level(dist, core | (dist > t))
            far = (dist > t) & ~shadow
            # thin parts (a tip blurred into the backdrop) may be fainter
            thin = (dist > min(t, max(_FAR_FRACTION * t, noise))) & ~shadow
            green = _keep_touching(grow, core)
            grown = _keep_touching(grow | far, core)
            # A large gain is not leaf margin or lesions but soil, a pot or a tray around a
            # plant. Thin additions (a stem, a dark tip: nowhere 5 px wide) do not count: a
            # stem is cut off later, by width.
            extra = grown & ~green
            thick = disk_opening(extra, 2.5)
            if thick.sum() > _MAX_BACKGROUND_GAIN * green.sum():
                # the solid pieces and their rims go; a thin part (a dried tip) stays
                grown &= ~ndimage.binary_dilation(thick, structure=_EIGHT, iterations=2, mask=extra)
            # A deep cast shadow right at the leaf's edge is dark grey, darker than the
            # shadow rule allows: a band of such pixels hugging the leaf is shadow, whereas
            # a dark tip sticks out from it.
            grown &= ~_shadow_bands(grown & ~green, green, (cd < 8.0) & (ratio < 0.95))
            grow = grow | grown
            # Far from the backdrop's colour and joined to green tissue: a leaf part so dark or
            # shaded that its green is lost (it may seed the cleanup).
            core = core | (grown & (dist > 2.0 * t))
            faint = faint | ((dist > min(t, max(_FAINT_FRACTION * t, noise))) & ~shadow)
            score = np.maximum(score, np.where(shadow, 0.0, dist / t))
            return _Levels(
                core, grow | core, faint | grow | core, score, dist, far, thin | grow | core
            )
    return _Levels(core, grow | core, faint | grow | core, score)


def _shadow_bands(extra: np.ndarray, green: np.ndarray, greyish: np.ndarray) -> np.ndarray:
    """The parts of ``extra`` (8-connected) that are mostly backdrop-coloured (``greyish``)
    and lie along ``green`` (at least 40 % of their pixels touch it): shadow bands along a
    leaf's edge. A dark tip touches the leaf only where it grows from it."""
    from scipy import ndimage

    lab, n = ndimage.label(extra, structure=_EIGHT)
    if n == 0:
        return extra
    touch = ndimage.binary_dilation(green, structure=_EIGHT)
    idx = np.arange(1, n + 1)
    f_touch = ndimage.mean(touch, lab, idx)
    f_grey = ndimage.mean(greyish, lab, idx)
    bad = np.zeros(n + 1, bool)
    bad[1:] = (np.asarray(f_touch) >= 0.4) & (np.asarray(f_grey) > 0.5)
    return bad[lab]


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


def _keep_touching(mask: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Components of ``mask`` (8-connected) that contain a pixel of ``core``: the
    reconstruction of ``mask`` by dilation from ``core``."""
    from scipy import ndimage

    lab, n = ndimage.label(mask, structure=_EIGHT)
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
    fl, _ = ndimage.label(filled, structure=_EIGHT)
    hole_area = np.bincount(hl.ravel(), minlength=nh + 1)
    comp_area = np.bincount(fl.ravel())
    # The component of the filled mask each hole lies in (any of its pixels will do).
    idx = ndimage.labeled_comprehension(fl, hl, np.arange(1, nh + 1), np.max, np.int64, 0)
    small = np.zeros(nh + 1, bool)
    small[1:] = hole_area[1:] <= max_fraction * comp_area[idx]
    return mask | small[hl]


def _clean(
    levels: _Levels,
    *,
    open_radius: int,
    min_area: int,
    fill_holes: bool,
    min_thickness: float = 0.0,
) -> np.ndarray:
    """Specks and strips removed from the core; what of the rest connects to it kept.

    The opening and the size and thickness tests act on the strict core only, where they remove
    specks, dust and frame edges; the result is the reconstruction of ``grow`` from the
    surviving core (every 8-connected part of ``grow`` that holds some of it), so thin parts of
    a leaf attached to its blade (a tapering tip one pixel wide, a narrow edge-on part) are kept
    whole rather than erased by the opening. Thin parts are then followed at their ends into
    barely foreground pixels (:func:`_follow_thin_ends`).
    """
    from scipy import ndimage

    seed = levels.core
    if open_radius > 0:
        seed = disk_opening(seed, open_radius)
    if min_area > 0 or min_thickness > 0:
        lab, n = ndimage.label(seed)
        if n:
            sizes = np.bincount(lab.ravel(), minlength=n + 1)
            keep = sizes >= min_area
            if min_thickness > 0:
                # Thin strips on their own are edges of the cabinet frame or of a tray, not
                # plant: a leaf fragment is thicker than its petiole ever is.
                edt = _edt(seed)
                thick = ndimage.maximum(edt, lab, np.arange(n + 1))
                keep[0] = False
                big = keep.copy()
                keep &= 2.0 * np.asarray(thick) - 1.0 >= min_thickness
                if not keep.any():
                    # Nothing is that thick: a narrow leaf seen edge-on may be all there is.
                    # A frame or tray edge runs into the image's border; a leaf's blade (its
                    # stem cut off) ends inside it.
                    grown, m = ndimage.label(levels.grow | big[lab], structure=_EIGHT)
                    edge = np.zeros(m + 1, bool)
                    edge[np.concatenate([grown[[0, -1], :].ravel(), grown[:, [0, -1]].ravel()])] = True
                    at = ndimage.maximum(grown, lab, np.arange(n + 1)).astype(int)
                    keep = big & ~edge[at]
                    if not keep.any():
                        # nor one that ends inside: a leaf still on its stem, which leads off
                        # the image (a thin leaf seen edge-on on a green stem as thick); it
                        # enters the image in one place and turns, where an edge runs straight
                        plants = [g for g in np.flatnonzero(edge) if g and _enters_once_and_turns(grown == g, min_thickness)]
                        keep = big & np.isin(at, plants)
            keep[0] = False
            seed = keep[lab]
    mask = _keep_touching(levels.grow | seed, seed)
    if levels.thin is not None:
        low = _keep_touching(levels.thin | mask, mask)
        mask = mask | (low & ~disk_opening(low, 2.0))
    if levels.contrast is not None:
        mask = _half_contrast(mask, levels.contrast, seed)
    mask = _follow_thin_ends(mask, levels.faint, levels.score, _FOLLOW_STEPS)
    if fill_holes:
        mask = _fill_holes(mask, _MAX_HOLE_FRACTION)
    return mask


#: A part that turns (its spread across its main axis, in widths) is no straight edge.
_TURN_WIDTHS = 3.0


def _enters_once_and_turns(part: np.ndarray, width: float) -> bool:
    """Whether a part that touches the image's border does so in one place and is not
    straight: its pixels' spread across their main axis (standard deviation) is at least
    ``_TURN_WIDTHS`` times ``width``. A frame or tray edge runs straight, or from one side to
    another; a stem with its leaf comes in from one side and the leaf turns away from it."""
    from scipy import ndimage

    ring = np.zeros(part.shape, bool)
    ring[[0, -1], :] = True
    ring[:, [0, -1]] = True
    if ndimage.label(part & ring, structure=_EIGHT)[1] != 1:
        return False
    v, u = np.nonzero(part)
    if len(u) < 3:
        return False
    c = np.stack([u, v], axis=1).astype(float)
    c -= c.mean(axis=0)
    return bool(np.sqrt(max(np.linalg.eigvalsh(c.T @ c / len(c))[0], 0.0)) >= _TURN_WIDTHS * width)


def _half_contrast(mask: np.ndarray, contrast: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Trim the rim of ``mask`` to where the contrast reaches a fraction of the nearby leaf's.

    A global threshold puts the edge of a dark (high-contrast) part outside the leaf and that
    of a pale or shaded part inside it; a pixel is leaf if its colour distance from the backdrop
    is at least ``_EDGE_FRACTION`` of the largest nearby (within 4 px) on the leaf, i.e. it is
    at least about half covered. A thin tip's own (blurred) contrast sets its level.
    """
    from scipy import ndimage

    c = ndimage.uniform_filter(contrast, 3)
    near = ndimage.maximum_filter(np.where(mask, c, 0.0), size=9)
    keep = mask & (contrast >= _EDGE_FRACTION * near)
    return _keep_touching(keep, seed & keep)


def _follow_thin_ends(mask: np.ndarray, faint: np.ndarray, score: np.ndarray, steps: int) -> np.ndarray:
    """Extend the thin parts of ``mask`` at their ends into barely foreground pixels.

    A tip 1-3 px wide fades into the backdrop over its last pixels (blur, JPEG chroma
    subsampling) and falls below the main threshold there. From thin parts (under about 4 px
    wide) at least ``_TIP_MIN_LENGTH`` long, not the teeth of a serrate margin, a ``faint``
    pixel is added where it touches the part with at most two pixels (it continues a line's end
    rather than lying along its flank) and scores highest among such pixels next to it (the
    line's middle, not its blurred sides); ``steps`` times over. A tip is never followed into
    another piece of the mask.
    """
    from scipy import ndimage

    thin = mask & ~disk_opening(mask, 2.0)
    lab, n = ndimage.label(thin, structure=_EIGHT)
    if n == 0:
        return mask
    long = np.zeros(n + 1, bool)
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        long[k] = np.hypot(sl[0].stop - sl[0].start, sl[1].stop - sl[1].start) >= _TIP_MIN_LENGTH
    thin = long[lab]
    if not thin.any():
        return mask
    import cv2

    mask = mask.copy()
    piece, _ = ndimage.label(mask, structure=_EIGHT)
    piece = piece.astype(np.float64)  # labels as floats (exact), for OpenCV's filters
    top = float(np.iinfo(np.int32).max)
    box = np.ones((3, 3), np.uint8)

    # 3x3 maxima and minima with OpenCV (SciPy's maximum_filter / minimum_filter / binary_dilation
    # give the same: outside the image counts as neither larger nor smaller), several times faster
    def one_piece(add):
        # new pixels next to a single piece (counting the other new pixels) take its label
        hi = cv2.dilate(piece, box)
        lo = cv2.erode(np.where(piece > 0, piece, top), box)
        return add & (hi == lo), hi

    for _ in range(steps):
        m8 = mask.astype(np.uint8)
        nb = cv2.filter2D(m8, cv2.CV_16S, box, borderType=cv2.BORDER_CONSTANT)  # 8-neighbours and itself
        near = cv2.dilate(thin.astype(np.uint8), box).astype(bool)
        add = faint & ~mask & near & (nb >= 1) & (nb <= 2)
        add, hi = one_piece(add)
        s = np.where(add, score, -np.inf)
        add &= s >= cv2.dilate(s, box)
        if not add.any():
            break
        piece[add] = hi[add]
        ok, _ = one_piece(add)
        piece[add & ~ok] = 0
        mask |= ok
        thin |= ok
    return mask


def _remove_stem(
    mask: Bool[np.ndarray, "H W"],
    *,
    box: tuple[int, int, int, int] | None = None,
    obstacles: Bool[np.ndarray, "H W"] | None = None,
) -> Bool[np.ndarray, "H W"]:
    """Remove a stem or petiole attached to a leaf's mask; keep the blade and its thin tip.

    The rule, on widths from the distance transform: a stem *leads away* from the leaf, to the
    image border (or the edge of ``box``) or into an obstacle (a pot, a tray: ``obstacles``,
    pixels that are neither leaf nor backdrop), and is *thin* there: where the mask meets the
    border or an obstacle with a width ``w`` of at most 3/4 of the blade's greatest thickness,
    that is a stem's foot. The stem is then every pixel reached from its foot through parts of
    the mask narrower than about ``1.5 w`` (where no disk of radius ``0.75 w + 1`` fits): it is
    followed up to where the leaf grows wider than the stem, so the blade and its base stay.
    It is removed if it is long (its length from the foot at least 4 times ``w``). Of what
    remains, the largest 8-connected piece is returned.

    A thin part that ends freely in front of the backdrop is the leaf's tip (or a lobe, a
    tooth) and stays, however thin: it is reached from a foot only through the blade, which is
    wider.

    Limits: a stem that ends in front of the backdrop inside the image (nothing found where it
    ends) stays, and so does a short stub (under 4 widths). A stem more than 3/4 as thick as
    the blade (a leaf seen edge-on over its whole length) is not told apart from it. Where the
    leaf itself is narrower than 1.5 times the stem next to the stem's junction (an edge-on
    blade's base), those pixels go with the stem. A tip that runs off the image border, or
    into a pot, is taken for a stem. A stem that would take the blade's thickest point or
    leave less than a fifth of the mask stays: blade and attachment cannot be told apart.

    Parameters
    ----------
    mask : (H, W) bool
        One leaf, possibly with its stem.
    box : (u0, v0, u1, v1), optional
        The region the mask was segmented in (px, end exclusive); its edges count as the image
        border. Default the whole image.
    obstacles : (H, W) bool, optional
        Objects in front of or below the leaf (a pot, a tray) that a stem may run into.

    Returns
    -------
    (H, W) bool
        The leaf without its stem.
    """
    from scipy import ndimage

    mask = check_mask(mask, "mask", min_size=2, min_pixels=0, integers=True)
    h, w = mask.shape
    if obstacles is not None:
        obstacles = check_mask(obstacles, "obstacles", min_size=2, min_pixels=0, integers=True)
        if obstacles.shape != mask.shape:
            raise WiltfitError(f"obstacles must have the mask's shape {mask.shape}; got {obstacles.shape}")
    if not mask.any():
        return mask
    u0, v0, u1, v1 = (0, 0, w, h) if box is None else _check_roi(box, h, w)
    sub = mask[v0:v1, u0:u1]
    # Unpadded: the distance to the background inside the box, so a stem cut by the border
    # keeps its width there.
    edt = _edt(sub)
    thickness = 2.0 * float(edt.max())
    thickest = np.unravel_index(int(np.argmax(edt)), edt.shape)
    band = np.zeros_like(sub)
    band[:2] = band[-2:] = True
    band[:, :2] = band[:, -2:] = True
    feet = sub & band
    if obstacles is not None:
        near = ndimage.binary_dilation(obstacles[v0:v1, u0:u1] & ~sub, structure=_EIGHT, iterations=2)
        feet |= sub & near
    lab, n = ndimage.label(feet, structure=_EIGHT)
    skeleton = None
    stem = np.zeros_like(sub)
    for k in range(1, n + 1):
        foot = lab == k
        if stem[foot].all():
            continue
        # the stem's width: the thickest it gets within a few px of its foot
        reach = ndimage.binary_dilation(foot, structure=_EIGHT, iterations=3, mask=sub)
        width = 2.0 * float(edt[reach].max())
        # a stem as thick as the blade (a leaf seen edge-on) counts only if it runs straight
        # for twice as long: then it may hold the mask's thickest point
        thick = width > _STEM_MAX_WIDTH * thickness
        if thick and width > _STEM_THICK_MAX * thickness:
            continue
        if skeleton is None:
            from skimage.morphology import skeletonize

            skeleton = skeletonize(sub)
        start = skeleton & ndimage.binary_dilation(
            foot, structure=_EIGHT, iterations=int(np.ceil(0.5 * width)) + 3, mask=sub
        )
        line, length, depth = _trace_stem(skeleton, 2.0 * edt, start, width)
        end = np.unravel_index(int(np.argmax(depth)), depth.shape)
        if 2.0 * edt[end] <= 1.2 * width:
            # it stopped where the line turned (a leaf no wider than the stem), a little past
            # the corner: the leaf's start is no stem
            line &= depth < length - 1.5 * width
        if length < _STEM_MIN_ELONGATION * (2.0 if thick else 1.0) * max(width, 1.0):
            continue
        part = sub & (_edt(~line) <= 0.5 * width + 1.5)
        part &= ~disk_opening(sub, 0.75 * width + 1.0)
        part |= foot
        # The blade survives: its thickest point, and a fifth of the mask at least.
        if (thick or not part[thickest]) and (sub & ~(stem | part)).sum() >= 0.2 * sub.sum():
            stem |= part
    if not stem.any():
        return mask
    out = np.zeros_like(mask)
    out[v0:v1, u0:u1] = sub & ~stem
    lab, n = ndimage.label(out, structure=_EIGHT)
    if n == 0:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


remove_stem = _remove_stem


def _obstacles(unlike: np.ndarray, leaf: np.ndarray) -> np.ndarray:
    """Where a stem may end: solid objects unlike the backdrop that are not the leaf (a pot, a
    tray). An object counts if it is more than 2 px from the leaf, somewhere at least as thick
    as the leaf's blade (and 7 px) and holds at least a quarter of the leaf's area, so that
    neither the leaf's own blurred rim nor the stem or petiole behind it counts (the leaf's
    base touches its petiole)."""
    from scipy import ndimage

    other = unlike & ~leaf
    apart = other & ~ndimage.binary_dilation(leaf, structure=_EIGHT, iterations=2)
    half = float(_edt(leaf).max())
    solid = _keep_touching(apart, disk_opening(apart, max(3.0, half)))
    lab, n = ndimage.label(solid, structure=_EIGHT)
    if n:
        big = np.bincount(lab.ravel()) >= 0.25 * leaf.sum()
        big[0] = False
        solid = big[lab]
    return ndimage.binary_dilation(solid, structure=_EIGHT, iterations=3, mask=other)


def _trace_stem(skeleton: np.ndarray, widths: np.ndarray, start: np.ndarray, width: float):
    """Follow a stem along the mask's skeleton from ``start``: the skeleton pixels reached
    without the width growing past 1.4 times the stem's or the line turning by more than
    ``_STEM_MAX_TURN_DEG`` (over a few stem widths, and over eight: a corner of up to about 50°
    passes the short window as a gentle turn). Returns them, the longest path length (px) and
    each pixel's path length from ``start`` (-1 where not reached).

    Where the stem meets the blade, the blade grows wider than the stem, or (a leaf seen
    edge-on, no wider than its petiole) the line turns off the stem's straight course.
    """
    from collections import deque

    h, w = skeleton.shape
    k = max(3, int(round(width)))
    cos_max = np.cos(np.radians(_STEM_MAX_TURN_DEG))
    parent: dict[tuple[int, int], tuple[int, int] | None] = {}
    depth: dict[tuple[int, int], float] = {}
    queue = deque()
    for p in map(tuple, np.argwhere(start)):
        parent[p], depth[p] = None, 0.0
        queue.append(p)

    def back(p, n):
        for _ in range(n):
            q = parent[p]
            if q is None:
                return None
            p = q
        return p

    traced = np.zeros_like(skeleton)
    dist = np.full(skeleton.shape, -1.0)
    while queue:
        p = queue.popleft()
        traced[p] = True
        dist[p] = depth[p]
        a, b, c = back(p, k), back(p, 3 * k), back(p, 8 * k)
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                q = (p[0] + dv, p[1] + du)
                if (dv == du == 0) or not (0 <= q[0] < h and 0 <= q[1] < w):
                    continue
                if not skeleton[q] or q in parent or widths[q] > 1.4 * width:
                    continue
                if b is not None:
                    ref = np.subtract(p, b)
                    step = np.subtract(q, a)
                    if ref @ step < cos_max * np.linalg.norm(ref) * np.linalg.norm(step):
                        continue
                if c is not None:  # a corner the short window smooths over
                    ref = np.subtract(p, c)
                    step = np.subtract(q, a)
                    if ref @ step < cos_max * np.linalg.norm(ref) * np.linalg.norm(step):
                        continue
                parent[q] = p
                depth[q] = depth[p] + float(np.hypot(dv, du))
                queue.append(q)
    return traced, max(depth.values(), default=0.0), dist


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
    with_levels: bool = False,
) -> tuple:
    image = load_image(image)
    if method not in METHODS:
        raise WiltfitError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    h, w = image.shape[:2]
    box = (0, 0, w, h) if roi is None else _check_roi(roi, h, w)
    u0, v0, u1, v1 = box
    sub = image[v0:v1, u0:u1]
    levels = _raw_mask(sub, method, background)
    side = min(sub.shape[:2])
    r = max(1, round(side / 400)) if open_radius is None else int(open_radius)
    if min_area is None:
        amin = max(16, int(2e-4 * sub.shape[0] * sub.shape[1]))
    else:
        amin = int(min_area)
    tmin = max(4.0, 0.008 * side)
    mask = _clean(levels, open_radius=r, min_area=amin, fill_holes=fill_holes, min_thickness=tmin)
    if grabcut:
        cut = _grabcut(sub, mask, grabcut_iterations)
        mask = _clean(
            _Levels(cut, cut, cut, cut.astype(float)), open_radius=r, min_area=amin, fill_holes=fill_holes, min_thickness=tmin
        )
    full = np.zeros((h, w), bool)
    full[v0:v1, u0:u1] = mask
    unlike = None
    if levels.unlike is not None:
        unlike = np.zeros((h, w), bool)
        unlike[v0:v1, u0:u1] = levels.unlike
    if not with_levels:
        return image, full, unlike
    loose = np.zeros((h, w), bool)
    loose[v0:v1, u0:u1] = levels.thin if levels.thin is not None else levels.grow
    green = np.zeros((h, w), bool)
    green[v0:v1, u0:u1] = levels.grow
    faint = np.zeros((h, w), bool)
    faint[v0:v1, u0:u1] = levels.faint
    score = np.zeros((h, w))
    score[v0:v1, u0:u1] = levels.score
    return image, full, unlike, (loose, green, faint, score)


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
    remove_stem: bool = False,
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
        Radius (px) of the morphological opening that removes specks and thin noise from the
        strict core of the mask; default scales with the image (1 px per 400 px of the shorter
        side). Thin parts attached to the leaf (a tip 1 px wide) are not opened away: they come
        back from the permissive level connected to the core.
    min_area : int, optional
        Core pieces smaller than this (px) are dropped during cleanup; default 0.02 % of the
        image. So are pieces nowhere thicker than 0.8 % of the image's shorter side (at least
        4 px): frame edges and tray rims, not leaves.
    min_fraction : float
        Components smaller than this fraction of the largest one are not returned.
    fill_holes : bool
        Fill holes (insect damage, lesions, specular spots) inside each component; holes larger
        than a tenth of the component (soil between rosette leaves) stay open.
    remove_stem : bool
        Cut stems and petioles off each component (:func:`remove_stem`). Off by default: the
        leaves of a scan keep their petioles, which :func:`wiltfit.scan.find_base_tip` uses to
        find the base.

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

    _, mask, _ = _foreground(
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
    lab, n = ndimage.label(mask, structure=_EIGHT)
    if n == 0:
        return []
    comps = [lab == k for k in range(1, n + 1)]
    if remove_stem:
        box = None if roi is None else _check_roi(roi, *mask.shape)
        comps = [_remove_stem(c, box=box) for c in comps]
    sizes = np.array([int(c.sum()) for c in comps])
    order = np.argsort(sizes, kind="stable")[::-1]
    big = sizes[order[0]]
    return [comps[k] for k in order if sizes[k] > 0 and sizes[k] >= min_fraction * big]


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
    remove_stem: bool | None = None,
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
    remove_stem : bool, optional
        Cut a stem or petiole off the leaf (:func:`remove_stem`; a thin, long attachment that
        runs off to the image border or is uniform and blunt; the leaf's own thin tip stays).
        Default: on for a single leaf (``component="largest"`` or a ``seed``), the silhouette a
        fit compares a blade with; off for ``component="all"`` (a plant keeps its stems).

    Returns
    -------
    (H, W) bool
        True on the leaf. Backdrop, shadows, pots, carriers and cabinet frames are False.

    Raises
    ------
    WiltfitError
        Bad image or parameters (each named), or no foreground found at all.
    """
    return segment_leaf_with_stem(image, method=method, background=background, seed=seed, roi=roi, component=component, grabcut=grabcut, grabcut_iterations=grabcut_iterations, open_radius=open_radius, min_area=min_area, fill_holes=fill_holes, remove_stem=remove_stem)[0]


def segment_leaf_with_stem(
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
    remove_stem: bool | None = None,
) -> tuple[Bool[np.ndarray, "H W"], Bool[np.ndarray, "H W"]]:
    """Masks of the leaf in an image without its stem and with it, from one segmentation (a
    side view's fit needs the leaf, and where its stem meets it). Parameters are
    :func:`segment_leaf`'s (the same mask comes twice for ``component="all"`` or
    ``remove_stem=False``).

    Returns
    -------
    leaf, leaf_with_stem : (H, W) bool
        True on the leaf, and on the leaf with its stem kept.

    Raises
    ------
    WiltfitError
        As :func:`segment_leaf`.
    """
    from scipy import ndimage

    if component not in ("largest", "all"):
        raise WiltfitError(f"component must be 'largest' or 'all'; got {component!r}")
    img = load_image(image)
    h, w = img.shape[:2]
    if seed is not None:
        su, sv = _check_point(seed, "seed", h, w)
    _, mask, unlike, (loose, green, faint, score) = _foreground(
        img,
        method=method,
        background=background,
        roi=roi,
        grabcut=grabcut,
        grabcut_iterations=grabcut_iterations,
        open_radius=open_radius,
        min_area=min_area,
        fill_holes=fill_holes,
        with_levels=True,
    )
    if not mask.any():
        raise WiltfitError(
            f"no leaf found in the image (method {method!r}); try another method, a background "
            "colour, an roi, or check the photo"
        )
    if remove_stem is None:
        remove_stem = seed is not None or component == "largest"
    elif not isinstance(remove_stem, (bool, np.bool_)):
        raise WiltfitError(f"remove_stem must be True, False or None; got {remove_stem!r}")
    lab, n = ndimage.label(mask, structure=_EIGHT)
    if seed is not None:
        r, c = min(int(round(sv)), h - 1), min(int(round(su)), w - 1)
        k = lab[r, c]
        if k == 0:  # just off the leaf: the nearest component
            _, (iv, iu) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
            k = lab[iv[r, c], iu[r, c]]
        leaf = lab == k
    elif component == "all":
        return mask, mask
    else:
        leaf = lab == _largest_blade(lab, n, unlike)
        obstacles = None if unlike is None else _obstacles(unlike, leaf)
        if roi is None and _stem_alone(leaf, obstacles=obstacles):
            # the only piece is a stem: a leaf seen edge-on, thinner than the cleanup's seeds
            # and paler than the stem, may have been left out beside it
            blade = _thin_blade_beside(leaf, loose & ~leaf, green)
            if blade is not None:
                blade = _follow_thin_ends(blade | leaf, faint, score, _FOLLOW_STEPS) & ~leaf
                if fill_holes:
                    blade = _fill_holes(blade, _MAX_HOLE_FRACTION)
                if ndimage.label(blade | leaf, structure=_EIGHT)[1] == 1:
                    leaf = blade | leaf  # joined: the stem is cut off below, as any stem is
                    obstacles = None if unlike is None else _obstacles(unlike, leaf)
                else:
                    whole = blade | _detached_stem(blade, leaf)
                    return (blade if remove_stem else whole), whole
    whole = leaf
    if remove_stem:
        box = (0, 0, w, h) if roi is None else _check_roi(roi, h, w)
        if seed is not None:
            obstacles = None if unlike is None else _obstacles(unlike, whole)
        leaf = _remove_stem(whole, box=box, obstacles=obstacles)
        if seed is None and roi is None:
            # a stem the mask left out (brown, or cut off by a blurred junction): where it
            # meets the leaf is the base
            other = mask if unlike is None else (mask | unlike)
            whole = whole | _detached_stem(whole, other & ~whole, obstacles)
    return leaf, whole


#: px: a stem whose junction with the leaf blurred into a gap (or a brown stem, unlike the
#: backdrop but not green) is taken up to this far from the leaf, or up to
#: ``_STEM_GAP_WIDTHS`` of its own widths where that is farther.
_STEM_GAP_PX = 5.0
_STEM_GAP_WIDTHS = 3.0
_STEM_GAP_MAX_PX = 60.0
#: A stem's widest point along its centreline is at most this many times its median width (a
#: blade, even edge-on, narrows toward its tip).
_STEM_UNIFORM = 1.3


def _elongated(part: np.ndarray) -> float:
    """A piece's width (px: twice its largest inscribed radius, at least 1) if its centreline
    (its skeleton) is at least ``_STEM_MIN_ELONGATION`` of its widths long, else 0."""
    from skimage.morphology import skeletonize

    v, u = np.nonzero(part)
    sub = np.pad(part[v.min() : v.max() + 1, u.min() : u.max() + 1], 1)
    width = max(2.0 * float(_edt(sub).max()), 1.0)
    return width if float(skeletonize(sub).sum()) >= _STEM_MIN_ELONGATION * width else 0.0


def _stem_piece(part: np.ndarray, obstacles: np.ndarray | None = None) -> float:
    """The width (px) of ``part`` if it is a stem seen on its own: long and thin (at least
    ``_STEM_MIN_ELONGATION`` of its widths along its centreline) and leading away, to the
    image border or into an obstacle; 0 if it is not."""
    from scipy import ndimage

    v, u = np.nonzero(part)
    if v.size < 20:
        return 0.0
    h, w = part.shape
    border = v.min() <= 1 or u.min() <= 1 or v.max() >= h - 2 or u.max() >= w - 2
    into = not border and obstacles is not None and bool(
        (ndimage.binary_dilation(part, structure=_EIGHT, iterations=2) & obstacles).any())
    # the cheap test first: most pieces lead nowhere
    return _elongated(part) if (border or into) else 0.0


def _largest_blade(lab: np.ndarray, n: int, unlike: np.ndarray | None) -> int:
    """The label of the leaf among a mask's components: the largest, unless the largest is a
    stem on its own (a uniform strip leading off the image or into a pot) that comes within
    ``_STEM_GAP_MAX_PX`` of a smaller piece that is not one. The stem of a thin edge-on leaf,
    cut from it by a blurred junction, can outweigh the blade, and the blade's thin start may
    be lost to the segmentation, so its piece may begin some way off."""
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    sizes[0] = 0
    order = [int(k) for k in np.argsort(-sizes) if sizes[k] > 0]
    big = order[0]
    if len(order) < 2:
        return big
    part = lab == big
    if not _stem_alone(part, unlike):
        return big
    d = _edt(~part)
    for k in order[1:]:
        if sizes[k] < 0.1 * sizes[big]:
            break
        other = lab == k
        if float(d[other].min()) <= _STEM_GAP_MAX_PX and not _stem_piece(other):
            return k
    return big


def _stem_alone(part: np.ndarray, unlike: np.ndarray | None = None, *, obstacles: np.ndarray | None = None) -> bool:
    """Whether ``part`` is a stem on its own: a strip of uniform width (its widest point along
    its centreline at most ``_STEM_UNIFORM`` times its median width) leading off the image or
    into a pot (:func:`_stem_piece`). The pots are ``obstacles`` where given (the caller has
    them), else found in ``unlike``."""
    from skimage.morphology import skeletonize

    if obstacles is not None:
        width = _stem_piece(part, obstacles)
    else:
        # a pot is looked for (a full-image opening) only for a strip that does not reach the border
        width = _stem_piece(part)
        if not width and unlike is not None:
            width = _stem_piece(part, _obstacles(unlike, part))
    if not width:
        return False
    w_sk = 2.0 * _edt(part)[skeletonize(part)]
    return bool(w_sk.size) and float(w_sk.max()) <= _STEM_UNIFORM * float(np.median(w_sk))


#: A leaf left out beside a lone stem has at least this fraction of its pixels likely green
#: (``_Levels.grow``): a shadow or a tinted patch of backdrop has almost none.
_BESIDE_GREEN = 0.25


def _thin_blade_beside(stem: np.ndarray, loose: np.ndarray, green: np.ndarray) -> np.ndarray | None:
    """The leaf that the cleanup left out beside a lone ``stem``: the largest piece of the
    permissive level (``loose``, off the stem) within ``_STEM_GAP_MAX_PX`` of the stem that is
    at least ``_STEM_MIN_ELONGATION`` of its widths long, has ``_BESIDE_GREEN`` of its pixels
    ``green`` and is no stem itself (it ends freely). None if there is none."""
    from scipy import ndimage

    lab, n = ndimage.label(loose, structure=_EIGHT)
    if n == 0:
        return None
    d = _edt(~stem)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    hits = np.bincount(lab[green & loose], minlength=n + 1)
    best, size = 0, 0
    for k in np.unique(lab[(d <= _STEM_GAP_MAX_PX) & (lab > 0)]):
        if sizes[k] < 20 or sizes[k] <= size or hits[k] < _BESIDE_GREEN * sizes[k]:
            continue
        part = lab == k
        if not _elongated(part) or _stem_piece(part):
            continue
        best, size = int(k), int(sizes[k])
    return lab == best if best else None


def _detached_stem(leaf: np.ndarray, other: np.ndarray, obstacles: np.ndarray | None = None) -> np.ndarray:
    """A stem that the leaf's mask left out, with the pixels bridging the gap to the leaf; empty
    where there is none.

    ``other`` is foreground that is not the leaf: other pieces of the mask, and on a uniform
    backdrop whatever is clearly unlike it (a brown or grey stem is not green). The stem is its
    largest piece within ``_STEM_GAP_PX`` of the leaf, or ``_STEM_GAP_WIDTHS`` of its own
    widths (at most ``_STEM_GAP_MAX_PX``), that is long and thin (at least
    ``_STEM_MIN_ELONGATION`` of its widths long) and leads away, as :func:`remove_stem`'s stems
    do: to the image border or into an obstacle (a pot, a tray). A pot or a speck is not thin,
    and a piece of the leaf's own thin tip, cut off by the segmentation, ends freely. A stem
    that meets the leaf in places more than two of its widths apart is not taken.
    """
    from scipy import ndimage

    out = np.zeros_like(leaf)
    if not other.any():
        return out
    d_leaf = _edt(~leaf)
    lab, n = ndimage.label(other, structure=_EIGHT)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    best, size, best_width = 0, 0, 0.0
    for k in np.unique(lab[(d_leaf <= _STEM_GAP_MAX_PX) & (lab > 0)]):
        if sizes[k] < 20 or sizes[k] <= size:
            continue
        part = lab == k
        width = _stem_piece(part, obstacles)
        if not width or float(d_leaf[part].min()) > max(_STEM_GAP_PX, _STEM_GAP_WIDTHS * width):
            continue
        best, size, best_width = int(k), int(sizes[k]), width
    if not best:
        return out
    part = lab == best
    # the bridge: a disk over the gap where the stem comes nearest the leaf
    dd = np.where(part, d_leaf, np.inf)
    qv, qu = np.unravel_index(int(np.argmin(dd)), dd.shape)
    r = float(dd[qv, qu]) + 1.0
    vv, uu = np.ogrid[: leaf.shape[0], : leaf.shape[1]]
    bridge = (vv - qv) ** 2 + (uu - qu) ** 2 <= r * r
    stem = (part | bridge) & ~leaf
    # one junction: a stem that touches the leaf in two places (running past its edge) does
    # not say which is the base; touches within two of its widths of each other (its cut end
    # against a leaf's edge, a pixel apart here and there) are one junction
    contact = ndimage.binary_dilation(stem, structure=_EIGHT, iterations=2) & leaf
    if ndimage.label(contact, structure=_EIGHT)[1] != 1:
        cv, cu = np.nonzero(contact)
        if not cv.size or float(np.hypot(np.ptp(cv), np.ptp(cu))) > 2.0 * best_width:
            return out
    return stem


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

    m = check_mask(mask, "mask", min_pixels=1)
    H, W = m.shape
    edt = _edt(m)
    R = float(edt.max())
    border = np.zeros_like(m)
    border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
    if not (m & border).any():
        return m, None
    for r in range(1, max(1, int(max_width_ratio * R)) + 1):
        opened = disk_opening(m, r)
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
