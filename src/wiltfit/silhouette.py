"""Silhouettes: what the fit compares the projected leaf against.

A :class:`Silhouette` wraps a leaf (or plant) mask and derives, once and lazily, what a residual
needs: the boundary at sub-pixel precision, a signed distance transform, area, bounding box and
evenly spaced samples on the boundary and inside. Pixel coordinates are ``(u, v) = (column, row)``
with v growing downward; pixel centres lie on integers, so pixel ``(u, v)`` covers
``[u - ½, u + ½] × [v - ½, v + ½]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from jaxtyping import Bool, Float

from ._errors import WiltfitError
from .images import check_int, check_mask, check_positive

__all__ = ["Silhouette", "mask_iou", "signed_distance"]


def _check_mask(mask, name: str = "mask") -> np.ndarray:
    """A mask as this module takes one: bool or 0/1 integers, at least 2x2 px, maybe empty."""
    return check_mask(mask, name, min_size=2, min_pixels=0, integers=True)


def mask_iou(a: Bool[np.ndarray, "H W"], b: Bool[np.ndarray, "H W"]) -> float:
    """Intersection over union of two masks of the same shape (1.0 for two empty masks)."""
    a = _check_mask(a, "a")
    b = _check_mask(b, "b")
    if a.shape != b.shape:
        raise WiltfitError(f"masks must have the same shape; got {a.shape} and {b.shape}")
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def signed_distance(mask: Bool[np.ndarray, "H W"]) -> Float[np.ndarray, "H W"]:
    """Signed distance to the silhouette's edge, px: negative inside, positive outside.

    Exact Euclidean distances (OpenCV's precise distance transform), measured from pixel centres
    to the boundary half a pixel away, so that it changes sign between an inside and an outside
    pixel (±½ at pixels next to the boundary). A mask with no edge in the image (all on, or all
    off) gets minus (plus) the image's diagonal everywhere, a finite stand-in for an edge
    somewhere beyond the image. The one signed distance of wiltfit:
    :attr:`Silhouette.sdf` and :class:`wiltfit.residual.ViewTarget` both use it.
    """
    import cv2

    m = np.ascontiguousarray(_check_mask(mask), dtype=np.uint8)
    if m.all() or not m.any():
        return np.full(m.shape, float(np.hypot(*m.shape)) * (-1.0 if m.any() else 1.0))
    inside = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(m > 0, 0.5 - inside, outside - 0.5).astype(float)


def edt(mask) -> Float[np.ndarray, "H W"]:
    """``scipy.ndimage.distance_transform_edt(mask)``'s values, a few times faster: each pixel's
    exact Euclidean distance to the nearest 0 (False) pixel, 0 on them, px (OpenCV's precise
    transform, its float32 distances rounded to the exact ``sqrt`` of an integer; exact while
    distances stay below 2000 px). Without a 0 pixel it is SciPy's."""
    import cv2

    m = np.ascontiguousarray(mask, dtype=np.uint8)
    if m.size == 0 or m.all():
        from scipy import ndimage

        return ndimage.distance_transform_edt(m)
    d = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)
    return np.sqrt(np.rint(d * d))


def disk_opening(mask, r: float) -> Bool[np.ndarray, "H W"]:
    """Morphological opening of ``mask`` by the disk ``x² + y² <= r²`` (outside the image counts
    as background): the pixels covered by a disk that fits inside the mask. The same as
    ``scipy.ndimage.binary_opening`` with that disk, through two exact distance transforms
    (:func:`edt`): fast for any radius."""
    m = np.asarray(mask, dtype=bool)
    inner = edt(np.pad(m, 1)) > r
    if not inner.any():  # nothing survives the erosion
        return np.zeros_like(m)
    return (edt(~inner) <= r)[1:-1, 1:-1] & m


def _ring_area(c: np.ndarray) -> float:
    """Signed area in the (u, -v) frame: positive = counter-clockwise as seen on screen."""
    u, v = c[:, 0], -c[:, 1]
    return 0.5 * float(np.dot(u, np.roll(v, -1)) - np.dot(v, np.roll(u, -1)))


def _resample_closed(c: np.ndarray, n: int) -> np.ndarray:
    """n points evenly spaced by arc length along a closed ring (first point kept)."""
    ring = np.vstack([c, c[:1]])
    seg = np.linalg.norm(np.diff(ring, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(t, s, ring[:, 0]), np.interp(t, s, ring[:, 1])])


@dataclass(frozen=True, eq=False)
class Silhouette:
    """A leaf's silhouette in an image.

    Parameters
    ----------
    mask : (H, W) bool
        True on the leaf.
    px_per_cm : float, optional
        Image scale where known (pixels per centimetre in the leaf's plane); enables the
        ``*_cm`` properties.

    Attributes
    ----------
    contours : list of (k, 2) float
        Boundary rings in ``(u, v)`` px at sub-pixel precision (marching squares on the mask: on
        the pixel edges between leaf and background), not closed (first point not repeated).
        Outer boundaries first (largest first), counter-clockwise as seen on screen; then the
        boundaries of holes, clockwise.
    sdf : (H, W) float
        Signed distance from each pixel centre to the boundary, px: negative inside, positive
        outside, ±½ at pixels next to the boundary.
    area_px : int
        Leaf pixels.
    bbox : (u0, v0, u1, v1) int
        Smallest box holding the leaf, end exclusive: ``mask[v0:v1, u0:u1]``.
    """

    mask: Bool[np.ndarray, "H W"]
    px_per_cm: float | None = field(default=None)

    def __post_init__(self):
        m = _check_mask(self.mask)
        if not m.any():
            raise WiltfitError("mask is empty: no leaf pixels to make a silhouette from")
        m = np.array(m, dtype=bool, copy=True)
        m.setflags(write=False)
        object.__setattr__(self, "mask", m)
        if self.px_per_cm is not None:
            object.__setattr__(self, "px_per_cm", check_positive(self.px_per_cm, "px_per_cm"))

    @classmethod
    def from_image(cls, image, *, px_per_cm: float | None = None, **segment_kwargs) -> "Silhouette":
        """Segment an image (:func:`wiltfit.segmentation.segment_leaf`) and wrap the mask.

        ``segment_kwargs`` go to ``segment_leaf`` (``method``, ``seed``, ``roi``, ``component``,
        ``grabcut``, …).
        """
        from .segmentation import segment_leaf

        return cls(segment_leaf(image, **segment_kwargs), px_per_cm=px_per_cm)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the image."""
        return self.mask.shape

    @cached_property
    def area_px(self) -> int:
        return int(np.count_nonzero(self.mask))

    @property
    def area_cm2(self) -> float:
        """Leaf area, cm² (needs ``px_per_cm``)."""
        if self.px_per_cm is None:
            raise WiltfitError("area_cm2 needs px_per_cm; build the Silhouette with px_per_cm=")
        return self.area_px / self.px_per_cm**2

    @cached_property
    def bbox(self) -> tuple[int, int, int, int]:
        rows = np.flatnonzero(self.mask.any(axis=1))
        cols = np.flatnonzero(self.mask.any(axis=0))
        return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1

    @cached_property
    def centroid(self) -> Float[np.ndarray, "2"]:
        """Mean ``(u, v)`` of the leaf pixels, px."""
        v, u = np.nonzero(self.mask)
        return np.array([u.mean(), v.mean()])

    @cached_property
    def contours(self) -> list[Float[np.ndarray, "k 2"]]:
        from scipy import ndimage
        from skimage.measure import find_contours

        lab, n = ndimage.label(self.mask)
        outers, holes = [], []
        for k, sl in enumerate(ndimage.find_objects(lab), start=1):
            v0, u0 = sl[0].start, sl[1].start
            sub = np.pad(lab[sl] == k, 1).astype(np.float64)
            rings = []
            for c in find_contours(sub, 0.5):
                c = c[:-1] if np.allclose(c[0], c[-1]) else c
                if len(c) < 3:
                    continue
                uv = np.column_stack([c[:, 1] - 1 + u0, c[:, 0] - 1 + v0])
                rings.append(uv)
            if not rings:
                continue
            areas = [abs(_ring_area(r)) for r in rings]
            i_out = int(np.argmax(areas))
            for i, r in enumerate(rings):
                a = _ring_area(r)
                if i == i_out:
                    outers.append((abs(a), r if a > 0 else r[::-1]))
                else:
                    holes.append((abs(a), r if a < 0 else r[::-1]))
        outers.sort(key=lambda x: -x[0])
        holes.sort(key=lambda x: -x[0])
        out = [np.ascontiguousarray(r) for _, r in outers + holes]
        for r in out:
            r.setflags(write=False)
        return out

    @cached_property
    def n_outer(self) -> int:
        """How many of :attr:`contours` are outer boundaries (the rest bound holes)."""
        return sum(1 for c in self.contours if _ring_area(c) > 0)

    @cached_property
    def sdf(self) -> Float[np.ndarray, "H W"]:
        d = signed_distance(self.mask)
        d.setflags(write=False)
        return d

    @property
    def perimeter_px(self) -> float:
        """Length of the outer boundaries, px."""
        return float(
            sum(
                np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1).sum()
                for c in self.contours[: self.n_outer]
            )
        )

    def boundary_samples(self, n: int, *, all_outer: bool = False) -> Float[np.ndarray, "n 2"]:
        """``n`` points evenly spaced by arc length on the outer boundary, ``(u, v)`` px.

        Parameters
        ----------
        n : int
            Number of points (≥ 1).
        all_outer : bool
            Spread the points over every outer boundary (a plant in pieces), in proportion to
            their lengths; default only the largest component's boundary.
        """
        n = check_int(n, "n", 1)
        rings = self.contours[: self.n_outer] if all_outer else self.contours[:1]
        if len(rings) == 1:
            return _resample_closed(rings[0], n)
        lengths = np.array(
            [np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1).sum() for c in rings]
        )
        counts = np.floor(n * lengths / lengths.sum()).astype(int)
        counts[: n - counts.sum()] += 1
        return np.vstack([_resample_closed(c, k) for c, k in zip(rings, counts) if k > 0])

    def interior_samples(self, n: int, rng=None) -> Float[np.ndarray, "n 2"]:
        """``n`` points uniformly distributed over the leaf, ``(u, v)`` px.

        Parameters
        ----------
        n : int
            Number of points.
        rng : numpy.random.Generator or int, optional
            Random source (or a seed); default a fresh unseeded generator.
        """
        n = check_int(n, "n", 1)
        rng = np.random.default_rng(rng)
        v, u = np.nonzero(self.mask)
        pick = rng.integers(0, u.size, size=n)
        jitter = rng.uniform(-0.5, 0.5, size=(n, 2))
        return np.column_stack([u[pick], v[pick]]).astype(np.float64) + jitter

    def iou(self, other) -> float:
        """IoU with another silhouette or mask of the same image size."""
        m = other.mask if isinstance(other, Silhouette) else other
        return mask_iou(self.mask, m)
