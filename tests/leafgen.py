"""leafgen — an independent generator of synthetic leaf photos with known 3D truth.

Purpose
-------
wiltfit's accuracy tests must not commit the *inverse crime* (testing an inverse method on data
made by its own forward model).  This module is a small world of its own that shares **no code**
with wiltfit: its own outlines, mesh, wilting law, rasteriser, texture, photo composition, real-scan
segmentation and point-cloud sampler.  It imports only numpy, scipy, OpenCV, PIL and shapely.

Conventions (the same as wiltfit's, because they define how truth is compared)
-------------------------------------------------------------------------------
* Units cm and degrees.  Right-handed world, +Z up.  A flat leaf at rest lies in the XY plane, base
  (petiole junction) at the origin, midvein along +X, tip at (L, 0, 0), +Y on the leaf's left.
* Images are (H, W, 3) uint8 RGB; pixel (u, v) = (column, row), v grows downward.  Masks (H, W) bool.
  ``image_size`` arguments are **(width, height)** in pixels (so (960, 720) gives arrays of shape
  (720, 960, 3)).
* Side view looks along +Y: u = u0 + s X, v = v0 - s Z.  Top view and flat scan look along -Z:
  u = u0 + s X, v = v0 - s Y.  s = px_per_cm, (u0, v0) the pixel of the base.  Pixel centres are
  at integer (u, v); a pixel covers [u-0.5, u+0.5] x [v-0.5, v+0.5].

The wilting law (deliberately *not* wiltfit's eq. (1))
------------------------------------------------------
A flat point (x, y) is mapped to 3D by a ribbon model (:func:`deform`):

1. The midvein is an inextensible rod parameterised by arc length s = x, bending in its vertical
   plane.  Its tangent turns down by theta(s) = Theta * F(s / L) where Theta = ``bend_deg`` is the
   total turn from base to tip and F is one of
   ``uniform`` F(u) = u (constant curvature), ``cantilever`` F(u) = 1 - (1 - u)^(p+1)
   (curvature kappa0 (1 - s/L)^p, largest at the base, like a loaded cantilever) or ``tip``
   F(u) = u^(p+1) (curvature rising toward the tip), p = ``exponent``.  The centreline is
   c(s) = (s - int_0^s (1 - cos theta), 0, -int_0^s sin theta), so |c'(s)| = 1 exactly.
   Parts with s < 0 (cordate lobes behind the base) and s > L continue straight.
2. The cross-section at s is twisted about the rod tangent by psi(s) = ``twist_deg`` * clip(s/L, 0, 1).
3. The lateral coordinate y is bent about the midvein along a planar curve of unit speed: each
   half-blade leaves the midrib at the fold angle alpha (``fold_left_deg`` for y > 0,
   ``fold_right_deg`` for y < 0, positive = up, a V-fold) and then turns at constant curvature c
   (``curl_left_per_cm`` / ``curl_right_per_cm``, positive = edges curl up, negative = edges
   droop), so a(y) = y cos(alpha + c y / 2) sinc(c y / 2), b(y) = y sin(alpha + c y / 2) sinc(c y / 2):
   lateral arc length is preserved exactly.
4. A rigid pose at the base: world = Rz(yaw) Ry(-pitch) Rx(roll) @ local (pitch > 0 lifts the tip
   before bending; yaw is the azimuth about +Z).

With all parameters zero the map is exactly the identity (x, y) -> (x, y, 0).

Real-scan outlines and textures
-------------------------------
``tests/data/photos/tree_leaf_scan_single_01.jpg`` / ``_02.jpg`` (flatbed scans on off-white
paper, A4 at 100 dpi, so 100 / 2.54 px/cm) and ``soybean_leaflet_blue_bg_pliman.jpg`` (blue
background) are segmented with a plain threshold (paper: dark or saturated pixels are leaf; blue
background: pixels that are greener or redder than blue), the largest component is kept and its
holes filled.  Tip and base are the two ends of the longest axis (the farthest pair of hull
points).  Which end is the base is decided by the *petiole*: along the axis, the width profile of
each end zone (0.5 %–3 % of the length) is measured and the end whose thin stalk is **wider** is
the base (the petiole stub of both tree scans is ~19 px wide, their acuminate/drip tips 7–9 px).
The soybean leaflet has a blunt tip, which defeats that rule, so its base is given as a hint
("bottom", checked by eye).  The petiole stub is then cut off where the width first exceeds 1.6x
the stalk width; the base (petiole junction) is the middle of that cut.

Main API
--------
:func:`make_case`, :func:`make_flat_case`, :class:`LeafCase`, :class:`Wilt`, :func:`deform`,
:func:`leaf_traits`, :func:`sample_points`, :func:`render_real_scan_top_view`,
:func:`segment_leaf`, :func:`real_leaf`, :func:`rasterize`.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
from PIL import Image
from scipy import ndimage as ndi
from scipy.spatial import Delaunay

__all__ = [
    "OUTLINES",
    "TEXTURES",
    "LeafCase",
    "Outline",
    "RealLeaf",
    "Wilt",
    "deform",
    "leaf_traits",
    "make_case",
    "make_flat_case",
    "make_mesh",
    "make_outline",
    "rasterize",
    "real_leaf",
    "render_real_scan_top_view",
    "sample_points",
    "segment_leaf",
]

PHOTOS = Path(__file__).resolve().parent / "data" / "photos"

#: Outline families.  ``scan01`` / ``scan02`` are the real flat-leaf scans.
OUTLINES: tuple[str, ...] = (
    "elliptic",
    "ovate",
    "obovate",
    "lanceolate",
    "cordate",
    "lobed",
    "scan01",
    "scan02",
)
#: Texture sources.  ``drawn`` paints green with veins in leaf coordinates; the others sample a real leaf.
TEXTURES: tuple[str, ...] = ("drawn", "scan01", "scan02", "soybean")

#: Real leaves: file, base hint (None = decided by the petiole rule), px/cm of the source (None = unknown).
_REAL: dict[str, tuple[str, str | None, float | None]] = {
    "scan01": ("tree_leaf_scan_single_01.jpg", None, 100.0 / 2.54),
    "scan02": ("tree_leaf_scan_single_02.jpg", None, 100.0 / 2.54),
    "soybean": ("soybean_leaflet_blue_bg_pliman.jpg", "bottom", None),
}

_VIEWS = ("side", "top")


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------


def _rngs(seed: int, n: int = 10) -> list[np.random.Generator]:
    """Independent, reproducible streams: changing one option does not shift the other draws."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(n)]


def _resample_chain(pts: np.ndarray, spacing: float) -> np.ndarray:
    """Resample an open polyline at equal arc length (endpoints kept exactly)."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    d = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(math.ceil(d[-1] / spacing)))
    t = np.linspace(0.0, d[-1], n + 1)
    out = np.stack([np.interp(t, d, pts[:, 0]), np.interp(t, d, pts[:, 1])], axis=1)
    out[0], out[-1] = pts[0], pts[-1]
    return out


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _hsv_to_rgb(h_deg: float, s: float, v: float) -> np.ndarray:
    c = v * s
    hp = (h_deg % 360.0) / 60.0
    x = c * (1 - abs(hp % 2 - 1))
    r, g, b = [(c, x, 0), (x, c, 0), (0, c, x), (0, x, c), (x, 0, c), (c, 0, x)][int(hp) % 6]
    m = v - c
    return np.array([r + m, g + m, b + m])


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """Zero-mean, unit-ish smooth random field of the given shape (bicubic upsampled white noise)."""
    h, w = shape
    ch = max(2, int(round(cells * h / max(h, w))) + 1)
    cw = max(2, int(round(cells * w / max(h, w))) + 1)
    small = rng.standard_normal((ch, cw)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


# ----------------------------------------------------------------------------------------------
# real leaves: segmentation, ends, petiole
# ----------------------------------------------------------------------------------------------


def segment_leaf(rgb: np.ndarray) -> np.ndarray:
    """Mask of the single leaf in a photo on a plain light (paper/white/grey) or saturated blue
    background: threshold, largest component, holes filled.  ``rgb`` is (H, W, 3) uint8."""
    img = np.asarray(rgb)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    s = hsv[..., 1].astype(np.int16)
    v = hsv[..., 2].astype(np.int16)
    r, g, b = (img[..., k].astype(np.int16) for k in range(3))
    h, w = s.shape
    k = max(2, min(h, w) // 100)
    border = np.concatenate([img[k, :], img[-1 - k, :], img[:, k], img[:, -1 - k]]).astype(float)
    bb = np.median(border, axis=0)
    if bb[2] > bb[0] + 40 and bb[2] > bb[1] + 20:  # blue background
        m = (g > b + 15) | (r > b + 15)
    else:  # light, unsaturated background
        bg_v = np.median(np.max(border, axis=1))
        m = (v < min(170, bg_v - 45)) | (s > 70)
    lab, n = ndi.label(m)
    if n == 0:
        return np.zeros((h, w), bool)
    sizes = ndi.sum_labels(m, lab, index=np.arange(1, n + 1))
    return ndi.binary_fill_holes(lab == (int(np.argmax(sizes)) + 1))


@dataclass(frozen=True, eq=False)
class RealLeaf:
    """A segmented real leaf image.  Pixel coordinates (u, v)."""

    name: str
    path: Path
    rgb: np.ndarray  # (H, W, 3) uint8
    mask: np.ndarray  # (H, W) bool, the whole leaf including the petiole stub
    blade_mask: np.ndarray  # (H, W) bool, petiole stub cut off
    base_px: np.ndarray  # (2,) petiole junction
    tip_px: np.ndarray  # (2,)
    stalk_end_px: np.ndarray  # (2,) far end of the petiole stub (the base end of the longest axis)
    background_rgb: np.ndarray  # (3,) median background colour
    px_per_cm: float | None  # of the source image, when known
    filled_rgb: np.ndarray  # (H, W, 3) uint8: leaf colours, outside pixels filled by the nearest leaf pixel

    @property
    def length_px(self) -> float:
        return float(np.hypot(*(self.tip_px - self.base_px)))

    def frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Image directions (u, v) of the leaf's +X (base -> tip) and +Y (left, seen from above)."""
        ex = (self.tip_px - self.base_px) / self.length_px
        ey = np.array([ex[1], -ex[0]])
        return ex, ey


def _axis_profile(mask: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Pixels of ``mask`` in the frame of the axis a -> b: (t along, w across, length, axis, lateral)."""
    vs, us = np.nonzero(mask)
    p = np.stack([us, vs], axis=1).astype(float)
    L = float(np.hypot(*(b - a)))
    ax = (b - a) / L
    lat = np.array([-ax[1], ax[0]])
    t = (p - a) @ ax
    w = (p - a) @ lat
    return t, w, L, ax, lat


def _stalk(t: np.ndarray, w: np.ndarray, L: float):
    """Width profile of the end zone starting at t = 0: (stalk width, junction t, stalk lateral centre)."""
    step = max(2.0, 0.0025 * L)
    edges = np.arange(0.0, 0.08 * L + step, step)
    idx = np.digitize(t, edges) - 1
    sel = (idx >= 0) & (idx < len(edges) - 1)
    widths = np.zeros(len(edges) - 1)
    centres = np.zeros(len(edges) - 1)
    for k in range(len(edges) - 1):
        wk = w[sel & (idx == k)]
        if wk.size:
            widths[k] = wk.max() - wk.min() + 1.0
            centres[k] = 0.5 * (wk.max() + wk.min())
    mids = 0.5 * (edges[:-1] + edges[1:])
    zone = (mids >= 0.005 * L) & (mids <= 0.03 * L)
    stalk_w = float(np.median(widths[zone]))
    j = np.nonzero((mids > 0.005 * L) & (widths > 1.6 * stalk_w))[0]
    kj = int(j[0]) if j.size else int(np.searchsorted(mids, 0.03 * L))
    t_j = float(edges[kj])
    centre = float(np.median(centres[zone]))
    return stalk_w, t_j, centre


@functools.lru_cache(maxsize=8)
def real_leaf(name: str) -> RealLeaf:
    """Load and segment one of the shipped real leaves (``scan01``, ``scan02``, ``soybean``)."""
    fname, hint, ppc = _REAL[name]
    path = PHOTOS / fname
    rgb = np.asarray(Image.open(path).convert("RGB"))
    mask = segment_leaf(rgb)
    cnts, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = max(cnts, key=cv2.contourArea)[:, 0, :].astype(float)
    hull = cv2.convexHull(c.astype(np.float32))[:, 0, :].astype(float)
    d = np.linalg.norm(hull[:, None] - hull[None], axis=-1)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    e1, e2 = hull[i], hull[j]
    t, w, L, ax, lat = _axis_profile(mask, e1, e2)
    s1 = _stalk(t, w, L)
    s2 = _stalk(L - t, -w, L)
    if hint == "bottom":
        first_is_base = e1[1] > e2[1]
    else:
        first_is_base = s1[0] >= s2[0]
    if first_is_base:
        base_end, tip, (_, t_j, centre) = e1, e2, s1
        t_b, axb, latb = t, ax, lat
    else:
        base_end, tip, (_, t_j, centre) = e2, e1, s2
        t_b, axb, latb = L - t, -ax, -lat
    base = base_end + t_j * axb + centre * latb
    vs, us = np.nonzero(mask)
    blade = np.zeros_like(mask)
    keep = t_b >= t_j
    blade[vs[keep], us[keep]] = True
    lab, n = ndi.label(blade)
    if n > 1:
        sizes = ndi.sum_labels(blade, lab, index=np.arange(1, n + 1))
        blade = lab == (int(np.argmax(sizes)) + 1)
    bgpix = rgb[~ndi.binary_dilation(mask, iterations=10)]
    background = np.median(bgpix, axis=0)
    # colours for texture sampling: eroded leaf, every other pixel takes its nearest leaf pixel
    core = ndi.binary_erosion(mask, iterations=2)
    _, (ii, jj) = ndi.distance_transform_edt(~core, return_indices=True)
    filled = rgb[ii, jj]
    return RealLeaf(
        name=name,
        path=path,
        rgb=rgb,
        mask=mask,
        blade_mask=blade,
        base_px=base,
        tip_px=tip.copy(),
        stalk_end_px=base_end.copy(),
        background_rgb=background,
        px_per_cm=ppc,
        filled_rgb=filled,
    )


# ----------------------------------------------------------------------------------------------
# outlines
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Outline:
    """A flat leaf outline in the leaf frame (cm): base at the origin, tip at (L, 0).

    ``chains`` are two fine polylines base -> tip (left side, y >= 0 mostly) and tip -> base (right
    side); their concatenation is the closed boundary.  ``veins`` says how to paint veins
    (``pinnate`` or ``palmate`` with ``primary_deg`` directions from the base)."""

    name: str
    length_cm: float
    chains: tuple[np.ndarray, np.ndarray]
    veins: str = "pinnate"
    primary_deg: tuple[float, ...] = (0.0,)
    params: dict[str, float] = field(default_factory=dict)

    @property
    def ring(self) -> np.ndarray:
        return np.concatenate([self.chains[0], self.chains[1][1:-1]])

    @property
    def polygon(self) -> shapely.Polygon:
        return shapely.Polygon(self.ring)


def _profile_outline(name, L, W, a, b, asym, rng) -> Outline:
    t = 0.5 * (1.0 - np.cos(np.linspace(0.0, math.pi, 801)))
    f = t**a * (1.0 - t) ** b
    f /= f.max()
    wav = 1.0 + 0.012 * np.sin(2 * math.pi * (rng.uniform(3, 7) * t + rng.uniform(0, 1)))
    left = np.stack([t * L, 0.5 * W * (1 + asym) * f * wav], axis=1)
    right = np.stack([t * L, -0.5 * W * (1 - asym) * f], axis=1)[::-1]
    left[0] = right[-1] = (0.0, 0.0)
    left[-1] = right[0] = (L, 0.0)
    return Outline(name, L, (left, right), "pinnate", (0.0,),
                   {"width_cm": W, "base_exp": a, "tip_exp": b, "asymmetry": asym})


def _polar_outline(name, L, r_of_phi, phi_max, ky, asym, veins, primary) -> Outline:
    phi = np.linspace(-phi_max, phi_max, 2401)
    r = r_of_phi(phi)
    r = r / r_of_phi(np.array([0.0]))[0]
    x = L * r * np.cos(phi)
    y = L * r * np.sin(phi) * ky * np.where(phi > 0, 1 + asym, 1 - asym)
    pts = np.stack([x, y], axis=1)
    mid = len(phi) // 2
    pts[0] = pts[-1] = (0.0, 0.0)
    pts[mid] = (L, 0.0)
    left = pts[mid:][::-1].copy()  # base -> tip along y > 0 (phi from phi_max down to 0)
    right = pts[: mid + 1][::-1].copy()  # tip -> base along y < 0
    return Outline(name, L, (left, right), veins, primary, {"y_scale": ky, "asymmetry": asym})


def make_outline(name: str, rng: np.random.Generator, length_cm: float | None = None) -> Outline:
    """A random outline of family ``name`` (see :data:`OUTLINES`), length 6–16 cm unless given."""
    L = float(length_cm) if length_cm is not None else float(rng.uniform(6.0, 16.0))
    asym = float(rng.uniform(-0.06, 0.06))
    if name == "elliptic":
        return _profile_outline(name, L, L / rng.uniform(1.7, 2.6), rng.uniform(0.5, 0.8),
                                rng.uniform(0.5, 0.8), asym, rng)
    if name == "ovate":
        return _profile_outline(name, L, L / rng.uniform(1.4, 2.1), rng.uniform(0.45, 0.75),
                                rng.uniform(1.0, 1.5), asym, rng)
    if name == "obovate":
        return _profile_outline(name, L, L / rng.uniform(1.5, 2.4), rng.uniform(1.0, 1.5),
                                rng.uniform(0.45, 0.7), asym, rng)
    if name == "lanceolate":
        return _profile_outline(name, L, L / rng.uniform(3.5, 6.0), rng.uniform(0.8, 1.1),
                                rng.uniform(1.3, 2.0), asym, rng)
    if name == "cordate":
        gamma = math.radians(rng.uniform(15, 40))
        pmax = math.pi - gamma
        q = rng.uniform(0.5, 0.9)
        m, sig = rng.uniform(0.0, 0.35), rng.uniform(0.2, 0.4)

        def r_c(phi):
            psi = phi * math.pi / pmax
            return (0.5 * (1 + np.cos(psi))) ** q * (1 + m * np.exp(-((phi / sig) ** 2)))

        ky = rng.uniform(0.65, 1.0)
        prim = [0.0, 40.0, -40.0, 80.0, -80.0, 120.0, -120.0]
        o = _polar_outline(name, L, r_c, pmax, ky, asym, "palmate", tuple(prim))
        return dataclasses.replace(o, params={**o.params, "sinus_half_angle_deg": math.degrees(gamma)})
    if name == "lobed":
        n = int(rng.integers(3, 6))
        gamma = math.radians(rng.uniform(15, 35))
        pmax = math.pi - gamma
        if n == 3:
            ps = math.radians(rng.uniform(50, 70))
            lobes = [(0.0, 1.0), (ps, rng.uniform(0.7, 0.9)), (-ps, rng.uniform(0.7, 0.9))]
        else:
            ps = math.radians(rng.uniform(38, 50))
            a1, a2 = rng.uniform(0.7, 0.9), rng.uniform(0.4, 0.6)
            lobes = [(0.0, 1.0), (ps, a1), (-ps, a1 * rng.uniform(0.92, 1.0))]
            if n == 5:
                lobes += [(2 * ps, a2), (-2 * ps, a2 * rng.uniform(0.92, 1.0))]
            else:
                side = 1.0 if rng.uniform() < 0.5 else -1.0
                lobes += [(side * 2 * ps, a2)]
        wl = 0.8 * ps
        depth = rng.uniform(0.3, 0.5)
        sharp = rng.uniform(0.5, 0.8)

        def r_l(phi):
            psi = phi * math.pi / pmax
            acc = (depth * np.sqrt(np.clip(0.5 * (1 + np.cos(psi)), 0, 1))) ** 4
            for c, amp in lobes:
                bump = amp * np.clip(1 - np.abs(phi - c) / wl, 0, 1) ** sharp
                acc = acc + bump**4
            return acc**0.25

        ky = rng.uniform(0.85, 1.1)
        prim = tuple(math.degrees(math.atan2(ky * math.sin(c), math.cos(c))) for c, _ in lobes)
        o = _polar_outline(name, L, r_l, pmax, ky, asym, "palmate", prim)
        return dataclasses.replace(o, params={**o.params, "lobes": float(n), "sinus_depth": depth})
    if name in ("scan01", "scan02"):
        rl = real_leaf(name)
        ex, ey = rl.frame()
        cnts, _ = cv2.findContours(rl.blade_mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
        c = max(cnts, key=cv2.contourArea)[:, 0, :].astype(float)
        q = c - rl.base_px
        xy = np.stack([q @ ex, q @ ey], axis=1)
        mirrored = bool(rng.uniform() < 0.5)
        if mirrored:  # mirror for variety
            xy[:, 1] *= -1
        xy *= L / rl.length_px
        # smooth the pixel staircase a little (3-point running mean)
        xy = (np.roll(xy, 1, 0) + 2 * xy + np.roll(xy, -1, 0)) / 4
        ib = int(np.argmin(np.hypot(*xy.T)))
        it = int(np.argmin(np.hypot(xy[:, 0] - L, xy[:, 1])))
        xy[ib] = (0.0, 0.0)
        xy[it] = (L, 0.0)
        xy = np.roll(xy, -ib, axis=0)
        it = (it - ib) % len(xy)
        c1 = xy[: it + 1]
        c2 = np.concatenate([xy[it:], xy[:1]])
        if c1[:, 1].mean() < 0:  # chain 0 along the left (+Y) side
            c1, c2 = c2[::-1].copy(), c1[::-1].copy()
        return Outline(name, L, (c1, c2), "pinnate", (0.0,), {"source_length_px": rl.length_px,
                                                          "mirrored": float(mirrored)})
    raise ValueError(f"unknown outline {name!r}; choose one of {OUTLINES}")


# ----------------------------------------------------------------------------------------------
# mesh
# ----------------------------------------------------------------------------------------------


def make_mesh(outline: Outline, target_triangles: int = 2000, rng: np.random.Generator | None = None):
    """Triangulate an outline: hexagonal grid inside + resampled boundary, Delaunay, triangles kept
    when centroid and edge midpoints lie inside (so none crosses a sinus); boundary edges missing
    from the triangulation are split until it conforms.  Returns (flat_xy (V,2), faces (F,3) CCW,
    boundary ring (B,2))."""
    rng = rng if rng is not None else np.random.default_rng(0)
    poly0 = outline.polygon
    A = poly0.area
    h = math.sqrt(2.0 * A / (math.sqrt(3.0) * 0.5 * target_triangles))
    hb = 0.6 * h
    c1 = _resample_chain(outline.chains[0], hb)
    c2 = _resample_chain(outline.chains[1], hb)
    ring = np.concatenate([c1, c2[1:-1]])
    xmin, ymin, xmax, ymax = shapely.Polygon(ring).bounds
    off = rng.uniform(0, 1, 2) * h
    ys = np.arange(ymin - h + off[1], ymax + h, h * math.sqrt(3) / 2)
    pts = []
    for k, yy in enumerate(ys):
        xs = np.arange(xmin - h + off[0] + (0.5 * h if k % 2 else 0.0), xmax + h, h)
        pts.append(np.stack([xs, np.full_like(xs, yy)], axis=1))
    grid = np.concatenate(pts)
    for _ in range(8):
        poly = shapely.Polygon(ring)
        inside = shapely.contains_xy(poly, grid[:, 0], grid[:, 1])
        g = grid[inside]
        g = g[shapely.distance(shapely.points(g), poly.exterior) > 0.45 * h]
        allp = np.concatenate([ring, g])
        tri = Delaunay(allp).simplices
        P = allp[tri]
        cen = P.mean(axis=1)
        ok = shapely.contains_xy(poly, cen[:, 0], cen[:, 1])
        polyb = poly.buffer(1e-7 * h)
        for a_, b_ in ((0, 1), (1, 2), (2, 0)):
            mid = 0.5 * (P[:, a_] + P[:, b_])
            ok &= shapely.contains_xy(polyb, mid[:, 0], mid[:, 1])
        tri = tri[ok]
        nb = len(ring)
        e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
        ekeys = set((e[:, 0] * (len(allp) + 1) + e[:, 1]).tolist())
        bi = np.arange(nb)
        bj = (bi + 1) % nb
        bk = np.minimum(bi, bj) * (len(allp) + 1) + np.maximum(bi, bj)
        missing = np.array([k not in ekeys for k in bk.tolist()])
        if not missing.any():
            break
        new = []
        for k in range(nb):
            new.append(ring[k])
            if missing[k]:
                new.append(0.5 * (ring[k] + ring[(k + 1) % nb]))
        ring = np.array(new)
    used = np.unique(tri)
    remap = -np.ones(len(allp), int)
    remap[used] = np.arange(len(used))
    xy = allp[used]
    faces = remap[tri]
    p = xy[faces]
    cross = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (
        p[:, 2, 0] - p[:, 0, 0])
    faces[cross < 0] = faces[cross < 0][:, [0, 2, 1]]
    return xy, faces.astype(np.int64), ring


def mesh_area(xy: np.ndarray, faces: np.ndarray) -> float:
    p = xy[faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    return float(0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum())


# ----------------------------------------------------------------------------------------------
# wilting law
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Wilt:
    """Parameters of leafgen's wilting law (see the module docstring) and the rigid base pose."""

    profile: str = "uniform"  # 'uniform' | 'cantilever' | 'tip'
    bend_deg: float = 0.0  # total downward turn of the midvein tangent, base -> tip
    exponent: float = 1.0  # p of the curvature profile
    twist_deg: float = 0.0  # twist of the cross-section about the midvein at the tip (linear in s)
    fold_left_deg: float = 0.0  # V-fold at the midrib, y > 0 half (positive = up)
    fold_right_deg: float = 0.0
    curl_left_per_cm: float = 0.0  # lateral curvature, y > 0 half (positive = edges curl up)
    curl_right_per_cm: float = 0.0
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0  # base inclination, positive = tip up before bending
    roll_deg: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def rotation(self) -> np.ndarray:
        return (_rot_z(math.radians(self.yaw_deg)) @ _rot_y(-math.radians(self.pitch_deg))
                @ _rot_x(math.radians(self.roll_deg)))


def _theta(u: np.ndarray, w: Wilt) -> np.ndarray:
    """Tangent turn theta at normalised arc length u = s / L (radians), u clipped to [0, 1]."""
    T = math.radians(w.bend_deg)
    u = np.clip(u, 0.0, 1.0)
    if w.profile == "uniform":
        F = u
    elif w.profile == "cantilever":
        F = 1.0 - (1.0 - u) ** (w.exponent + 1.0)
    elif w.profile == "tip":
        F = u ** (w.exponent + 1.0)
    else:
        raise ValueError(f"unknown bending profile {w.profile!r}")
    return T * F


def _kappa(u: np.ndarray, w: Wilt, L: float) -> np.ndarray:
    """Curvature (1/cm) of the midvein at u = s / L (0 outside [0, 1])."""
    T = math.radians(w.bend_deg)
    inside = (u >= 0) & (u <= 1)
    uc = np.clip(u, 0.0, 1.0)
    if w.profile == "uniform":
        dF = np.ones_like(uc)
    elif w.profile == "cantilever":
        dF = (w.exponent + 1.0) * (1.0 - uc) ** w.exponent
    else:
        dF = (w.exponent + 1.0) * uc**w.exponent
    return np.where(inside, T * dF / L, 0.0)


_NODES = 4096


def _centreline(s: np.ndarray, L: float, w: Wilt) -> np.ndarray:
    """c(s) in the pre-pose frame: (s - int(1 - cos th), 0, -int sin th); exact for th = 0."""
    s = np.asarray(s, float)
    if w.bend_deg == 0.0:
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=-1)
    u_n = np.linspace(0.0, 1.0, _NODES + 1)
    hu = 1.0 / _NODES

    def f(u):
        th = _theta(u, w)
        return np.stack([1.0 - np.cos(th), np.sin(th)], axis=-1)

    # cumulative Simpson on each node interval
    fa, fm, fb = f(u_n[:-1]), f(u_n[:-1] + 0.5 * hu), f(u_n[1:])
    seg = (fa + 4 * fm + fb) * (hu / 6.0)
    G = np.concatenate([np.zeros((1, 2)), np.cumsum(seg, axis=0)])
    u = np.clip(s / L, 0.0, 1.0)
    k = np.minimum((u * _NODES).astype(int), _NODES - 1)
    u0 = u_n[k]
    du = u - u0
    part = (f(u0) + 4 * f(u0 + 0.5 * du) + f(u)) * (du / 6.0)[..., None]
    I = (G[k] + part) * L  # integrals over [0, min(max(s,0),L)] in cm
    th_end = math.radians(w.bend_deg)
    extra = np.maximum(s - L, 0.0)
    sc = np.clip(s, None, L)
    x = sc - I[..., 0] + extra * math.cos(th_end)
    z = -I[..., 1] - extra * math.sin(th_end)
    return np.stack([x, np.zeros_like(x), z], axis=-1)


def _lateral(y: np.ndarray, w: Wilt) -> tuple[np.ndarray, np.ndarray]:
    """Cross-section curve (a, b) of unit speed in y; a = in-plane lateral, b = up."""
    y = np.asarray(y, float)
    left = y >= 0
    al = np.where(left, math.radians(w.fold_left_deg), math.radians(w.fold_right_deg))
    c = np.where(left, w.curl_left_per_cm, w.curl_right_per_cm)
    ya = np.abs(y)
    half = 0.5 * c * ya
    sc = np.sinc(half / math.pi)
    a = ya * np.cos(al + half) * sc
    b = ya * np.sin(al + half) * sc
    return np.where(left, a, -a), b


def deform(flat_xy: np.ndarray, length_cm: float, wilt: Wilt) -> np.ndarray:
    """Map flat leaf points (N, 2) cm to 3D world points (N, 3) cm with leafgen's wilting law."""
    xy = np.asarray(flat_xy, float)
    s, y = xy[:, 0], xy[:, 1]
    L = float(length_cm)
    c = _centreline(s, L, wilt)
    th = _theta(s / L, wilt)
    th = np.where(s <= 0, 0.0, th)
    psi = math.radians(wilt.twist_deg) * np.clip(s / L, 0.0, 1.0)
    cth, sth = np.cos(th), np.sin(th)
    cps, sps = np.cos(psi), np.sin(psi)
    zero = np.zeros_like(th)
    Y0 = np.stack([zero, np.ones_like(th), zero], axis=-1)
    U0 = np.stack([sth, zero, cth], axis=-1)
    lat = cps[:, None] * Y0 + sps[:, None] * U0
    up = -sps[:, None] * Y0 + cps[:, None] * U0
    a, b = _lateral(y, wilt)
    p = c + a[:, None] * lat + b[:, None] * up
    R = wilt.rotation
    return p @ R.T


def _min_stretch(flat_xy: np.ndarray, L: float, w: Wilt) -> float:
    """Smallest stretch factor along s of the ribbon (<= 0 means the blade folds through itself)."""
    s, y = flat_xy[:, 0], flat_xy[:, 1]
    a, b = _lateral(y, w)
    psi = math.radians(w.twist_deg) * np.clip(s / L, 0.0, 1.0)
    k = _kappa(s / L, w, L)
    return float(np.min(1.0 + k * (a * np.sin(psi) + b * np.cos(psi))))


def random_wilt(rng: np.random.Generator, flat_xy: np.ndarray, L: float) -> Wilt:
    """Random wilt: gentle/medium/strong bends, folds/curls and a rigid pose, never folded through."""
    cat = rng.choice(["gentle", "medium", "strong"], p=[0.35, 0.35, 0.30])
    bend = {"gentle": (0.0, 25.0), "medium": (25.0, 70.0), "strong": (70.0, 150.0)}[str(cat)]
    profile = str(rng.choice(["uniform", "cantilever", "tip"]))
    hwl = max(float(flat_xy[:, 1].max()), 1e-3)
    hwr = max(float(-flat_xy[:, 1].min()), 1e-3)
    curl_total = math.radians(rng.uniform(-60, 60))
    fold = rng.uniform(-12, 25)
    w = Wilt(
        profile=profile,
        bend_deg=float(rng.uniform(*bend)),
        exponent=float(rng.uniform(0.5, 2.0)),
        twist_deg=float(rng.uniform(-25, 25)) if rng.uniform() < 0.5 else 0.0,
        fold_left_deg=float(fold + rng.uniform(-4, 4)),
        fold_right_deg=float(fold + rng.uniform(-4, 4)),
        curl_left_per_cm=float(curl_total * rng.uniform(0.85, 1.15) / hwl),
        curl_right_per_cm=float(curl_total * rng.uniform(0.85, 1.15) / hwr),
        yaw_deg=float(rng.uniform(-25, 25)),
        pitch_deg=float(rng.uniform(-10, 30)),
        roll_deg=float(rng.uniform(-6, 6)),
    )
    for _ in range(12):
        if _min_stretch(flat_xy, L, w) > 0.35:
            break
        w = dataclasses.replace(
            w,
            fold_left_deg=0.7 * w.fold_left_deg,
            fold_right_deg=0.7 * w.fold_right_deg,
            curl_left_per_cm=0.7 * w.curl_left_per_cm,
            curl_right_per_cm=0.7 * w.curl_right_per_cm,
            twist_deg=0.7 * w.twist_deg,
            bend_deg=0.9 * w.bend_deg,
        )
    return w


# ----------------------------------------------------------------------------------------------
# traits
# ----------------------------------------------------------------------------------------------


def projected_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Area (cm^2) of the union of the triangles projected onto the XY plane."""
    p = vertices[faces][:, :, :2]
    a2 = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (
        p[:, 2, 0] - p[:, 0, 0])
    scale = max(float(np.ptp(p[..., 0])), float(np.ptp(p[..., 1])), 1e-9)
    keep = np.abs(a2) > 1e-12 * scale**2
    if not keep.any():
        return 0.0
    rings = np.concatenate([p[keep], p[keep][:, :1]], axis=1)
    polys = shapely.polygons(rings)
    flat = bool(np.all(np.abs(vertices[:, 2]) == 0.0))
    if flat and np.all(a2[keep] > 0):
        # a flat, consistently oriented mesh: the union is the sum (no overlaps possible)
        return float(0.5 * a2[keep].sum())
    return float(shapely.union_all(polys).area)


def leaf_traits(vertices: np.ndarray, faces: np.ndarray, flat_xy: np.ndarray, length_cm: float,
                tip_xyz: np.ndarray) -> dict[str, float]:
    """Truth traits of a 3D leaf whose base is at the origin."""
    d = np.asarray(tip_xyz, float)
    proj = projected_area(vertices, faces)
    flat = mesh_area(flat_xy, faces)
    return {
        "tip_drop_cm": float(-d[2]),
        "droop_angle_deg": float(math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1])))),
        "projected_area_cm2": proj,
        "flat_area_cm2": flat,
        "projected_area_ratio": proj / flat,
        "length_cm": float(length_cm),
    }


# ----------------------------------------------------------------------------------------------
# rasteriser
# ----------------------------------------------------------------------------------------------


def rasterize(uv: np.ndarray, depth: np.ndarray, faces: np.ndarray, shape: tuple[int, int],
              ss: int = 4):
    """Antialiased z-buffered rasterisation of triangles.

    ``uv`` (V, 2) pixel coordinates (pixel centres at integers), ``depth`` (V,) larger = nearer,
    ``shape`` (H, W).  Each pixel is sampled on an ss x ss grid.  Returns ``(coverage, win, tri,
    bary)``: coverage (H, W) float in [0, 1]; ``win`` = (u0, v0, w, h) the pixel window rendered;
    ``tri`` (h, w) the index of the nearest triangle at a representative covered sample of each
    pixel (-1 where uncovered); ``bary`` (h, w, 3) its barycentric coordinates."""
    H, W = shape
    cov = np.zeros((H, W), np.float32)
    uv = np.asarray(uv, float)
    lo = np.floor(uv.min(axis=0)).astype(int) - 1
    hi = np.ceil(uv.max(axis=0)).astype(int) + 1
    u0, v0 = max(lo[0], 0), max(lo[1], 0)
    u1, v1 = min(hi[0], W - 1), min(hi[1], H - 1)
    if u1 < u0 or v1 < v0:
        return cov, (0, 0, 0, 0), np.full((0, 0), -1, np.int32), np.zeros((0, 0, 3))
    ww, wh = u1 - u0 + 1, v1 - v0 + 1
    gx = (uv[:, 0] - u0 + 0.5) * ss - 0.5  # sample index coordinates: sample (i, j) at (gx=j, gy=i)
    gy = (uv[:, 1] - v0 + 0.5) * ss - 0.5
    gw, gh = ww * ss, wh * ss
    P = np.stack([gx, gy], axis=1)[faces]  # (F, 3, 2)
    Z = np.asarray(depth, float)[faces]
    x0, y0 = P[:, 0, 0], P[:, 0, 1]
    x1, y1 = P[:, 1, 0], P[:, 1, 1]
    x2, y2 = P[:, 2, 0], P[:, 2, 1]
    area2 = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
    good = np.abs(area2) > 1e-12
    inv = np.where(good, 1.0 / np.where(good, area2, 1.0), 0.0)
    # barycentric l_k = A_k x + B_k y + C_k
    A = np.stack([(y1 - y2), (y2 - y0), (y0 - y1)], axis=1) * inv[:, None]
    B = np.stack([(x2 - x1), (x0 - x2), (x1 - x0)], axis=1) * inv[:, None]
    C = np.stack([x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0], axis=1) * inv[:, None]
    Zx = (A * Z).sum(axis=1)
    Zy = (B * Z).sum(axis=1)
    Zc = (C * Z).sum(axis=1)
    i0 = np.maximum(np.ceil(P[..., 0].min(axis=1)), 0).astype(np.int64)
    i1 = np.minimum(np.floor(P[..., 0].max(axis=1)), gw - 1).astype(np.int64)
    j0 = np.maximum(np.ceil(P[..., 1].min(axis=1)), 0).astype(np.int64)
    j1 = np.minimum(np.floor(P[..., 1].max(axis=1)), gh - 1).astype(np.int64)
    eps = -1e-9
    todo = np.nonzero(good & (i1 >= i0) & (j1 >= j0))[0]
    nw, nh = (i1 - i0 + 1)[todo], (j1 - j0 + 1)[todo]
    key = nh * (int(nw.max(initial=0)) + 1) + nw
    srt = np.argsort(key, kind="stable")
    todo, nw, nh, key = todo[srt], nw[srt], nh[srt], key[srt]
    # vectorised over runs of triangles with the same bounding-box size (no padding); barycentric
    # coordinates l0, l1 evaluated in float32 in each box's local frame, l2 = 1 - l0 - l1
    Cl = C + A * i0[:, None] + B * j0[:, None]
    A32, B32, C32 = A.astype(np.float32), B.astype(np.float32), Cl.astype(np.float32)
    budget = 1 << 20
    idx_l, z_l, f_l = [], [], []
    cuts = np.concatenate([[0], np.nonzero(np.diff(key))[0] + 1, [len(todo)]])
    for a, e in zip(cuts[:-1].tolist(), cuts[1:].tolist()):
        mw, mh = int(nw[a]), int(nh[a])
        step = max(1, budget // (mw * mh))
        xl = np.arange(mw, dtype=np.float32)[None, None, :]
        yl = np.arange(mh, dtype=np.float32)[None, :, None]
        for b0 in range(a, e, step):
            fs = todo[b0: min(e, b0 + step)]
            l0 = A32[fs, 0][:, None, None] * xl + (B32[fs, 0][:, None, None] * yl + C32[fs, 0][:, None, None])
            l1 = A32[fs, 1][:, None, None] * xl + (B32[fs, 1][:, None, None] * yl + C32[fs, 1][:, None, None])
            ins = (l0 >= eps) & (l1 >= eps) & (l0 + l1 <= 1.0 - eps)
            g, r_, c_ = np.nonzero(ins)
            f = fs[g]
            xs = i0[f] + c_
            ys = j0[f] + r_
            idx_l.append(ys * gw + xs)
            z_l.append((Zx[f] * xs + Zy[f] * ys + Zc[f]).astype(np.float32))
            f_l.append(f.astype(np.int32))
    tbuf = np.full((gh, gw), -1, np.int32)
    if idx_l:
        idx = np.concatenate(idx_l)
        zz = np.concatenate(z_l)
        ff = np.concatenate(f_l)
        flat_t = tbuf.reshape(-1)
        flat_t[idx] = ff
        # z-test only where several triangles cover a sample (shared edges, overlapping folds)
        multi = np.bincount(idx, minlength=gh * gw)[idx] > 1
        if multi.any():
            di, dz, df = idx[multi], zz[multi], ff[multi]
            o = np.lexsort((-dz, di))  # per sample, nearest first
            di, df = di[o], df[o]
            first = np.concatenate([[True], di[1:] != di[:-1]])
            flat_t[di[first]] = df[first]
    # coverage, and a representative sample per pixel: the covered one nearest the pixel centre
    cnt = np.zeros((wh, ww), np.int32)
    tri = np.full((wh, ww), -1, np.int32)
    si = np.zeros((wh, ww), np.int64)
    sj = np.zeros((wh, ww), np.int64)
    jj, ii = np.meshgrid(np.arange(ss), np.arange(ss))
    order = np.argsort(((ii - (ss - 1) / 2) ** 2 + (jj - (ss - 1) / 2) ** 2).ravel(), kind="stable")
    for o in order.tolist():
        oi, oj = divmod(o, ss)
        cand = tbuf[oi::ss, oj::ss]
        hit = cand >= 0
        cnt += hit
        new = hit & (tri < 0)
        tri[new] = cand[new]
        si[new], sj[new] = oi, oj
    cov[v0: v1 + 1, u0: u1 + 1] = cnt / float(ss * ss)
    rows, cols = np.mgrid[0:wh, 0:ww]
    sx = cols * ss + sj
    sy = rows * ss + si
    tt = np.maximum(tri, 0)
    bary = A[tt] * sx[..., None] + B[tt] * sy[..., None] + C[tt]
    bary = np.clip(bary, 0.0, 1.0)
    bary /= np.maximum(bary.sum(axis=-1, keepdims=True), 1e-12)
    return cov, (u0, v0, ww, wh), tri, bary


def _poly_coverage(polys: list[np.ndarray], shape: tuple[int, int], ss: int = 4) -> np.ndarray:
    """Antialiased coverage (H, W) of filled polygons given in pixel coordinates (u, v)."""
    H, W = shape
    cov = np.zeros((H, W), np.float32)
    allp = np.concatenate([np.asarray(p, float) for p in polys])
    u0 = int(np.clip(np.floor(allp[:, 0].min()) - 1, 0, W))
    u1 = int(np.clip(np.ceil(allp[:, 0].max()) + 2, 0, W))
    v0 = int(np.clip(np.floor(allp[:, 1].min()) - 1, 0, H))
    v1 = int(np.clip(np.ceil(allp[:, 1].max()) + 2, 0, H))
    if u1 <= u0 or v1 <= v0:
        return cov
    canvas = np.zeros(((v1 - v0) * ss, (u1 - u0) * ss), np.uint8)
    for p in polys:
        q = np.asarray(p, float) - (u0, v0)
        q = np.round(((q + 0.5) * ss - 0.5) * 16).astype(np.int32)
        cv2.fillPoly(canvas, [q], 255, lineType=cv2.LINE_8, shift=4)
    small = cv2.resize(canvas.astype(np.float32), (u1 - u0, v1 - v0), interpolation=cv2.INTER_AREA)
    cov[v0:v1, u0:u1] = small / 255.0
    return cov


# ----------------------------------------------------------------------------------------------
# textures
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Texture:
    name: str
    image: np.ndarray  # (h, w, 3) float32 RGB in [0, 1]
    x0: float
    y0: float
    res: float  # texels per cm

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear colours (..., 3) at flat leaf coordinates xy (..., 2)."""
        shp = xy.shape[:-1]
        mx = ((xy[..., 0] - self.x0) * self.res).astype(np.float32).reshape(-1, 1)
        my = ((xy[..., 1] - self.y0) * self.res).astype(np.float32).reshape(-1, 1)
        n = mx.shape[0]
        if n == 0:
            return np.zeros(shp + (3,), np.float32)
        cols = 4096
        rows = -(-n // cols)
        pad = rows * cols - n
        mx = np.pad(mx[:, 0], (0, pad)).reshape(rows, cols)
        my = np.pad(my[:, 0], (0, pad)).reshape(rows, cols)
        out = cv2.remap(self.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1, 3)[:n].reshape(shp + (3,))


def _march(start, ang, dang, step, nmax, poly_in, free: int = 1):
    """March a vein from ``start``; it stops where it first leaves ``poly_in`` after ``free`` steps."""
    angs = ang + dang * np.arange(nmax)
    d = np.stack([np.cos(angs), np.sin(angs)], axis=1) * step
    pts = start + np.concatenate([[np.zeros(2)], np.cumsum(d, axis=0)])
    ins = shapely.contains_xy(poly_in, pts[:, 0], pts[:, 1])
    ins[:free] = True
    bad = np.nonzero(~ins)[0]
    n = int(bad[0]) if bad.size else len(pts)
    return pts[:n]


def _veins(outline: Outline, poly: shapely.Polygon, rng: np.random.Generator):
    """Vein polylines (list of ((k,2) cm, width cm)), midvein/primaries first."""
    L = outline.length_cm
    inset = poly.buffer(-0.015 * L)
    if inset.is_empty:
        inset = poly
    step = 0.02 * L
    out = []
    wmain = rng.uniform(0.010, 0.016) * L
    prims = []
    for deg in outline.primary_deg:
        a = math.radians(deg)
        pl = _march(np.zeros(2), a, 0.0, step, 200, inset, free=4) if deg != 0.0 else np.array(
            [[0.0, 0.0], [0.985 * L, 0.0]])
        if len(pl) >= 2:
            prims.append(pl)
            out.append((pl, wmain if deg == 0.0 else 0.7 * wmain))
    for pl in prims:
        seglen = np.hypot(*(pl[-1] - pl[0]))
        if seglen < 0.15 * L:
            continue
        d = (pl[-1] - pl[0]) / seglen
        base_ang = math.atan2(d[1], d[0])
        n = int(rng.integers(5, 11)) if outline.veins == "pinnate" else int(rng.integers(2, 5))
        for side in (1.0, -1.0):
            for k in range(n):
                f = 0.06 + 0.86 * (k + rng.uniform(-0.25, 0.25)) / n
                start = pl[0] + f * (pl[-1] - pl[0])
                a = base_ang + side * math.radians(rng.uniform(35, 60))
                sec = _march(start, a, -side * rng.uniform(0.01, 0.04), step * 0.5, 400, inset)
                if len(sec) >= 3:
                    out.append((sec, rng.uniform(0.25, 0.4) * wmain))
    return out


def _texture(name: str, outline: Outline, ring: np.ndarray, res: float, rng: np.random.Generator,
             dark: bool) -> _Texture:
    poly = shapely.Polygon(ring)
    xmin, ymin, xmax, ymax = poly.bounds
    pad = 0.05 * outline.length_cm
    x0, y0 = xmin - pad, ymin - pad
    w = int(math.ceil((xmax - xmin + 2 * pad) * res)) + 1
    h = int(math.ceil((ymax - ymin + 2 * pad) * res)) + 1
    if name == "drawn":
        hue = rng.uniform(78, 112)
        val = rng.uniform(0.18, 0.3) if dark else rng.uniform(0.35, 0.6)
        col = _hsv_to_rgb(hue, rng.uniform(0.45, 0.75), val)
        img = np.empty((h, w, 3), np.float32)
        img[:] = col
        mott = _smooth_noise(rng, (h, w), 12) * rng.uniform(0.012, 0.035)
        hue_f = _smooth_noise(rng, (h, w), 5) * rng.uniform(0.01, 0.03)
        img *= (1.0 + mott)[..., None]
        img[..., 0] *= 1.0 + hue_f
        img[..., 2] *= 1.0 - hue_f
        img *= (1.0 + 0.02 * rng.standard_normal((h, w))).astype(np.float32)[..., None]
        vein = np.zeros((h, w), np.uint8)
        sub = 4
        for pl, wid in _veins(outline, poly, rng):
            q = np.round(((pl - (x0, y0)) * res) * (1 << sub)).astype(np.int32)
            th = max(1, int(round(wid * res)))
            cv2.polylines(vein, [q], False, 255, thickness=th, lineType=cv2.LINE_AA, shift=sub)
        vm = vein.astype(np.float32)[..., None] / 255.0
        if rng.uniform() < 0.75:
            vcol = img * rng.uniform(0.65, 0.85)
        else:
            vcol = np.clip(img * 1.12 + np.array([0.06, 0.06, 0.0], np.float32), 0, 1)
        k = rng.uniform(0.4, 0.7)
        img = img * (1 - k * vm) + vcol * k * vm
        return _Texture(name, np.clip(img, 0, 1).astype(np.float32), x0, y0, res)
    rl = real_leaf(name)
    ex, ey = rl.frame()
    gx = x0 + np.arange(w) / res
    gy = y0 + np.arange(h) / res
    GX, GY = np.meshgrid(gx, gy)
    if outline.name == name:  # the same leaf: exact, uniform scale
        mirror = bool(outline.params.get("mirrored", 0.0))
        k = rl.length_px / outline.length_cm
        Xr, Yr = GX * k, (-GY if mirror else GY) * k
    else:
        # station-wise correspondence: x spans the real blade's length, y is scaled so that the
        # synthetic margin at x maps onto the real margin at the matching station
        mirror = bool(rng.uniform() < 0.5)
        vs, us = np.nonzero(rl.blade_mask)
        q = np.stack([us, vs], axis=1) - rl.base_px
        X, Y = q @ ex, q @ ey
        if mirror:
            Y = -Y
        nb = 256
        Xlo, Xhi = float(X.min()), float(X.max())
        idx = np.clip(((X - Xlo) / (Xhi - Xlo) * nb).astype(int), 0, nb - 1)
        top_r = np.zeros(nb)
        bot_r = np.zeros(nb)
        np.maximum.at(top_r, idx, Y)
        np.minimum.at(bot_r, idx, Y)
        top_r = np.maximum(ndi.uniform_filter1d(top_r, 5), 2.0)
        bot_r = np.minimum(ndi.uniform_filter1d(bot_r, 5), -2.0)
        inside = np.zeros((h, w), np.uint8)
        cv2.fillPoly(inside, [np.round((ring - (x0, y0)) * res * 16).astype(np.int32)], 1, shift=4)
        inside = inside.astype(bool)
        top_s = np.where(inside, GY, -np.inf).max(axis=0)
        bot_s = np.where(inside, GY, np.inf).min(axis=0)
        cols = np.isfinite(top_s)
        top_s = np.interp(gx, gx[cols], top_s[cols])
        bot_s = np.interp(gx, gx[cols], bot_s[cols])
        top_s = np.maximum(top_s, 0.02 * outline.length_cm)
        bot_s = np.minimum(bot_s, -0.02 * outline.length_cm)
        # use the stretch of the real blade that is at least 20 % of its widest (no streaks from
        # mapping a blunt synthetic end onto a narrow real one)
        wide = np.nonzero(top_r - bot_r >= 0.2 * np.max(top_r - bot_r))[0]
        a_lo = Xlo + (wide[0] + 0.5) / nb * (Xhi - Xlo)
        a_hi = Xlo + (wide[-1] + 0.5) / nb * (Xhi - Xlo)
        Xr1 = a_lo + (gx - xmin) / (xmax - xmin) * (a_hi - a_lo)
        st = np.clip((Xr1 - Xlo) / (Xhi - Xlo) * nb - 0.5, 0, nb - 1)
        tr_ = np.interp(st, np.arange(nb), top_r)
        br_ = np.interp(st, np.arange(nb), bot_r)
        fy = np.where(GY >= 0, GY / top_s[None, :] * tr_[None, :], GY / bot_s[None, :] * br_[None, :])
        Xr = np.broadcast_to(Xr1[None, :], GX.shape)
        Yr = 0.94 * (-fy if mirror else fy)
    mu = (rl.base_px[0] + Xr * ex[0] + Yr * ey[0]).astype(np.float32)
    mv = (rl.base_px[1] + Xr * ex[1] + Yr * ey[1]).astype(np.float32)
    kx = rl.length_px / outline.length_cm
    src = rl.filled_rgb.astype(np.float32) / 255.0
    if kx > 1.5 * res:  # downsampling: prefilter
        src = cv2.GaussianBlur(src, (0, 0), 0.5 * kx / res)
    img = cv2.remap(src, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if dark:
        img = img * 0.6
    return _Texture(name, np.clip(img, 0, 1).astype(np.float32), x0, y0, res)


# ----------------------------------------------------------------------------------------------
# photo composition
# ----------------------------------------------------------------------------------------------


def _project(P: np.ndarray, view: str) -> tuple[np.ndarray, np.ndarray]:
    """Image-plane coordinates in cm (right, down) and depth (larger = nearer) for a view."""
    if view == "side":
        return np.stack([P[:, 0], -P[:, 2]], axis=1), -P[:, 1]
    if view == "top":
        return np.stack([P[:, 0], -P[:, 1]], axis=1), P[:, 2]
    raise ValueError(f"unknown view {view!r}")


def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    p = V[F]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def _background(rng: np.random.Generator, shape: tuple[int, int], kind: str | None = None):
    H, W = shape
    kind = kind or str(rng.choice(["white", "grey", "cabinet"], p=[0.3, 0.3, 0.4]))
    if kind == "white":
        base = np.full(3, rng.uniform(238, 252)) + rng.uniform(-3, 3, 3)
        grad = 0.015
    elif kind == "grey":
        base = np.full(3, rng.uniform(195, 225)) + rng.uniform(-4, 4, 3)
        grad = 0.03
    else:
        base = np.array([rng.uniform(228, 240), rng.uniform(226, 238), rng.uniform(212, 228)])
        grad = 0.06
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
    ang = rng.uniform(0, 2 * math.pi)
    lin = ((uu / W - 0.5) * math.cos(ang) + (vv / H - 0.5) * math.sin(ang)) * 2 * grad
    r2 = ((uu / W - 0.5) ** 2 + (vv / H - 0.5) ** 2) * 2
    vign = -grad * 0.8 * r2
    img = base[None, None, :].astype(np.float32) * (1 + lin + vign)[..., None]
    img *= (1 + 0.01 * _smooth_noise(rng, (H, W), 8))[..., None]
    return img, kind


def _stem_quad(b: np.ndarray, d: np.ndarray, length: float, w0: float, w1: float) -> np.ndarray:
    d = d / np.linalg.norm(d)
    n = np.array([-d[1], d[0]])
    e = b + length * d
    return np.array([b + 0.5 * w0 * n, e + 0.5 * w1 * n, e - 0.5 * w1 * n, b - 0.5 * w0 * n])


def _stem_layer(shape, b, d, length, w0, w1, colour):
    """Coverage and colour (cylinder-shaded) of a tapered stem quad in pixels."""
    cov = _poly_coverage([_stem_quad(b, d, length, w0, w1)], shape)
    H, W = shape
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
    dn = d / np.linalg.norm(d)
    n = np.array([-dn[1], dn[0]])
    along = np.clip((uu - b[0]) * dn[0] + (vv - b[1]) * dn[1], 0, length)
    across = (uu - b[0]) * n[0] + (vv - b[1]) * n[1]
    half = 0.5 * (w0 + (w1 - w0) * along / length)
    t = np.clip(across / np.maximum(half, 0.5), -1, 1)
    shade = 0.55 + 0.45 * np.sqrt(1 - t * t) + 0.1 * t
    rgb = colour[None, None, :] * shade[..., None]
    return cov, rgb.astype(np.float32)


def _finish(img: np.ndarray, rng: np.random.Generator, noise: Any, scan: bool = False):
    """Blur, pixel noise, JPEG re-encoding.  Returns (uint8 RGB, params)."""
    if noise is False or noise is None:
        params = {"blur_px": 0.0, "sigma": 0.0, "jpeg_quality": None}
    elif noise is True:
        if scan:
            params = {"blur_px": float(rng.uniform(0.3, 0.6)), "sigma": float(rng.uniform(0.5, 1.5)),
                      "jpeg_quality": int(rng.integers(90, 96))}
        else:
            params = {"blur_px": float(rng.uniform(0.0, 1.0)), "sigma": float(rng.uniform(1.0, 4.0)),
                      "jpeg_quality": int(rng.integers(75, 96))}
    else:
        params = {"blur_px": float(noise.get("blur_px", 0.0)), "sigma": float(noise.get("sigma", 0.0)),
                  "jpeg_quality": noise.get("jpeg_quality")}
    out = img.astype(np.float32)
    if params["blur_px"] > 0.05:
        out = cv2.GaussianBlur(out, (0, 0), params["blur_px"])
    if params["sigma"] > 0:
        out = out + rng.standard_normal(out.shape).astype(np.float32) * params["sigma"]
    out = np.clip(np.round(out), 0, 255).astype(np.uint8)
    if params["jpeg_quality"] is not None:
        buf = io.BytesIO()
        Image.fromarray(out).save(buf, format="JPEG", quality=int(params["jpeg_quality"]))
        out = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB")).copy()
    return out, params


def _shade(normals: np.ndarray, to_cam: np.ndarray, light: np.ndarray, spec: float):
    """Two-sided Lambert + a little specular and translucency.  Returns (shade, backside)."""
    ndc = normals @ to_cam
    back = ndc < 0
    n = np.where(back[..., None], -normals, normals)
    nl = n @ light
    hv = light + to_cam
    hv = hv / np.linalg.norm(hv)
    ka, kd, kt = 0.45, 0.6, 0.2  # ambient (diffuse cabinet light), Lambert, translucency
    sh = (ka + kd * np.maximum(nl, 0) + kt * np.maximum(-nl, 0)) / (ka + kd * float(light[2]))
    sp = spec * np.maximum(n @ hv, 0) ** 24
    return sh, sp, back


def _render_leaf(V, F, flat_xy, normals, view, s, base_px, shape, tex, light, spec, pale):
    """Leaf coverage (H, W) and colour (H, W, 3) in [0, 255] for one view."""
    q, depth = _project(V, view)
    uv = base_px[None, :] + s * q
    cov, (u0, v0, ww, wh), tri, bary = rasterize(uv, depth, F, shape)
    H, W = shape
    col = np.zeros((H, W, 3), np.float32)
    if ww == 0:
        return cov, col
    tt = np.maximum(tri, 0)
    fv = F[tt]  # (h, w, 3)
    fxy = (flat_xy[fv] * bary[..., None]).sum(axis=2)
    nrm = (normals[fv] * bary[..., None]).sum(axis=2)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    to_cam = np.array([0.0, -1.0, 0.0]) if view == "side" else np.array([0.0, 0.0, 1.0])
    sh, sp, back = _shade(nrm, to_cam, light, spec)
    c = tex.lookup(fxy)
    c = np.where(back[..., None], c * 0.78 + pale * 0.22, c)
    c = c * sh[..., None] + sp[..., None]
    col[v0: v0 + wh, u0: u0 + ww] = np.clip(c, 0, 1) * 255.0
    return cov, col


def _fit_scale(ext_lo, ext_hi, s, shape, margin):
    H, W = shape
    span = np.maximum(ext_hi - ext_lo, 1e-6)
    smax = min((W - 2 * margin) / span[0], (H - 2 * margin) / span[1])
    return (s, False) if s <= smax else (0.98 * smax, True)


# ----------------------------------------------------------------------------------------------
# the case
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LeafCase:
    """One synthetic leaf with photos and truth.  All pixel positions are (u, v) floats."""

    seed: int
    view: str  # 'side' | 'top' | 'both'
    photos: dict[str, np.ndarray]  # view -> (H, W, 3) uint8 RGB
    masks: dict[str, np.ndarray]  # view -> (H, W) bool, true leaf coverage >= 0.5 (no stem)
    coverage: dict[str, np.ndarray]  # view -> (H, W) float32 leaf coverage in [0, 1]
    px_per_cm: dict[str, float]  # view -> px/cm actually used
    base_px: dict[str, np.ndarray]  # view -> (2,) true base pixel
    tip_px: dict[str, np.ndarray]  # view -> (2,) true tip pixel
    scan: np.ndarray  # (h, w, 3) uint8 flat top-view scan of the same leaf, not wilted
    scan_mask: np.ndarray  # (h, w) bool
    scan_px_per_cm: float
    scan_base_px: np.ndarray  # (2,)
    scan_tip_px: np.ndarray  # (2,)
    truth: dict[str, Any]  # traits, pose, wilt parameters, outline, texture, ... (JSON-able)
    vertices_world: np.ndarray  # (V, 3) cm, the 3D leaf (base at the origin)
    faces: np.ndarray  # (F, 3) int, CCW seen from +Z in the flat leaf
    flat_xy: np.ndarray  # (V, 2) cm, rest positions
    outline_xy: np.ndarray  # (B, 2) cm, the flat boundary ring (mesh boundary)
    length_cm: float
    wilt: Wilt
    stem_world: np.ndarray  # (2, 3) cm, stem axis from the base (start, end)
    stem_radius_cm: float


def _as_wilt(wilt: Any, rng: np.random.Generator, flat_xy: np.ndarray, L: float) -> Wilt:
    drawn = random_wilt(rng, flat_xy, L)
    if wilt is None:
        return drawn
    if isinstance(wilt, Wilt):
        return wilt
    if wilt is False or wilt == "none":
        return Wilt()
    if isinstance(wilt, Mapping):
        return dataclasses.replace(drawn, **dict(wilt))
    raise TypeError("wilt must be None, a Wilt, a mapping of Wilt fields, False or 'none'")


def make_case(
    seed: int,
    *,
    view: str = "side",
    image_size: tuple[int, int] = (960, 720),
    px_per_cm: float = 40.0,
    outline: str | None = None,
    texture: str | None = None,
    stem: bool = True,
    noise: bool | Mapping[str, float] = True,
    scan_px_per_cm: float | None = None,
    wilt: Wilt | Mapping[str, Any] | str | bool | None = None,
    length_cm: float | None = None,
    scan_angle_deg: float | None = None,
    background: str | None = None,
    shadow: bool | None = None,
    dark: bool | None = None,
    target_triangles: int = 2000,
) -> LeafCase:
    """Generate one synthetic leaf case.

    ``view`` 'side', 'top' or 'both'; ``image_size`` (width, height) px; ``px_per_cm`` the wanted
    scale (lowered automatically, and recorded in ``truth['px_per_cm_lowered']``, when the leaf would
    not fit with a margin); ``outline`` one of :data:`OUTLINES` (random when None); ``texture`` one
    of :data:`TEXTURES` (random when None); ``stem`` draws a stem (side: down out of frame; top: a
    short petiole on the leaf's -X side), never part of the mask; ``noise`` True (random blur 0–1
    px, Gaussian noise 1–4 DN, JPEG 75–95), False (exact render) or a mapping with ``blur_px``,
    ``sigma``, ``jpeg_quality``; ``scan_px_per_cm`` for the flat scan (default: long side about
    600–900 px); ``wilt`` None (random), a :class:`Wilt`, a mapping of Wilt fields overriding the
    random draw, or 'none'/False (flat, no pose).  ``background`` 'white' | 'grey' | 'cabinet',
    ``shadow`` and ``dark`` force those appearance options (random when None)."""
    if view not in ("side", "top", "both"):
        raise ValueError(f"view must be 'side', 'top' or 'both', not {view!r}")
    r_out, r_wilt, r_tex, r_app, r_scan, r_side, r_top, r_mesh, r_stem, _ = _rngs(seed)
    oname = outline or str(r_out.choice(OUTLINES))
    tname = texture or str(r_tex.choice(TEXTURES, p=[0.5, 0.2, 0.2, 0.1]))
    if tname not in TEXTURES:
        raise ValueError(f"unknown texture {tname!r}; choose one of {TEXTURES}")
    ol = make_outline(oname, r_out, length_cm)
    L = ol.length_cm
    flat_xy, faces, ring = make_mesh(ol, target_triangles, r_mesh)
    w = _as_wilt(wilt, r_wilt, flat_xy, L)
    V = deform(flat_xy, L, w)
    tip = deform(np.array([[L, 0.0]]), L, w)[0]
    truth: dict[str, Any] = leaf_traits(V, faces, flat_xy, L, tip)
    is_dark = bool(r_app.uniform() < 0.15) if dark is None else bool(dark)
    views = list(_VIEWS) if view == "both" else [view]

    # stem: from the base, down and tilted toward the leaf's -X (toward the plant axis)
    tilt = math.radians(r_stem.uniform(5, 35))
    sdir = _rot_z(math.radians(w.yaw_deg)) @ np.array([-math.sin(tilt), 0.0, -math.cos(tilt)])
    stem_r = float(r_stem.uniform(0.06, 0.15))
    mix = r_stem.uniform()
    stem_col = (np.array([0.22, 0.34, 0.12]) * (1 - mix) + np.array([0.42, 0.32, 0.18]) * mix)
    stem_col = stem_col * r_stem.uniform(0.7, 1.1)
    pet_len = float(r_stem.uniform(1.0, 3.0))
    stem_taper = float(r_stem.uniform(1.3, 1.8))
    pxy = -(w.rotation @ np.array([1.0, 0.0, 0.0]))[:2]
    pxy = pxy / max(np.linalg.norm(pxy), 1e-9)

    # texture resolution: at least the finest render scale, capped
    W_img, H_img = int(image_size[0]), int(image_size[1])
    shape = (H_img, W_img)
    margin = max(16.0, 0.06 * min(W_img, H_img))
    light = np.array([0.25, -0.55, 1.0])
    light /= np.linalg.norm(light)
    spec = float(r_app.uniform(0.0, 0.12))
    pale = np.array([0.72, 0.80, 0.55], np.float32) * (0.6 if is_dark else 1.0)
    normals = _vertex_normals(V, faces)

    plans = {}
    for vw in views:
        q, _ = _project(V, vw)
        lo, hi = q.min(axis=0), q.max(axis=0)
        if vw == "top":  # room for the petiole (also without one, so placement does not change)
            pe = np.array([pxy[0], -pxy[1]]) * pet_len
            lo, hi = np.minimum(lo, pe), np.maximum(hi, pe)
        s, lowered = _fit_scale(lo, hi, float(px_per_cm), shape, margin)
        rr = r_side if vw == "side" else r_top
        u0 = rr.uniform(margin - s * lo[0], W_img - margin - s * hi[0])
        v0 = rr.uniform(margin - s * lo[1], H_img - margin - s * hi[1])
        plans[vw] = (s, lowered, np.array([u0, v0]), rr)

    # scan plan
    ang = float(r_scan.uniform(-180, 180)) if scan_angle_deg is None else float(scan_angle_deg)
    Rs = _rot_z(math.radians(ang))
    Vs = np.concatenate([flat_xy, np.zeros((len(flat_xy), 1))], axis=1) @ Rs.T
    qs, _ = _project(Vs, "top")
    slo, shi = qs.min(axis=0), qs.max(axis=0)
    pet_draw = float(r_scan.uniform())
    scan_pet = bool(stem and pet_draw < 0.5)
    spl = float(r_scan.uniform(0.4, 1.2))
    pe = (Rs @ np.array([-spl, 0.0, 0.0]))[:2] * np.array([1.0, -1.0])  # room for a petiole
    slo, shi = np.minimum(slo, pe), np.maximum(shi, pe)
    ext = float(np.max(shi - slo))
    mfrac = float(r_scan.uniform(0.06, 0.15))
    if scan_px_per_cm is None:
        ss_ = float(r_scan.uniform(600, 900)) * (1 - 2 * mfrac) / ext
    else:
        ss_ = float(scan_px_per_cm)
    smargin = max(20.0, mfrac * ext * ss_)
    sw = int(math.ceil((shi[0] - slo[0]) * ss_ + 2 * smargin))
    sh_ = int(math.ceil((shi[1] - slo[1]) * ss_ + 2 * smargin))
    sbase = np.array([smargin - ss_ * slo[0], smargin - ss_ * slo[1]]) + r_scan.uniform(-0.5, 0.5, 2)

    res = float(np.clip(max([p[0] for p in plans.values()] + [ss_]) * 1.0, 15.0, 120.0))
    res = min(res, 2500.0 / max(np.ptp(ring[:, 0]), np.ptp(ring[:, 1])))
    tex = _texture(tname, ol, ring, res, r_tex, is_dark)

    photos, masks, covs, ppc, bpx, tpx, bg_kinds, noise_p, shadows = {}, {}, {}, {}, {}, {}, {}, {}, {}
    for vw in views:
        s, lowered, b, rr = plans[vw]
        cov, col = _render_leaf(V, faces, flat_xy, normals, vw, s, b, shape, tex, light, spec, pale)
        bg, kind = _background(rr, shape, background)
        stem_cov = np.zeros(shape, np.float32)
        stem_rgb = np.zeros(shape + (3,), np.float32)
        if stem:
            if vw == "side":
                d_img = np.array([sdir[0], -sdir[2]])
                w0 = 2 * stem_r * s
                stem_cov, stem_rgb = _stem_layer(shape, b, d_img, 2.0 * (W_img + H_img), w0,
                                                 w0 * stem_taper, stem_col * 255)
            else:
                d_img = np.array([pxy[0], -pxy[1]])
                w0 = 1.6 * stem_r * s
                stem_cov, stem_rgb = _stem_layer(shape, b - 0.3 * w0 * d_img, d_img, pet_len * s,
                                                 w0, 0.7 * w0, stem_col * 255)
        do_shadow = bool(rr.uniform() < 0.4) if shadow is None else bool(shadow)
        if do_shadow:
            src = np.maximum(cov, stem_cov)
            off = rr.uniform(0.3, 1.5, 2) * s * np.array([rr.choice([-1, 1]), 1.0])
            M = np.float32([[1, 0, off[0]], [0, 1, off[1]]])
            sh_img = cv2.warpAffine(src, M, (W_img, H_img), borderValue=0)
            sh_img = cv2.GaussianBlur(sh_img, (0, 0), rr.uniform(4, 12))
            bg = bg * (1 - rr.uniform(0.12, 0.3) * sh_img)[..., None]
        img = bg * (1 - stem_cov[..., None]) + stem_rgb * stem_cov[..., None]
        img = img * (1 - cov[..., None]) + col * cov[..., None]
        photo, npar = _finish(img, rr, noise)
        photos[vw], masks[vw], covs[vw] = photo, cov >= 0.5, cov
        ppc[vw] = float(s)
        bpx[vw] = b.copy()
        qt, _ = _project(tip[None, :], vw)
        tpx[vw] = b + s * qt[0]
        bg_kinds[vw], noise_p[vw], shadows[vw] = kind, npar, do_shadow
        truth.setdefault("px_per_cm_lowered", {})[vw] = bool(lowered)

    # the flat scan
    s_normals = np.tile(np.array([0.0, 0.0, 1.0]), (len(Vs), 1))
    scov, scol = _render_leaf(Vs, faces, flat_xy, s_normals, "top", ss_, sbase, (sh_, sw), tex,
                              np.array([0.0, 0.0, 1.0]), 0.0, pale)
    scol *= float(r_scan.uniform(0.97, 1.06))
    paper = np.full(3, r_scan.uniform(240, 253)) - np.array([0, r_scan.uniform(0, 4), r_scan.uniform(0, 12)])
    sbg = np.empty((sh_, sw, 3), np.float32)
    sbg[:] = paper
    sbg *= (1 + 0.006 * _smooth_noise(r_scan, (sh_, sw), 12))[..., None]
    simg = sbg
    if scan_pet:
        d_img = (Rs @ np.array([-1.0, 0.0, 0.0]))[:2] * np.array([1.0, -1.0])
        w0 = 1.6 * stem_r * ss_
        pc, prgb = _stem_layer((sh_, sw), sbase - 0.3 * w0 * d_img, d_img, spl * ss_, w0, 0.8 * w0,
                               stem_col * 255)
        simg = simg * (1 - pc[..., None]) + prgb * pc[..., None]
    simg = simg * (1 - scov[..., None]) + scol * scov[..., None]
    scan, scan_noise = _finish(simg, r_scan, noise, scan=True)
    stip = sbase + ss_ * _project((Rs @ np.array([L, 0.0, 0.0]))[None, :], "top")[0][0]

    truth.update(
        tip_xyz=[float(v) for v in tip],
        yaw_deg=w.yaw_deg,
        pitch_deg=w.pitch_deg,
        roll_deg=w.roll_deg,
        wilt=w.as_dict(),
        outline=oname,
        outline_params={k: float(v) for k, v in ol.params.items()},
        texture=tname,
        dark=is_dark,
        stem=bool(stem),
        px_per_cm_requested=float(px_per_cm),
        background=bg_kinds,
        shadow=shadows,
        noise=noise_p,
        scan_angle_deg=ang,
        scan_petiole=scan_pet,
        scan_noise=scan_noise,
        n_vertices=int(len(V)),
        n_faces=int(len(faces)),
    )
    return LeafCase(
        seed=int(seed),
        view=view,
        photos=photos,
        masks=masks,
        coverage=covs,
        px_per_cm=ppc,
        base_px=bpx,
        tip_px=tpx,
        scan=scan,
        scan_mask=scov >= 0.5,
        scan_px_per_cm=float(ss_),
        scan_base_px=sbase,
        scan_tip_px=stip,
        truth=truth,
        vertices_world=V,
        faces=faces,
        flat_xy=flat_xy,
        outline_xy=ring,
        length_cm=float(L),
        wilt=w,
        stem_world=np.stack([np.zeros(3), 10.0 * sdir]),
        stem_radius_cm=stem_r,
    )


def make_flat_case(
    seed: int,
    image_size: tuple[int, int] = (960, 720),
    px_per_cm: float = 40.0,
    **kwargs: Any,
) -> LeafCase:
    """The same leaf as ``make_case(seed, ...)`` (same outline, texture, mesh), not wilted, seen from
    above, turned about +Z by a random angle in [0, 360) (``truth['yaw_deg']``).  Other keyword
    arguments are passed to :func:`make_case` (``wilt`` and ``view`` are fixed here)."""
    yaw = float(_rngs(seed, 11)[10].uniform(0.0, 360.0))
    return make_case(seed, view="top", image_size=image_size, px_per_cm=px_per_cm,
                     wilt=Wilt(yaw_deg=yaw), **kwargs)


# ----------------------------------------------------------------------------------------------
# point clouds
# ----------------------------------------------------------------------------------------------


def sample_points(
    case: LeafCase,
    n: int = 20000,
    *,
    noise_cm: float = 0.1,
    missing_band: float = 0.3,
    outliers: float = 0.02,
    stem: bool = True,
    seed: int | None = None,
    return_labels: bool = False,
):
    """A synthetic 3D scan of ``case``'s leaf: (n, 3) cm points, area-uniform on the 3D surface,
    Gaussian noise ``noise_cm``, a strip across x (in leaf coordinates) holding ``missing_band`` of
    the leaf's area left empty, a fraction ``outliers`` of uniform outliers in the (10 % enlarged)
    bounding box and, when ``stem``, 5 % of the points on the stem (a cylinder down from the base).
    With ``return_labels``, also each point's source: 0 leaf, 1 stem, 2 outlier."""
    rng = np.random.default_rng(case.seed + 7919 if seed is None else seed)
    V, F, xy = case.vertices_world, case.faces, case.flat_xy
    n_out = int(round(outliers * n))
    n_stem = int(round(0.05 * n)) if stem else 0
    n_leaf = n - n_out - n_stem
    p = V[F]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    m = int(math.ceil(n_leaf / max(1e-9, 1.0 - missing_band) * 1.15)) + 200
    fi = rng.choice(len(F), size=m, p=area / area.sum())
    r1, r2 = rng.uniform(size=m), rng.uniform(size=m)
    sq = np.sqrt(r1)
    bw = np.stack([1 - sq, sq * (1 - r2), sq * r2], axis=1)
    pts = (p[fi] * bw[..., None]).sum(axis=1)
    fx = (xy[F[fi]][..., 0] * bw).sum(axis=1)
    if missing_band > 0:
        q0 = rng.uniform(0.05, max(0.05, 0.95 - missing_band))
        lo, hi = np.quantile(fx, [q0, min(1.0, q0 + missing_band)])
        pts = pts[(fx < lo) | (fx > hi)]
    pts = pts[:n_leaf]
    pts = pts + rng.normal(0.0, noise_cm, pts.shape) if noise_cm > 0 else pts
    parts = [pts]
    if n_stem:
        a, e = case.stem_world
        d = (e - a) / np.linalg.norm(e - a)
        u = np.cross(d, [1.0, 0.0, 0.0])
        if np.linalg.norm(u) < 1e-6:
            u = np.cross(d, [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(d, u)
        t = rng.uniform(0.0, 6.0, n_stem)
        ph = rng.uniform(0, 2 * math.pi, n_stem)
        sp = a + t[:, None] * d + case.stem_radius_cm * (np.cos(ph)[:, None] * u + np.sin(ph)[:, None] * v)
        parts.append(sp + rng.normal(0.0, noise_cm, sp.shape) if noise_cm > 0 else sp)
    if n_out:
        lo3, hi3 = pts.min(axis=0), pts.max(axis=0)
        pad = 0.05 * (hi3 - lo3)
        parts.append(rng.uniform(lo3 - pad, hi3 + pad, (n_out, 3)))
    allp = np.concatenate(parts)
    labels = np.concatenate([np.full(len(p_), k) for k, p_ in zip((0, 1, 2) if n_stem else (0, 2), parts)])
    order = rng.permutation(len(allp))
    return (allp[order], labels[order]) if return_labels else allp[order]


# ----------------------------------------------------------------------------------------------
# a real flat leaf seen from above
# ----------------------------------------------------------------------------------------------


def render_real_scan_top_view(
    path: str | Path,
    *,
    angle_deg: float | None = None,
    scale: float | None = None,
    image_size: tuple[int, int] | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, dict[str, Any]]:
    """A top view of a *real* flat leaf: the scan ``path`` (a file name in tests/data/photos or a
    path) rotated by ``angle_deg`` (counter-clockwise in the image, i.e. about +Z; random when
    None), scaled by ``scale`` (random 0.5–1.5 when None, limited so it fits) and placed with a
    random offset, whole, on a plain background of the paper's colour, with mild noise and JPEG.

    ``image_size`` (width, height); when None the image is sized to the leaf with random margins.
    Returns ``(rgb, info)``; ``info`` has ``matrix`` (2x3, source pixel -> output pixel),
    ``angle_deg``, ``scale``, ``offset``, ``mask`` (the true leaf mask, warped), ``leaf_area_px``
    (the source leaf area x scale^2), ``src_leaf_area_px``, ``base_px``/``tip_px`` (transformed
    petiole junction and tip), ``src_px_per_cm`` (100/2.54 for the A4 100-dpi tree scans, else
    None) and ``px_per_cm`` (src_px_per_cm x scale)."""
    rng = np.random.default_rng(seed)
    p = Path(path)
    if not p.exists():
        p = PHOTOS / p.name
    name = next((k for k, v in _REAL.items() if v[0] == p.name), None)
    if name is not None:
        rl = real_leaf(name)
        rgb, mask, bgcol, ppc = rl.rgb, rl.mask, rl.background_rgb, rl.px_per_cm
        base, tip = rl.base_px, rl.tip_px
    else:
        rgb = np.asarray(Image.open(p).convert("RGB"))
        mask = segment_leaf(rgb)
        bgcol = np.median(rgb[~ndi.binary_dilation(mask, iterations=10)], axis=0)
        ppc, base, tip = None, None, None
    H0, W0 = mask.shape
    vs, us = np.nonzero(mask)
    ext = max(np.ptp(us), np.ptp(vs)) + 1
    pad = int(0.04 * ext) + 4
    cu0, cu1 = max(us.min() - pad, 3), min(us.max() + pad + 1, W0 - 3)
    cv0, cv1 = max(vs.min() - pad, 3), min(vs.max() + pad + 1, H0 - 3)
    crop = rgb[cv0:cv1, cu0:cu1].astype(np.float32)
    cmask = mask[cv0:cv1, cu0:cu1].astype(np.float32)
    ch, cw = cmask.shape
    # the scan's paper fades out with the distance from the leaf, so no crop rectangle shows
    dist = ndi.distance_transform_edt(cmask < 0.5)
    feather = np.clip(1.0 - (dist - 2.0) / max(2.0, 0.8 * pad - 2.0), 0, 1).astype(np.float32)
    bgcol = np.median(crop[(dist > 3) & (dist < pad)], axis=0)
    ang = float(rng.uniform(0, 360)) if angle_deg is None else float(angle_deg)
    # leaf pixel corners under rotation (for fitting)
    corners = np.stack([us - cu0, vs - cv0], axis=1).astype(float)
    cen = np.array([cw / 2.0, ch / 2.0])
    Rm = cv2.getRotationMatrix2D((float(cen[0]), float(cen[1])), ang, 1.0)
    rc = corners @ Rm[:, :2].T + Rm[:, 2]
    span = rc.max(axis=0) - rc.min(axis=0) + 2.0
    if image_size is not None:
        W, H = int(image_size[0]), int(image_size[1])
        m = max(8.0, 0.03 * min(W, H))
        smax = min((W - 2 * m) / span[0], (H - 2 * m) / span[1])
        if scale is None:
            scale_ = float(min(rng.uniform(0.5, 1.5), smax))
        else:
            scale_ = float(scale)
            if scale_ > smax:
                raise ValueError(f"scale {scale_:.3f} does not fit the leaf in {image_size}; "
                                 f"at most {smax:.3f}")
    else:
        scale_ = float(rng.uniform(0.5, 1.5)) if scale is None else float(scale)
        m = float(rng.uniform(0.05, 0.2)) * float(span.max()) * scale_ + 8.0
        W = int(math.ceil(span[0] * scale_ + 2 * m + rng.uniform(0, 0.3) * span[0] * scale_))
        H = int(math.ceil(span[1] * scale_ + 2 * m + rng.uniform(0, 0.3) * span[1] * scale_))
    M = cv2.getRotationMatrix2D((float(cen[0]), float(cen[1])), ang, scale_)
    lo = (corners @ M[:, :2].T + M[:, 2]).min(axis=0) - 0.5 * scale_
    hi = (corners @ M[:, :2].T + M[:, 2]).max(axis=0) + 0.5 * scale_
    off = np.array([rng.uniform(m - lo[0], W - m - hi[0]), rng.uniform(m - lo[1], H - m - hi[1])])
    M[:, 2] += off
    src = crop
    if scale_ < 0.9:
        src = cv2.GaussianBlur(crop, (0, 0), 0.45 / scale_)
    warped = cv2.warpAffine(src, M, (W, H), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    alpha = cv2.warpAffine(feather, M, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
    wmask = cv2.warpAffine(cmask, M, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
    bg = np.empty((H, W, 3), np.float32)
    bg[:] = bgcol.astype(np.float32)
    bg *= (1 + 0.01 * _smooth_noise(rng, (H, W), 6))[..., None]
    out = bg * (1 - alpha[..., None]) + warped * alpha[..., None]
    out, npar = _finish(out, rng, {"blur_px": 0.0, "sigma": float(rng.uniform(0.5, 2.0)),
                                   "jpeg_quality": int(rng.integers(85, 96))})
    full = np.eye(3)
    full[:2, :] = M
    shift = np.eye(3)
    shift[:2, 2] = (-cu0, -cv0)
    A = (full @ shift)[:2]

    def tr(pt):
        return None if pt is None else A[:, :2] @ np.asarray(pt, float) + A[:, 2]

    src_area = float(mask.sum())
    info = {
        "path": str(p),
        "matrix": A,
        "angle_deg": ang,
        "scale": scale_,
        "offset": off,
        "mask": wmask >= 0.5,
        "leaf_area_px": src_area * scale_**2,
        "src_leaf_area_px": src_area,
        "base_px": tr(base),
        "tip_px": tr(tip),
        "src_px_per_cm": ppc,
        "px_per_cm": None if ppc is None else ppc * scale_,
        "background_rgb": bgcol,
        "noise": npar,
    }
    return out, info
