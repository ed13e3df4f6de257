"""Leaf templates from flat scans (paper §4.1, "from a scanned image").

:func:`template_from_scan` turns a flat top-view scan (or photo) of one leaf into an
:class:`~wiltfit.outline.Outline` in the leaf frame: the leaf is segmented, its base and tip are
found (or given as pixels), the petiole is cut off at the base, the boundary is split at base and
tip into the two boundary curves and resampled into feature points, a midvein is traced midway
between them (or along the blade's centreline where the leaf curves), and a venation type is
chosen.

Frames. A flat scan looks along −Z: image right is +X and image *up* is +Y, so a scan pixel
``(u, v)`` maps to view coordinates ``(u, −v) / px_per_cm`` (cm). The leaf frame is that view
turned and moved (a rigid motion, no mirror) so the base is at the origin and the tip on +X; the
leaf's left (+Y) is then the side that lies counter-clockwise of the base→tip direction in the
view, i.e. on the left of an observer looking along the midvein from base to tip at the scan.

How the base and tip are found (:func:`find_base_tip`). If an end of the leaf's mirror-symmetry
axis sits in a notch, the base is the bottom of that sinus (cordate and lobed leaves; where a
petiole stub shows by its colour, there). Otherwise, of the two ends of the principal axis, the
base is the end whose thin stalk is straight while the other's curls (a drip tip dried or curled
into a hook), else the end that is brown or woody while the other is green (a petiole), else the
end of the leaf's one parallel-sided stalk (either of these two unless the secondary veins clearly
open toward that end: then it is the tip), else the end the secondary veins open toward is the
tip, else the end holding more of the leaf's area (tips are acute or acuminate more often than
bases). A petiole there (a stalk with parallel sides; the wedge of a cuneate base is blade) is
cut off and the base put where it met the blade. The tip is the physical end of the blade: the
point farthest from the base along paths inside it, so a curled tip is followed to its end; for
a nearly symmetric leaf told apart by shape alone, where the mirror axis leaves the blade, or
the apex of a pointed tip that runs on past it. Where the straight base→tip chord would leave
the blade (a curved leaf), the midvein follows the blade's centreline. This works on the shipped
scans (elongated, cordate and lobed leaves, at any turn); it can pick the wrong end of an
elliptic leaf whose base is not browner or broader than its tip — pass ``base=`` and ``tip=``
there.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float, UInt8

from ._errors import WiltfitError
from .images import check_pixel, check_points, load_image
from .outline import Outline
from .silhouette import disk_opening, edt as _edt

__all__ = ["ScanTemplate", "template_from_scan", "find_base_tip", "VENATIONS"]

VENATIONS = ("pinnate", "actinodromous")

# A leaf whose area is below this fraction of its convex hull is lobed (palmate/lobed leaves
# are actinodromous); entire elliptic to ovate blades score 0.93-0.99.
_LOBED_SOLIDITY = 0.88
# An axis end is a sinus (notch) if it lies this far (fraction of the leaf length) inside the
# convex hull.
_SINUS_DEPTH = 0.03
# The bottom of a sinus: the middle of the boundary stretch within this fraction of the
# leaf's length of its deepest point.
_SINUS_FLAT = 0.005
#: Once another rule has told the base's end, a notch at least this deep (as a fraction of the
#: leaf's length) within ``_NOTCH_NEAR`` of the end's extreme point holds the base.
_NOTCH_DEPTH = 0.015
_NOTCH_NEAR = 0.15
# ... and a petiole stub, told by its colour, is looked for within this fraction of it.
_SINUS_STUB = 0.03
# Petiole colour: an end whose greenness is below _BROWN of the blade's is brown or woody; the
# other end must be green (at least _GREEN of the blade's) for the rule to decide.
_BROWN = 0.3
_GREEN = 0.4
# ... measured on the end's pixels at least _MIDDLE of its greatest depth inside the leaf.
_MIDDLE = 0.6
_INNER_PX = 1.4
# A stalk at an end that ends at least _CURLED_DEG off the leaf's axis is a curled tip, if the
# stalk at the other end ends at least _CURL_MARGIN_DEG closer to it.
_CURLED_DEG = 60.0
_CURL_MARGIN_DEG = 40.0
# The tip: the middle of the boundary stretch within this fraction of the farthest distance.
_TIP_RUN = 0.01


@dataclass(frozen=True, eq=False)
class ScanTemplate:
    """A leaf template made from a flat scan.

    Attributes
    ----------
    outline : Outline
        The blade in the leaf frame, cm: base at the origin, tip on +X, left (+Y) and right (−Y)
        boundary curves base→tip, and the midvein.
    image : (H, W, 3) uint8
        The RGB scan (the texture for the mesh).
    mask : (H, W) bool
        The blade in the scan (the petiole, if any, cut off at the base): what ``outline``
        traces.
    leaf_mask : (H, W) bool
        The whole leaf as segmented, petiole included.
    venation : {"pinnate", "actinodromous"}
        Venation type for the skeleton generator.
    venation_kw : dict
        Suggested keyword arguments for that generator: for actinodromous leaves ``ends``, the
        lateral primaries' end points (cm, leaf frame; lobe tips, each visible from the base so
        the vein stays on the blade) and ``primaries``; empty for pinnate leaves.
    base_px, tip_px : (2,) float
        Base (petiole junction) and tip in the scan, ``(u, v)`` px.
    px_per_cm : float
        Scan scale.
    petiole_px : (k, 2) float
        Pixels of the petiole that was cut off, ordered from the base outward and thinned to
        about 20, ``(u, v)`` px (empty if no petiole was found or the base was given).
    """

    outline: Outline
    image: UInt8[np.ndarray, "H W 3"]
    mask: Bool[np.ndarray, "H W"]
    leaf_mask: Bool[np.ndarray, "H W"]
    venation: str
    base_px: Float[np.ndarray, "2"]
    tip_px: Float[np.ndarray, "2"]
    px_per_cm: float
    petiole_px: Float[np.ndarray, "k 2"] = field(default_factory=lambda: np.zeros((0, 2)))
    venation_kw: dict = field(default_factory=dict)

    def pixel_to_leaf(self, uv: Float[np.ndarray, "k 2"]) -> Float[np.ndarray, "k 2"]:
        """Scan pixels ``(u, v)`` → leaf-frame points ``(x, y)``, cm."""
        return _Frame(self.base_px, self.tip_px, self.px_per_cm).pixel_to_leaf(_check_points(uv, "uv"))

    def leaf_to_pixel(self, xy_cm: Float[np.ndarray, "k 2"]) -> Float[np.ndarray, "k 2"]:
        """Leaf-frame points ``(x, y)`` in cm → scan pixels ``(u, v)``."""
        return _Frame(self.base_px, self.tip_px, self.px_per_cm).leaf_to_pixel(_check_points(xy_cm, "xy_cm"))

    @property
    def length_cm(self) -> float:
        """Base-to-tip distance, cm."""
        return self.outline.length


def _check_points(p, name: str) -> np.ndarray:
    """Points ``(k, 2)``, or one point ``(2,)`` as ``(1, 2)``."""
    a = np.asarray(p)
    return check_points(a[None] if a.shape == (2,) else a, name)


def _check_pixel(p, name: str, h: int, w: int) -> np.ndarray | None:
    return None if p is None else check_pixel(p, name, (h, w), what="scan")


# ------------------------------------------------------------------------------------------
# base and tip


def _disk(r: int) -> np.ndarray:
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return x * x + y * y <= r * r


#: The ends of a leaf whose mirror axis is more than this far from its long axis are looked
#: for on the mirror axis (deg) ...
_MIRROR_ACROSS_DEG = 45.0
#: ... unless the leaf is nearly as symmetric across its long axis too (this mirror IoU or more).
_MIRROR_ALONG_IOU = 0.8


def _mirror_grid(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The mask on a coarse grid (about 160 px across: a mirror axis needs degrees, not pixels):
    ``(small, points, step)``, ``points`` its pixels' (u, v) in the mask's pixels."""
    h, w = mask.shape
    step = max(1, int(np.ceil(max(h, w) / 160)))
    small = mask[::step, ::step]
    sv, su = np.nonzero(small)
    return small, np.column_stack([su, sv]).astype(np.float64) * step, step


def _mirror_iou(mask: np.ndarray, c: np.ndarray, d: np.ndarray, grid=None) -> float:
    """IoU of the mask with its mirror image across the line through ``c`` along ``d``, on
    :func:`_mirror_grid` (``grid``, when it is at hand)."""
    small, sp, step = _mirror_grid(mask) if grid is None else grid
    q = sp - c
    refl = 2.0 * np.outer(q @ d, d) - q + c
    iu = np.round(refl[:, 0] / step).astype(int)
    iv = np.round(refl[:, 1] / step).astype(int)
    ok = (iu >= 0) & (iv >= 0) & (iu < small.shape[1]) & (iv < small.shape[0])
    hit = np.count_nonzero(small[iv[ok], iu[ok]])
    return hit / (2 * len(q) - hit)


def _symmetry_axis(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and unit direction (u, v) of the mask's best mirror axis."""
    v, u = np.nonzero(mask)
    pts = np.column_stack([u, v]).astype(np.float64)
    c = pts.mean(axis=0)
    grid = _mirror_grid(mask)
    cov = np.cov((pts - c).T)
    evals, evecs = np.linalg.eigh(cov)
    major = evecs[:, -1]
    base_angle = np.arctan2(major[1], major[0])
    best, best_dir = -1.0, major
    for da in np.radians(np.arange(-90.0, 90.0, 2.0)):
        a = base_angle + da
        d = np.array([np.cos(a), np.sin(a)])
        iou = _mirror_iou(mask, c, d, grid)
        # Prefer the long axis among near-equal mirrors (a round leaf is symmetric both ways).
        score = iou + 0.02 * abs(np.cos(da))
        if score > best:
            best, best_dir = score, d
    return c, best_dir


def _axis_ends(contour: np.ndarray, c: np.ndarray, d: np.ndarray, band: float):
    """Contour points nearest the axis line at each end: (index_plus, index_minus)."""
    q = contour - c
    along = q @ d
    across = np.abs(q @ np.array([-d[1], d[0]]))
    near = across <= band
    if near.sum() < 2:
        near = across <= 3 * band
    idx = np.flatnonzero(near)
    ip = idx[np.argmax(along[idx])]
    im = idx[np.argmin(along[idx])]
    return ip, im


def _hull_depth(points: np.ndarray, hull_pts: np.ndarray) -> np.ndarray:
    """Distance of points inside a convex polygon to its boundary."""
    import shapely

    ring = shapely.LinearRing(hull_pts)
    return shapely.distance(shapely.points(points), ring)


def find_base_tip(
    mask: Bool[np.ndarray, "H W"],
    image: UInt8[np.ndarray, "H W 3"] | None = None,
) -> tuple[Float[np.ndarray, "2"], Float[np.ndarray, "2"], dict]:
    """Find a leaf's base (petiole junction) and tip in a mask, ``(u, v)`` px.

    Rules, in order (see also the module docstring):

    1. **sinus** — if one end of the mirror-symmetry axis sits in a notch (more than 3 % of the
       leaf's length inside the convex hull), that is the base (cordate and lobed leaves): the
       middle of the notch's (often flat) bottom, or, where a petiole stub shows by its colour
       near the bottom, the stub (rule ``"sinus (petiole)"``).
    2. **curled tip** — otherwise, if both ends carry a thin stalk (at least 3 of its widths
       long) and one ends 60 degrees or more off the leaf's axis, at least 40 degrees more
       than the other, the curled one is a drip tip dried or curled into a hook, and the other
       end is the base. This comes before the colour, since a dried tip is brown like a
       petiole.
    3. **petiole colour** (needs ``image``) — otherwise the ends of the principal axis are
       compared: if the middle of the last 3 % of one (its pixels at least 0.6 of that end's
       greatest depth inside the leaf; an end with no pixel 1.4 px inside has no colour of its
       own, since a thin tip's pixels mix with the background) is brown or woody (greenness
       below 0.3 of the blade's) while the other is green (above 0.4 of it), the brown end
       carries the petiole and is the base. Two brown ends (a petiole and a dried tip) or a
       merely paler end (glare, a lesion) do not decide.
    3b. **petiole** — otherwise a leaf with exactly one thin, parallel-sided stalk has its
       base there.

       After 3 or 3b, where the secondary veins clearly open toward the end so chosen
       (:func:`_vein_slant` at least 0.2 that way), that end is the tip instead (a tip drawn
       out like a stalk, or darker than the base): ``info["rule"]`` is then ``"veins"`` and
       ``info["overruled"]`` the rule it overruled.
    3c. **veins** (needs ``image``) — otherwise, if the secondary veins clearly open toward one
       end (:func:`_vein_slant` at least 0.1 either way), that end is the tip.
    4. **blunt** — otherwise the end whose last 25 % holds more of the leaf's area is the base
       (tips are acute or acuminate more often than bases).

    A petiole at the base (the thin stalk an opening at a tenth of the blade's width removes,
    from where it is no wider than its own width on, if its sides are nearly parallel: the
    tapering wedge of a cuneate base is blade) is cut off, and the base is where it met the
    blade. The tip is the physical end of the blade: the boundary point farthest from the base
    along paths inside the blade (the middle of the boundary within 1 % of that distance), so
    that a curled tip is followed to its end; after rules 3c and 4 (a nearly symmetric leaf, its
    ends told apart by shape alone; a rounded tip's farthest point wanders with the pixels) it is
    where the mirror axis leaves the blade, and after rule 1 the farthest point the base sees in
    a straight line. Except after rule 2, a pointed tip that runs on past that point (an
    acuminate tip the axis meets on its side) is followed to its apex (:func:`_apex`).

    Returns
    -------
    base, tip : (2,) float
        ``(u, v)`` px, on the blade's boundary.
    info : dict
        ``"rule"`` (which rule decided), ``"petiole"`` and ``"blade"`` masks, and the scores.
    """
    import shapely
    from scipy import ndimage

    from .segmentation import green_index
    from .silhouette import Silhouette

    sil = Silhouette(mask)
    contour = sil.contours[0]
    v, u = np.nonzero(mask)
    pts = np.column_stack([u, v]).astype(np.float64)
    edt = _edt(mask)
    info: dict = {}

    # (1) sinus, on the mirror axis
    c_sym, d_sym = _symmetry_axis(mask)
    length_sym = float(np.ptp(contour @ d_sym))
    ip, im = _axis_ends(contour, c_sym, d_sym, band=max(2.0, 0.04 * length_sym))
    hull = np.asarray(shapely.convex_hull(shapely.MultiPoint(contour)).exterior.coords)
    depth = _hull_depth(np.array([contour[ip], contour[im]]), hull) / length_sym
    info["depth"] = depth
    base_end = None
    if max(depth) > _SINUS_DEPTH and min(depth) < 0.5 * max(depth):
        end = contour[ip] if depth[0] > depth[1] else contour[im]
        # The bottom of the notch, near where the axis meets it: the middle of the stretch of
        # boundary within _SINUS_FLAT of the deepest point (a sinus often has a
        # flat bottom, where the single deepest point wanders with the pixels).
        near = np.flatnonzero(np.linalg.norm(contour - end, axis=1) < 0.1 * length_sym)
        d_near = _hull_depth(contour[near], hull)
        deep = near[d_near >= d_near.max() - _SINUS_FLAT * length_sym]
        base_end = _middle_of_run(contour, deep, near[int(np.argmax(d_near))])
        info["rule"] = "sinus"
        if image is not None:
            # A petiole stub in the sinus shows by its colour: the junction is there.
            low = near[d_near >= d_near.max() - _SINUS_STUB * length_sym]
            stub = _least_green(image, mask, contour[low], max(2.0, 0.02 * length_sym))
            if stub is not None:
                base_end = stub
                info["rule"] = "sinus (petiole)"
    else:
        c = pts.mean(axis=0)
        evals, evecs = np.linalg.eigh(np.cov((pts - c).T))
        d = evecs[:, -1]
        if (abs(float(d @ d_sym)) < math.cos(math.radians(_MIRROR_ACROSS_DEG))
                and _mirror_iou(mask, c, d) < _MIRROR_ALONG_IOU):
            # a leaf mirror-symmetric across its long axis but not along it (a lobed leaf wider
            # than long, its side lobes farther apart than its base from its tip): its ends lie
            # on the mirror axis, its midvein, not on the long axis from lobe to lobe
            d = d_sym
            info["mirror_axis"] = True
        s = (pts - c) @ d
        lo, hi = float(s.min()), float(s.max())
        length = hi - lo
        ends = [pts[int(np.argmax(s))], pts[int(np.argmin(s))]]  # (+d end, -d end)
        sel = [s > hi - 0.03 * length, s < lo + 0.03 * length]
        decided = None
        # Of two stalks, a curled one is a tip: a petiole runs on along the midvein. Looked at
        # first, since a dried tip is brown like a petiole.
        turn = [_stalk_turn(mask, e, sgn * d) for e, sgn in zip(ends, (1.0, -1.0))]
        info["stalk_turn_deg"] = turn
        if None not in turn and max(turn) >= _CURLED_DEG and max(turn) - min(turn) >= _CURL_MARGIN_DEG:
            decided = int(np.argmin(turn))
            info["rule"] = "curled tip"
        if decided is None and image is not None:
            g = green_index(image)
            blade_g = float(np.median(g[mask]))
            # the colour along each end's middle: its outer pixels mix with the background,
            # which makes a thin green tip look pale
            depth = edt[v, u]
            g_end = []
            for k in sel:
                mid = k & (depth >= _MIDDLE * depth[k].max())
                # an end no pixel of which lies _INNER_PX inside has no colour of its own
                g_end.append(float(np.median(g[v[mid], u[mid]])) if depth[k].max() >= _INNER_PX else math.nan)
            info["green_ends"] = g_end
            # One end brown or woody, the other green: a petiole. (Two brown ends are a
            # petiole and a dried tip; a merely paler end is glare or a lesion.)
            lo_g, hi_g = sorted(g_end)
            if blade_g > 0 and math.isfinite(lo_g + hi_g) and lo_g < _BROWN * blade_g and hi_g >= _GREEN * blade_g:
                decided = int(np.argmin(g_end))
                info["rule"] = "petiole colour"
        stalk_end = _petiole_end(mask) if decided is None else None
        if stalk_end is not None:
            info["rule"] = "petiole"
        if image is not None and info.get("rule") in ("petiole colour", "petiole"):
            # A stalk or a brown end is the base unless the secondary veins clearly open
            # toward it: then it is the tip (an acuminate tip drawn out like a stalk, or a tip
            # darker than the base), and the veins tell the ends.
            slant = _vein_slant(mask, image, c, d, edt)
            info["vein_slant"] = slant
            side = (1.0 if decided == 0 else -1.0) if stalk_end is None else float(np.sign((stalk_end - c) @ d))
            if slant * side >= _VEIN_OVERRULE:
                info["overruled"] = info["rule"]
                decided = 1 if slant > 0 else 0
                stalk_end = None
                info["rule"] = "veins"
        if stalk_end is None and decided is None and image is not None:
            slant = _vein_slant(mask, image, c, d, edt)
            info["vein_slant"] = slant
            if abs(slant) >= _VEIN_SLANT:
                decided = 1 if slant > 0 else 0  # the tip at the +d end: the base at the other
                info["rule"] = "veins"
        if stalk_end is None and decided is None:
            area = [np.count_nonzero(s > hi - 0.25 * length), np.count_nonzero(s < lo + 0.25 * length)]
            info["end_area"] = area
            decided = int(np.argmax(area))
            info["rule"] = "blunt"
        base_end = ends[decided] if stalk_end is None else stalk_end
        if stalk_end is None:
            # a shallow sinus at the base's end (a cordate base too shallow to decide the end
            # by itself): the base is at its bottom, not on a lobe beside it. The end is looked
            # at both where the principal axis leaves the leaf and where the mirror axis does
            # (the nearer of its two ends), if that axis spans the leaf (one found askew leaves
            # it on a side): on a broad leaf the principal axis may run to a lobe's corner, far
            # from the sinus on the mirror axis.
            dist = np.linalg.norm(contour - base_end, axis=1)
            span = float(np.linalg.norm(contour[ip] - contour[im]))
            if span >= _AXIS_EXIT_REACH * float(dist.max()):
                sym_end = min((contour[ip], contour[im]), key=lambda e: float(np.linalg.norm(e - base_end)))
                dist = np.minimum(dist, np.linalg.norm(contour - sym_end, axis=1))
            near = np.flatnonzero(dist < _NOTCH_NEAR * length)
            d_near = _hull_depth(contour[near], hull)
            if near.size and float(d_near.max()) >= _NOTCH_DEPTH * length:
                deep = near[d_near >= d_near.max() - _SINUS_FLAT * length]
                base_end = _middle_of_run(contour, deep, near[int(np.argmax(d_near))])
                info["notch"] = True

    # Cut the petiole off: the thin part of the leaf at the base end.
    r = max(2, int(round(0.1 * float(edt.max()))))
    opened = disk_opening(mask, r)
    thin = mask & ~opened
    lab, n = ndimage.label(thin)
    length_all = float(np.ptp(pts @ (d_sym if info["rule"].startswith("sinus") else d)))
    petiole = np.zeros_like(mask)
    blade = mask
    base = base_end
    if n and not info["rule"].startswith("sinus"):
        dist = np.hypot(u - base_end[0], v - base_end[1])
        near = (dist < 0.05 * length_all) & thin[v, u]
        if near.any():
            k = int(np.bincount(lab[v[near], u[near]]).argmax())
            # only a stalk (parallel sides, at least as long as it is wide beyond the blade)
            cand = _stalk_part(lab == k, _edt(~opened))
            if cand is not None and cand.sum() < 0.1 * mask.sum():
                petiole = cand
                blade_lab, nb = ndimage.label(mask & ~petiole)
                sizes = np.bincount(blade_lab.ravel())
                sizes[0] = 0
                blade = blade_lab == int(np.argmax(sizes))
                contact = ndimage.binary_dilation(petiole, structure=_disk(1)) & blade
                if contact.any():
                    cv, cu = np.nonzero(contact)
                    base = np.array([cu.mean(), cv.mean()])
    bcont = Silhouette(blade).contours[0]
    base = bcont[int(np.argmin(np.linalg.norm(bcont - base, axis=1)))]
    if info["rule"].startswith("sinus"):
        tip = _visible_tip(bcont, base, 0.5)
        # a base deep in a narrow sinus or on a stub may see no more than its own corner: the
        # tip is then the far end along paths inside the blade
        if float(np.linalg.norm(tip - base)) < _SEEN_REACH * float(np.linalg.norm(bcont - base, axis=1).max()):
            tip = _far_tip(blade, bcont, base)
    elif info["rule"] in ("blunt", "veins"):
        # No petiole, no curl, base and tip told apart by shape or veins alone: the leaf is
        # nearly symmetric, and its tip is where the mirror axis leaves the blade (on a rounded
        # tip the farthest point wanders with the pixels).
        tip = _axis_exit(bcont, c_sym, d_sym, base)
        # a mirror axis found askew (a notched or lopsided blade) leaves it on a side: the tip
        # is at the leaf's far end
        reach = float(np.linalg.norm(bcont - base, axis=1).max())
        if float(np.linalg.norm(tip - base)) < _AXIS_EXIT_REACH * reach:
            tip = _far_tip(blade, bcont, base)
        # an acuminate tip runs on past where the axis leaves the blade (the axis meets one of
        # its sides): its apex
        tip = _apex(bcont, base, tip, _APEX_REACH)
    else:
        tip = _far_tip(blade, bcont, base)
        if info["rule"] != "curled tip":  # a hook is followed to its end, not its outer bend
            tip = _apex(bcont, base, tip, _APEX_REACH_FAR)
    info["petiole"] = petiole
    info["blade"] = blade
    return base, tip, info


#: A petiole is a stalk with nearly parallel sides: its area at least this fraction of its
#: length times its width (a tapering tip or lobe is about half).
_PETIOLE_FILL = 0.7

#: A tip where the mirror axis leaves the blade is taken if it is at least this fraction of the
#: blade's greatest reach from the base.
_AXIS_EXIT_REACH = 0.85
#: ... and the farthest point a sinus's base sees in a straight line if it is at least this
#: fraction of it.
_SEEN_REACH = 0.5
#: Base and tip (found or given) at least this fraction of the blade's greatest extent apart.
_MIN_BASE_TIP = 0.2

#: How far (a fraction of the base-tip distance) from a tip found where the mirror axis leaves
#: the blade, or farthest from the base along paths inside it, its apex is looked for.
_APEX_REACH = 0.1
_APEX_REACH_FAR = 0.02


def _apex(contour: np.ndarray, base: np.ndarray, tip: np.ndarray, reach: float) -> np.ndarray:
    """The blade's end beyond ``tip`` along the base→tip direction: of the boundary within
    ``reach`` (a fraction of the base-tip distance) of ``tip``, the point farthest along that
    direction (the middle of the run within half a pixel of it), if the blade is pointed there:
    it runs on at least as far as the blade is wide across the chord at ``tip``, and lies no
    farther to the side than it runs on, plus 2 px. A rounded tip (wide where the axis leaves
    it, its farthest point wandering with the pixels) and a notched one (its lobes lie to the
    sides) keep ``tip``."""
    tip = np.asarray(tip, float)
    chord = tip - np.asarray(base, float)
    L = float(np.linalg.norm(chord))
    if L <= 0:
        return tip
    d = chord / L
    near = np.flatnonzero(np.linalg.norm(contour - tip, axis=1) <= reach * L)
    if near.size == 0:
        return tip
    proj = (contour[near] - base) @ d
    i = int(np.argmax(proj))
    apex = _middle_of_run(contour, near[proj >= proj[i] - 0.5], near[i])
    on = float((apex - base) @ d) - L

    def lateral(p):  # signed distance from the chord's line, px
        return (p[..., 1] - base[1]) * d[0] - (p[..., 0] - base[0]) * d[1]

    side = abs(float(lateral(apex)))
    # the blade's width across the chord at ``tip``: a pointed tip is narrow there
    slab = np.abs((contour - base) @ d - L) <= 1.0
    width = float(np.ptp(lateral(contour[slab]))) if slab.sum() >= 2 else 0.0
    return apex if on > 0 and side <= on + 2.0 and on >= width else tip


#: A stalk's widths (pixels per 1-px step away from the blade; their 25th percentile) are at
#: least this fraction of their 75th percentile: nearly parallel sides. A tapering end (a
#: cuneate base, an acute tip) narrows steadily to a point.
_STALK_PARALLEL = 0.6
#: Where a stalk widens into the blade: its width beyond this multiple of its own (plus a pixel).
_STALK_WIDENS = 1.5


def _stalk_part(part: np.ndarray, beyond: np.ndarray) -> np.ndarray | None:
    """The stalk in a thin part of the leaf (what an opening removes at an end), or None.

    ``beyond`` is each pixel's distance from the opened blade. The part's width at each 1-px
    step of that distance is the count of its pixels there (its mean over three steps). A
    petiole keeps its width to its end; where it joins a tapering blade (a cuneate base) the
    width grows toward the blade. The stalk starts at the first step (from the blade) no wider
    than ``_STALK_WIDENS`` times its own width (the median over its outer half), and is taken if
    its sides are nearly parallel (``_STALK_PARALLEL``) and it is at least as long as it is
    wide; a part that only tapers to a point (the wedge of a cuneate base, with no petiole) is
    no stalk."""
    d = beyond[part]
    levels = np.floor(d).astype(int)
    width = np.bincount(levels).astype(float)
    top = len(width) - 1
    if top < 2:
        return None
    first = int(np.argmax(width > 0))
    # a stalk at a slant crosses the 1-px steps unevenly (6, 12, 6, 11, 5, ... px): the mean
    # over three steps evens that out
    if top + 1 - first >= 3:
        k = np.ones(3)
        width[first:] = np.convolve(width[first:], k, "same") / np.convolve(np.ones(top + 1 - first), k, "same")
    own = float(np.median(width[top // 2 : top]))  # the outer half, less the last (rounded) step
    # from the blade outward, the first step no wider than the stalk (a stalk's own far end
    # may widen again: the cut end, or a pulvinus)
    start = first + int(np.argmax(width[first : top + 1] <= _STALK_WIDENS * own + 1.0))
    stalk = width[start:top]
    if stalk.size < 2 or (top + 1 - start) < own:
        return None
    q25, q75 = np.percentile(stalk, [25, 75])
    if q25 < _STALK_PARALLEL * q75:
        return None
    out = np.zeros_like(part)
    out[part] = levels >= start
    return out


def _petiole_end(mask: np.ndarray):
    """The free end of the leaf's one petiole, if it has exactly one: a thin part (what an
    opening at a tenth of the blade's width removes) at least as long as it is wide beyond the
    blade, with nearly parallel sides (``_PETIOLE_FILL``) and under a tenth of the leaf's area.
    Tapering tips and lobes are not stalks; two stalks (a petiole and a drip tip) do not decide."""
    from scipy import ndimage

    edt = _edt(mask)
    r = max(2, int(round(0.1 * float(edt.max()))))
    opened = disk_opening(mask, r)
    if not opened.any():
        return None
    thin = mask & ~opened
    lab, n = ndimage.label(thin)
    beyond = _edt(~opened)
    total = int(mask.sum())
    found = []
    for k in range(1, n + 1):
        part = lab == k
        area = int(part.sum())
        if area >= 0.1 * total or area < 4:
            continue
        reach = float(beyond[part].max())
        width = 2.0 * float(edt[part].max())
        if reach >= width and area >= _PETIOLE_FILL * reach * width:
            v, u = np.nonzero(part)
            i = int(np.argmax(beyond[v, u]))
            found.append(np.array([float(u[i]), float(v[i])]))
    return found[0] if len(found) == 1 else None


#: The secondary veins' mean slant (see :func:`_vein_slant`) that decides which end is the tip.
_VEIN_SLANT = 0.1
#: ... and the slant toward the end a stalk or a brown end put the base at that makes that end
#: the tip instead.
_VEIN_OVERRULE = 0.2


def _vein_slant(mask: np.ndarray, image: np.ndarray, c: np.ndarray, d: np.ndarray, edt: np.ndarray) -> float:
    """Which way the secondary veins open: the mean, over the blade between the midvein and the
    margin, of the axial component (along ``d``) of the local vein direction taken pointing away
    from the midvein, weighted by how line-like the texture is there; in [-1, 1], positive when
    the veins open toward the +``d`` end.

    Secondaries leave the midvein at acute angles toward the tip, so the sign tells the tip's end
    where the outline cannot (an obovate leaf's broad end is its tip). The direction is the
    structure tensor's (gradients smoothed over 4 px), on the blade's middle 20-80 % of its
    length, 20-75 % of the way from the midvein to the margin, away from the margin's own edge
    (``edt``: the mask's distance transform, px).
    """
    from scipy import ndimage

    v, u = np.nonzero(mask)
    pts = np.column_stack([u, v]).astype(float)
    n = np.array([-d[1], d[0]])
    s, t = (pts - c) @ d, (pts - c) @ n
    length = max(float(np.ptp(s)), 1e-9)
    g = ndimage.gaussian_filter(np.asarray(image, float).mean(axis=2), 1.0)
    gu, gv = ndimage.sobel(g, axis=1), ndimage.sobel(g, axis=0)
    juu, jvv, juv = (ndimage.gaussian_filter(a, 4.0) for a in (gu * gu, gv * gv, gu * gv))
    pos = (s - s.min()) / length
    k = np.clip((pos * 20).astype(int), 0, 19)
    half = np.zeros(20)
    np.maximum.at(half, k, np.abs(t))
    rel = np.abs(t) / np.maximum(half[k], 1.0)
    depth = edt[v, u]
    sel = (rel > 0.2) & (rel < 0.75) & (pos > 0.2) & (pos < 0.8) & (depth > 12.0)
    if not sel.any():
        return 0.0
    vs, us = v[sel], u[sel]
    a, b, e = juu[vs, us], jvv[vs, us], juv[vs, us]
    # the veins run across the dominant gradient
    th = 0.5 * np.arctan2(2.0 * e, a - b) + 0.5 * np.pi
    vd = np.column_stack([np.cos(th), np.sin(th)])
    vd *= (np.sign(vd @ n) * np.sign(t[sel]))[:, None]  # pointing away from the midvein
    w = np.sqrt((a - b) ** 2 + 4.0 * e**2) / np.maximum(a + b, 1e-12)  # coherence
    return float(np.sum((vd @ d) * w) / max(float(np.sum(w)), 1e-12))


def _axis_exit(contour: np.ndarray, c: np.ndarray, d: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Where the axis through ``c`` along ``d`` first leaves the blade on the side away from
    ``base`` (the contour point nearest that crossing): a stray protrusion beyond it or a notch
    in a rounded end does not move it far."""
    import shapely

    d = np.asarray(d, float) * (1.0 if (np.asarray(c) - base) @ d >= 0 else -1.0)
    far = 2.0 * float(np.ptp(contour, axis=0).max())
    ray = shapely.LineString([c, c + far * d])
    hit = ray.intersection(shapely.LinearRing(contour))
    pts = np.array([g.coords[0] for g in getattr(hit, "geoms", [hit]) if not g.is_empty and g.geom_type == "Point"])
    if len(pts) == 0:
        return contour[int(np.argmax((contour - c) @ d))]
    first = pts[int(np.argmin(np.linalg.norm(pts - c, axis=1)))]
    return contour[int(np.argmin(np.linalg.norm(contour - first, axis=1)))]


def _least_green(image, mask, points, radius: float):
    """Of boundary ``points``, the one whose neighbourhood on the leaf (within ``radius`` px)
    is least green, if it is clearly less green (below _BROWN... _GREEN of the blade) than the
    blade: a petiole stub; else None."""
    from .segmentation import green_index

    g = green_index(image)
    blade_g = float(np.median(g[mask]))
    if blade_g <= 0 or len(points) == 0:
        return None
    r = int(np.ceil(radius))
    h, w = mask.shape
    score = []
    for p in points:
        u, v = int(round(p[0])), int(round(p[1]))
        sl = (slice(max(0, v - r), min(h, v + r + 1)), slice(max(0, u - r), min(w, u + r + 1)))
        on = mask[sl]
        score.append(float(np.median(g[sl][on])) if on.any() else np.inf)
    score = np.asarray(score)
    i = int(np.argmin(score))
    if score[i] >= 0.5 * blade_g:
        return None
    # the middle of the points as little green as that
    low = np.flatnonzero(score <= score[i] + 0.1 * blade_g)
    return points[low[int(np.argmin(np.abs(low - np.median(low))))]]


def _middle_of_run(contour: np.ndarray, idx: np.ndarray, seed: int) -> np.ndarray:
    """The middle (by arc length) of the run of consecutive contour indices in ``idx`` that
    holds ``seed`` (the contour is a closed ring)."""
    n = len(contour)
    keep = np.zeros(n, bool)
    keep[idx] = True
    lo = hi = seed
    while keep[(lo - 1) % n] and (seed - lo) < n:
        lo -= 1
    while keep[(hi + 1) % n] and (hi - seed) < n:
        hi += 1
    run = contour[np.arange(lo, hi + 1) % n]
    seg = np.linalg.norm(np.diff(run, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    return run[int(np.argmin(np.abs(arc - 0.5 * arc[-1])))]


def _coarse(mask: np.ndarray, size: int) -> tuple[np.ndarray, int, tuple[int, int]]:
    """The mask's bounding box in blocks of ``step`` x ``step`` px (a block is on if any of
    its pixels is, so thin parts stay connected), at most ``size`` blocks across; with the step
    and the box's corner ``(u0, v0)``."""
    v, u = np.nonzero(mask)
    v0, u0 = int(v.min()), int(u.min())
    sub = mask[v0 : v.max() + 1, u0 : u.max() + 1]
    step = max(1, int(np.ceil(max(sub.shape) / size)))
    sub = np.pad(sub, ((0, (-sub.shape[0]) % step), (0, (-sub.shape[1]) % step)))
    small = sub.reshape(sub.shape[0] // step, step, sub.shape[1] // step, step).any(axis=(1, 3))
    return small, step, (u0, v0)


def _far_tip(blade: np.ndarray, contour: np.ndarray, base: np.ndarray) -> np.ndarray:
    """The leaf's physical tip: the end of the blade farthest from the base along paths inside
    it (a tip that curls sideways, a drip tip dried into a hook, is followed to its end; the
    midvein then follows the leaf's centreline, not a straight line).

    Of the boundary points within 1 % of the greatest such distance, the middle of their
    stretch is taken: on a rounded tip the single farthest point wanders with the pixels.
    """
    from skimage.graph import MCP_Geometric

    # work at up to ~400 px across: the tip needs a few pixels, not every one
    small, step, (u0, v0) = _coarse(blade, 400)
    b = np.floor((np.asarray(base) - [u0, v0]) / step).astype(int)
    sv, su = np.nonzero(small)
    i = int(np.argmin(np.hypot(su - b[0], sv - b[1])))
    g, _ = MCP_Geometric(np.where(small, 1.0, np.inf)).find_costs([(sv[i], su[i])])
    g = np.where(small & np.isfinite(g), g, -1.0)
    # each boundary point takes the distance of its cell (or the nearest cell on the blade)
    cu = np.clip(np.floor((contour[:, 0] - u0) / step).astype(int), 0, small.shape[1] - 1)
    cv = np.clip(np.floor((contour[:, 1] - v0) / step).astype(int), 0, small.shape[0] - 1)
    gc = g[cv, cu]
    if np.all(gc < 0):
        return contour[int(np.argmax(np.linalg.norm(contour - base, axis=1)))]
    seed = int(np.argmax(gc))
    near = np.flatnonzero(gc >= (1.0 - _TIP_RUN) * gc[seed])
    return _middle_of_run(contour, near, seed)


def _stalk_turn(mask: np.ndarray, end: np.ndarray, outward: np.ndarray) -> float | None:
    """How far (degrees) the thin stalk at an end of the leaf has turned away from the leaf's
    axis (``outward``, (u, v), pointing off that end) where it ends; None if there is no stalk
    at least 3 of its widths long.

    A petiole runs on along the midvein; a drip tip dried or curled into a hook ends 60 degrees
    or more off it.
    """
    from scipy import ndimage
    from skimage.graph import MCP_Geometric

    edt = _edt(mask)
    r = max(2, int(round(0.1 * float(edt.max()))))
    opened = disk_opening(mask, r)
    thin = mask & ~opened
    lab, n = ndimage.label(thin, structure=np.ones((3, 3), bool))
    if n == 0:
        return None
    e = tuple(np.round(np.asarray(end)[::-1]).astype(int))
    gap, (iv, iu) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
    if gap[e] > 3.0:
        return None
    part = lab == lab[iv[e], iu[e]]
    start = ndimage.binary_dilation(mask & ~thin, structure=np.ones((3, 3), bool)) & part
    if not start.any():
        return None
    cost = np.where(part, 1.0, np.inf)
    mcp = MCP_Geometric(cost)
    g, _ = mcp.find_costs(np.argwhere(start))
    g = np.where(part & np.isfinite(g), g, -1.0)
    far = np.unravel_index(int(np.argmax(g)), g.shape)
    width = 2.0 * float(np.median(edt[part]))
    if g[far] < 3.0 * width:
        return None
    path = np.array(mcp.traceback(far), float)
    # the direction of its last sixth: a hook at the very end shows
    m = max(2, len(path) // 6)
    a, b = np.asarray(outward, float)[::-1], path[-1] - path[-1 - m]  # (v, u), like the path
    cos = a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-9)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _visible_tip(contour: np.ndarray, base: np.ndarray, margin: float = 1.5) -> np.ndarray:
    """The boundary point farthest from the base that the base sees along a straight line.

    The midvein runs straight from base to tip in the leaf frame, so it must stay on the blade;
    for a tip that curls sideways (a drip tip dried in a hook) this is where the curl begins.
    """
    import shapely

    # ``margin`` px inside the leaf margin, so the line stays on the blade after resampling
    poly = shapely.Polygon(contour).buffer(-margin)
    if poly.is_empty:
        poly = shapely.Polygon(contour)
    dist = np.linalg.norm(contour - base, axis=1)
    order = np.argsort(dist)[::-1]
    for start in range(0, len(order), 256):
        idx = order[start : start + 256]
        # Both ends lie on the margin: test the segment less 2 margins at each end.
        p = contour[idx]
        u = (p - base) / np.maximum(np.linalg.norm(p - base, axis=1, keepdims=True), 1e-9)
        lines = shapely.linestrings(np.stack([base + 2 * margin * u, p - 2 * margin * u], 1))
        ok = shapely.covers(poly, lines)
        if ok.any():
            return contour[idx[int(np.argmax(ok))]]
    return contour[order[0]]


# ------------------------------------------------------------------------------------------
# outline


def _resample_open(curve: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    out = np.column_stack([np.interp(t, s, curve[:, 0]), np.interp(t, s, curve[:, 1])])
    out[0], out[-1] = curve[0], curve[-1]
    return out


def _feature_points(curve: np.ndarray, n: int, keep_tol: float) -> np.ndarray:
    """Resample a curve to ``n`` points evenly in arc length, plus its sharp corners.

    Corners (lobe tips, sinus bottoms) that even spacing would cut are kept: the
    Douglas-Peucker vertices of the curve at tolerance ``keep_tol`` are merged in.
    """
    import shapely

    even = _resample_open(curve, n)
    corners = np.asarray(shapely.LineString(curve).simplify(keep_tol).coords)
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t_even = np.linspace(0.0, s[-1], n)

    def arc(p):
        return s[int(np.argmin(np.linalg.norm(curve - p, axis=1)))]

    t_corner = np.array([arc(p) for p in corners[1:-1]])
    spacing = s[-1] / max(n - 1, 1)
    pts = [(t, p) for t, p in zip(t_even, even)]
    for t, p in zip(t_corner, corners[1:-1]):
        if np.min(np.abs(t_even - t)) > 1e-3 * spacing:
            pts.append((t, p))
    pts.sort(key=lambda x: x[0])
    out = np.array([p for _, p in pts])
    keep = np.concatenate([[True], np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-9])
    return out[keep]


def _midvein(left: np.ndarray, right: np.ndarray, length: float, m: int, poly) -> np.ndarray:
    """Midvein from base (0, 0) to tip (L, 0): midway across the blade at each station."""
    import shapely

    xs = np.linspace(0.0, length, m)
    pts = [np.array([0.0, 0.0])]
    prev = 0.0
    for x in xs[1:-1]:
        line = shapely.LineString([(x, -10 * length), (x, 10 * length)])
        inter = poly.intersection(line)
        segs = [g for g in getattr(inter, "geoms", [inter]) if g.length > 0]
        if not segs:
            pts.append(np.array([x, prev]))
            continue
        best = min(segs, key=lambda g: abs(0.5 * (g.bounds[1] + g.bounds[3]) - prev))
        y = 0.5 * (best.bounds[1] + best.bounds[3])
        pts.append(np.array([x, y]))
        prev = y
    pts.append(np.array([length, 0.0]))
    mid = np.array(pts)
    # Smooth lightly (the blade's width wobbles with teeth and damage), ends fixed.
    if m > 4:
        k = np.array([0.25, 0.5, 0.25])
        for _ in range(3):
            mid[1:-1, 1] = np.convolve(mid[:, 1], k, mode="valid")
    line = shapely.LineString(mid)
    if not poly.buffer(1e-6 * length).covers(line):
        straight = np.column_stack([xs, np.zeros(m)])
        if poly.buffer(1e-6 * length).covers(shapely.LineString(straight)):
            return straight
    return mid


def _centreline(blade: np.ndarray, frame: "_Frame", m: int, poly) -> np.ndarray:
    """``m`` midvein points (cm, leaf frame) along the blade's centreline from base to tip.

    The path of least cost through the mask from the base to the tip, where a pixel costs
    the inverse square of its distance to the margin (so the path keeps to the middle of the
    blade), smoothed as far as it stays on the blade ``poly``, then resampled with
    :func:`wiltfit.venation.joints_along` so that no straight piece cuts a corner of the blade.
    """
    import shapely
    from scipy import ndimage
    from skimage.graph import MCP_Geometric

    from .venation import joints_along

    small, step, (u0, v0) = _coarse(blade, 500)
    lab, n = ndimage.label(small, structure=np.ones((3, 3), bool))
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    small = lab == int(np.argmax(sizes))
    edt = _edt(small)
    cost = np.where(small, 1.0 / (edt + 0.5) ** 2, np.inf)
    sv, su = np.nonzero(small)
    cells = np.column_stack([su * step + u0, sv * step + v0]).astype(float) + 0.5 * (step - 1)

    def cell(p):
        i = int(np.argmin(np.linalg.norm(cells - p, axis=1)))
        return (int(sv[i]), int(su[i]))

    a, b = cell(frame.base_px), cell(frame.tip_px)
    mcp = MCP_Geometric(cost)
    mcp.find_costs([a], [b])
    path = np.array(mcp.traceback(b), float)[:, ::-1] * step + [u0, v0] + 0.5 * (step - 1)
    path = np.vstack([frame.base_px, path, frame.tip_px])
    xy = frame.pixel_to_leaf(path)
    xy[0], xy[-1] = (0.0, 0.0), (float(np.linalg.norm(frame.pixel_to_leaf(frame.tip_px)[0])), 0.0)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0])
    xy = xy[keep]
    grown = poly.buffer(1e-6 * max(float(np.ptp(xy, axis=0).max()), 1e-300))
    best = xy
    # smooth the pixel staircase, ends fixed, as much as the blade allows
    for width in (9, 5, 3):
        if len(xy) <= width:
            continue
        k = np.ones(width) / width
        sm = xy.copy()
        for axis in (0, 1):
            padded = np.concatenate([np.full(width // 2, xy[0, axis]), xy[:, axis], np.full(width // 2, xy[-1, axis])])
            sm[:, axis] = np.convolve(padded, k, mode="valid")
        sm[0], sm[-1] = xy[0], xy[-1]
        if grown.covers(shapely.LineString(sm)):
            best = sm
            break
    pts = joints_along(best, m - 1, poly)
    pts[0], pts[-1] = xy[0], xy[-1]
    return pts


def _outline_from_ring(cont, ib, it, s, n_points, midvein_points, name, blade=None):
    """Split a counter-clockwise boundary ring (px) at base ``ib`` and tip ``it`` into an
    :class:`Outline` in the leaf frame (cm); returns it with the base and tip pixels.

    The midvein runs midway across the blade at each station along the base→tip chord; where
    that leaves the blade (a curved leaf, a tip curled into a hook), it follows the centreline
    of the ``blade`` mask instead (:func:`_centreline`)."""
    import shapely

    base_px, tip_px = cont[ib].copy(), cont[it].copy()
    # Contours run counter-clockwise on screen, which is counter-clockwise in the view frame
    # (u, -v) too: going from the base counter-clockwise passes the right (-Y) side first.
    if it > ib:
        right_px = cont[ib : it + 1]
        left_px = np.vstack([cont[it:], cont[: ib + 1]])[::-1]
    else:
        right_px = np.vstack([cont[ib:], cont[: it + 1]])
        left_px = cont[it : ib + 1][::-1]
    frame = _Frame(base_px, tip_px, s)
    left = frame.pixel_to_leaf(left_px)
    right = frame.pixel_to_leaf(right_px)
    length = float(np.linalg.norm(frame.pixel_to_leaf(tip_px)[0]))
    keep_tol = 0.75 / s  # 0.75 px
    left = _feature_points(left, n_points, keep_tol)
    right = _feature_points(right, n_points, keep_tol)
    left[0] = right[0] = (0.0, 0.0)
    left[-1] = right[-1] = (length, 0.0)
    ring = np.concatenate([right, left[::-1][1:-1]])
    poly = shapely.Polygon(ring)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
        if poly.geom_type != "Polygon":
            poly = max(getattr(poly, "geoms", [poly]), key=lambda g: g.area)
    mid = _midvein(left, right, length, midvein_points, poly)
    grown = poly.buffer(1e-6 * length)
    if blade is not None and not grown.covers(shapely.LineString(mid)):
        mid = _centreline(blade, frame, midvein_points, poly)
        if not grown.covers(shapely.LineString(mid)):
            # the centreline, found on a coarse grid, leaves the outline's polygon (its corners
            # kept within 0.75 px) by a pixel or less, at an end: kept on it
            mid = _kept_inside(mid, poly, midvein_points, 0.05 / s)
    outline = Outline(left, right, mid, name=name)
    try:
        outline.validate()
    except WiltfitError as e:
        raise WiltfitError(f"could not make an outline from the scan: {e}") from None
    return outline, base_px, tip_px


def _kept_inside(mid: np.ndarray, poly, m: int, eps: float) -> np.ndarray:
    """A polyline from the base to the tip (its ends on the margin) kept on the polygon ``poly``:
    each inner point outside ``poly`` shrunk by ``eps`` moves to the nearest point of that, and
    each segment that still leaves ``poly`` is replaced by the shortest path on it between the
    segment's ends, through the polygon's corners near them; then ``m`` points along the result
    that keep on the blade (:func:`wiltfit.venation.joints_along`), or the result itself where
    they do not."""
    import shapely
    from scipy.sparse.csgraph import shortest_path
    from shapely.ops import nearest_points

    from .venation import joints_along

    grown = poly.buffer(1e-6 * max(float(np.ptp(mid, axis=0).max()), 1e-300))
    inner = poly.buffer(-eps)
    mid = np.array(mid, float)
    if not inner.is_empty:
        for i in range(1, len(mid) - 1):
            q = shapely.Point(mid[i])
            if not inner.covers(q):
                mid[i] = nearest_points(inner, q)[0].coords[0]
    ring = np.asarray(poly.exterior.coords)[:-1]
    out = [mid[0]]
    for a, b in zip(mid[:-1], mid[1:]):
        if not grown.covers(shapely.LineString([a, b])):
            r = 2.0 * float(np.linalg.norm(b - a))
            near = ring[(np.linalg.norm(ring - a, axis=1) < r) | (np.linalg.norm(ring - b, axis=1) < r)]
            near = near[np.argsort(np.minimum(np.linalg.norm(near - a, axis=1), np.linalg.norm(near - b, axis=1)))[:40]]
            nodes = np.vstack([a, near, b])
            k = len(nodes)
            w = np.zeros((k, k))
            for u in range(k):
                for v in range(u + 1, k):
                    d = float(np.linalg.norm(nodes[u] - nodes[v]))
                    if d > 0 and grown.covers(shapely.LineString([nodes[u], nodes[v]])):
                        w[u, v] = w[v, u] = d
            dist, pred = shortest_path(w, directed=False, indices=0, return_predecessors=True)
            if np.isfinite(dist[k - 1]):
                path, v = [], int(pred[k - 1])
                while v > 0:
                    path.append(nodes[v])
                    v = int(pred[v])
                out.extend(path[::-1])
        out.append(b)
    pts = np.array(out)
    even = joints_along(pts, m - 1, poly)
    even[0], even[-1] = pts[0], pts[-1]
    return even if grown.covers(shapely.LineString(even)) else pts


class _Frame:
    """Scan pixels <-> leaf frame for a base and tip pixel and a scale (see ScanTemplate)."""

    def __init__(self, base_px, tip_px, px_per_cm):
        self.base_px = np.asarray(base_px, float)
        self.tip_px = np.asarray(tip_px, float)
        self.px_per_cm = float(px_per_cm)
        d = (self.tip_px - self.base_px) * np.array([1.0, -1.0])
        c, sn = d / np.linalg.norm(d)
        self.rot = np.array([[c, sn], [-sn, c]])  # view -> leaf frame

    def pixel_to_leaf(self, uv):
        view = (np.asarray(uv, float) - self.base_px) * np.array([1.0, -1.0]) / self.px_per_cm
        return view @ self.rot.T

    def leaf_to_pixel(self, xy):
        view = np.asarray(xy, float) @ self.rot
        return view * self.px_per_cm * np.array([1.0, -1.0]) + self.base_px


def template_from_scan(
    image,
    *,
    px_per_cm: float,
    base=None,
    tip=None,
    venation: str | None = None,
    n_points: int = 48,
    midvein_points: int = 21,
    mask: Bool[np.ndarray, "H W"] | None = None,
    name: str = "scan",
    **segment_kwargs,
) -> ScanTemplate:
    """Make a leaf template from a flat top-view scan of one leaf.

    Parameters
    ----------
    image : path or (H, W, 3) uint8
        The scan (RGB), one leaf flat on a plain background, seen from above (looking along −Z).
        A scan with several leaves gives the largest; pass ``roi=`` or ``seed=`` (see
        :func:`wiltfit.segmentation.segment_leaf`) to choose another.
    px_per_cm : float
        Scan scale, pixels per cm (a 600 dpi scan is 236.2 px/cm).
    base, tip : (u, v) px, optional
        Leaf base (petiole junction) and tip in the scan; found automatically when absent
        (:func:`find_base_tip`). A given base is snapped to the blade's boundary.
    venation : {"pinnate", "actinodromous"}, optional
        Override the venation type; by default actinodromous for lobed or cordate blades
        (solidity below 0.88, or the base in a sinus), otherwise pinnate.
    n_points : int
        Feature points per boundary curve, evenly spaced in arc length (sharp lobe tips and
        sinus bottoms are kept as extra points).
    midvein_points : int
        Feature points on the midvein.
    mask : (H, W) bool, optional
        Use this leaf mask instead of segmenting the image.
    name : str
        Label for the outline; default the file's name for a path, else ``"scan"``.
    **segment_kwargs
        Passed to :func:`wiltfit.segmentation.segment_leaf`.

    Returns
    -------
    ScanTemplate

    Raises
    ------
    WiltfitError
        Bad image, scale, pixels or options; no leaf in the scan; or an outline that cannot be
        made (e.g. base and tip given at the same point).
    """
    import shapely
    from scipy import ndimage

    from .segmentation import segment_leaf
    from .images import check_mask
    from .silhouette import Silhouette

    img = load_image(image)
    if name == "scan" and isinstance(image, (str, os.PathLike)):
        name = Path(image).stem
    h, w = img.shape[:2]
    try:
        s = float(px_per_cm)
    except (TypeError, ValueError):
        raise WiltfitError(f"px_per_cm must be a positive number; got {px_per_cm!r}") from None
    if not np.isfinite(s) or s <= 0:
        raise WiltfitError(f"px_per_cm must be a positive number; got {px_per_cm!r}")
    if venation is not None and venation not in VENATIONS:
        raise WiltfitError(f"venation must be one of {VENATIONS}; got {venation!r}")
    for nm, val, lo in (("n_points", n_points, 4), ("midvein_points", midvein_points, 2)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
            raise WiltfitError(f"{nm} must be an integer >= {lo}; got {val!r}")
    base = _check_pixel(base, "base", h, w)
    tip = _check_pixel(tip, "tip", h, w)
    if mask is None:
        # The petiole stays in the mask: find_base_tip cuts it off at the base and keeps it.
        segment_kwargs.setdefault("remove_stem", False)
        leaf = segment_leaf(img, **segment_kwargs)
    else:
        leaf = check_mask(mask, "mask", min_size=2, min_pixels=0, integers=True)
        if leaf.shape != (h, w):
            raise WiltfitError(f"mask must have the scan's shape {(h, w)}; got {leaf.shape}")
        lab, n = ndimage.label(leaf)
        if n == 0:
            raise WiltfitError("mask is empty: no leaf to make a template from")
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        leaf = ndimage.binary_fill_holes(lab == int(np.argmax(sizes)))
    if leaf.sum() < 50:
        raise WiltfitError(f"the leaf in the scan has only {int(leaf.sum())} px; too small")

    auto_base, auto_tip, info = find_base_tip(leaf, img)
    blade = info["blade"] if base is None else leaf
    petiole = info["petiole"] if base is None else np.zeros_like(leaf)
    cont = Silhouette(blade).contours[0]
    if base is None:
        base = auto_base
    ib = int(np.argmin(np.linalg.norm(cont - base, axis=1)))
    if tip is None:
        # The physical tip (a curled tip followed to its end; the midvein follows the leaf's
        # centreline where the straight chord would leave the blade).
        tip = auto_tip if base is auto_base else _far_tip(blade, cont, cont[ib])
    it = int(np.argmin(np.linalg.norm(cont - tip, axis=1)))
    if ib == it or np.linalg.norm(cont[it] - cont[ib]) < 2.0:
        raise WiltfitError("base and tip fall on the same point of the leaf boundary")
    apart, across = float(np.linalg.norm(cont[it] - cont[ib])), float(np.linalg.norm(np.ptp(cont, axis=0)))
    if apart < _MIN_BASE_TIP * across:
        raise WiltfitError(
            f"base and tip are {apart:.0f} px apart on a leaf {across:.0f} px across: "
            "give the leaf's base and tip pixels (base=, tip=; --template-base, --template-tip)"
        )
    outline, base_px, tip_px = _outline_from_ring(cont, ib, it, s, n_points, midvein_points, name, blade)

    vkw: dict = {}
    if venation is None:
        solidity = float(blade.sum()) / max(
            float(shapely.convex_hull(shapely.MultiPoint(cont)).area), 1.0
        )
        lobed = solidity < _LOBED_SOLIDITY or info.get("rule", "").startswith("sinus")
        venation = "actinodromous" if lobed else "pinnate"
        if lobed:
            ends = _lateral_ends(outline, per_side=2)
            if ends is None:
                # Primaries radiate from the base; if the base sees no lateral part of the
                # blade (a pointed base; a ragged margin lowered the solidity), the leaf is
                # pinnate.
                venation = "pinnate"
            else:
                vkw = {"primaries": len(ends) + 1, "ends": ends}
    elif venation == "actinodromous":
        ends = _lateral_ends(outline, per_side=2)
        if ends is not None:
            vkw = {"primaries": len(ends) + 1, "ends": ends}

    centre = np.zeros((0, 2))
    if petiole.any():
        v, u = np.nonzero(petiole)
        pts = np.column_stack([u, v]).astype(np.float64)
        order = np.argsort(np.linalg.norm(pts - base_px, axis=1))
        centre = pts[order[:: max(1, len(order) // 20)]]
    return ScanTemplate(
        outline=outline, image=img, mask=blade, leaf_mask=leaf, venation=venation,
        base_px=base_px, tip_px=tip_px, px_per_cm=s, petiole_px=centre, venation_kw=vkw,
    )


def _lateral_ends(outline: Outline, per_side: int) -> np.ndarray | None:
    """End points for lateral primaries of an actinodromous leaf, cm (leaf frame).

    On each side, the sector between 15 degrees from the midvein and the widest angle at which
    the base still sees the blade is split into ``per_side`` equal sectors; each primary ends
    at the farthest boundary point of its sector visible from the base (on lobed leaves, the
    lobe tips). Ordered L1, R1, L2, R2, … from the midvein outward.
    """
    import shapely

    poly = outline.shapely()
    inner = poly.buffer(-1e-3 * outline.length)
    ring = np.concatenate([outline.right, outline.left[::-1][1:-1]])
    ring = ring[np.linalg.norm(ring, axis=1) > 1e-9 * outline.length]
    lines = shapely.linestrings(np.stack([np.zeros_like(ring) + 1e-6 * ring, ring], 1))
    visible = shapely.covers(poly.buffer(1e-6 * outline.length), lines)
    # Segments hugging the margin count only if their inner part is on the blade too.
    visible &= shapely.covers(inner, shapely.points(0.98 * ring))
    ang = np.degrees(np.arctan2(ring[:, 1], ring[:, 0]))
    dist = np.linalg.norm(ring, axis=1)
    out = {}
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        a = sgn * ang
        ok = visible & (a > 15.0) & (a < 170.0)
        if not ok.any():
            return None
        hi = float(a[ok].max())
        edges = np.linspace(15.0, hi + 1e-9, per_side + 1)
        for i in range(per_side):
            sel = ok & (a >= edges[i]) & (a <= edges[i + 1])
            if not sel.any():
                return None
            j = np.flatnonzero(sel)[int(np.argmax(dist[sel]))]
            out[(i, side)] = ring[j]
    return np.array([out[(i, sd)] for i in range(per_side) for sd in ("L", "R")])
