"""Leaf outlines (paper §4.1): two boundary curves and a midvein, in the leaf frame.

An :class:`Outline` is what every later stage starts from. Coordinates are centimetres, the leaf
flat in the XY plane with its base (petiole junction) at the origin and its tip at ``(L, 0)`` on
+X; +Y is the leaf's left.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Float

from ._errors import WiltfitError
from .images import check_int, check_number

__all__ = ["Outline", "parametric", "preset", "PRESETS", "lobe_tips"]


@dataclass(frozen=True, eq=False)
class Outline:
    """A leaf outline: two boundary curves from base to tip and a midvein curve.

    Attributes
    ----------
    left : (a, 2) float
        Boundary on the +Y side, from the base ``(0, 0)`` to the tip ``(L, 0)``, cm.
    right : (b, 2) float
        Boundary on the -Y side, from the base to the tip, cm.
    midvein : (m, 2) float
        Midvein feature points from the base to the tip, cm.
    name : str
        A label (preset name, scan file name) carried into outputs.
    """

    left: Float[np.ndarray, "a 2"]
    right: Float[np.ndarray, "b 2"]
    midvein: Float[np.ndarray, "m 2"]
    name: str = field(default="leaf")

    def __post_init__(self):
        for nm in ("left", "right", "midvein"):
            a = np.asarray(getattr(self, nm), dtype=float)
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 2:
                raise WiltfitError(f"outline {nm} must have shape (k, 2) with k >= 2; got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise WiltfitError(f"outline {nm} contains NaN or infinite coordinates")
            a.setflags(write=False)
            object.__setattr__(self, nm, a)

    @property
    def base(self) -> Float[np.ndarray, "2"]:
        """The leaf base (petiole junction), normally ``(0, 0)``."""
        return self.midvein[0]

    @property
    def tip(self) -> Float[np.ndarray, "2"]:
        """The leaf tip, normally ``(L, 0)``."""
        return self.midvein[-1]

    @property
    def length(self) -> float:
        """Straight base-to-tip distance, cm."""
        return float(np.linalg.norm(self.tip - self.base))

    def polygon(self) -> Float[np.ndarray, "p 2"]:
        """The closed boundary as one counter-clockwise ring (first point not repeated).

        Goes base → along ``right`` → tip → back along ``left`` → (base).
        """
        ring = np.concatenate([self.right, self.left[::-1][1:-1]], axis=0)
        return ring

    @property
    def area(self) -> float:
        """Area enclosed by the boundary, cm²."""
        x, y = self.polygon().T
        return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))

    # ----------------------------------------------------------------------------------------
    # construction and validation

    @classmethod
    def from_polylines(
        cls,
        left: Float[np.ndarray, "a 2"],
        right: Float[np.ndarray, "b 2"],
        midvein: Float[np.ndarray, "m 2"] | None = None,
        *,
        name: str = "leaf",
        to_leaf_frame: bool = True,
    ) -> "Outline":
        """An outline from user polylines (cm), checked.

        Parameters
        ----------
        left, right : (k, 2) float
            The two boundary curves, each from the leaf base to the tip, cm. ``left`` is the side
            that ends up on +Y. They must share their first point (the base) and their last point
            (the tip).
        midvein : (m, 2) float, optional
            Midvein feature points from base to tip; a straight base→tip line if omitted.
        name : str
            Label carried into outputs.
        to_leaf_frame : bool
            Move and turn the curves so the base is at the origin and the tip on +X (a rigid
            motion; lengths and areas unchanged). If the left curve then lies on -Y, the two
            curves are swapped.

        Raises
        ------
        WiltfitError
            If a curve has the wrong shape, the curves do not meet at a common base and tip, or
            the boundary is degenerate or crosses itself (see :meth:`validate`).
        """
        arrs = {}
        for nm, a in (("left", left), ("right", right), ("midvein", midvein)):
            if a is None:
                continue
            a = np.asarray(a)
            if a.ndim != 2:
                raise WiltfitError(f"{nm} must be a 2-D array of points (k, 2); got ndim {a.ndim}")
            if a.shape[1] != 2 or a.shape[0] < 2:
                raise WiltfitError(f"{nm} must have shape (k, 2) with k >= 2; got {a.shape}")
            if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
                raise WiltfitError(f"{nm} must hold real numbers; got dtype {a.dtype}")
            arrs[nm] = a.astype(float)
        L, R = arrs["left"], arrs["right"]
        scale = max(np.ptp(np.concatenate([L, R]), axis=0).max(), 1e-300)
        tol = 1e-6 * scale
        if np.linalg.norm(L[0] - R[0]) > tol:
            raise WiltfitError(
                "outline has no base: left and right must start at the same point (the leaf "
                f"base); got {L[0].tolist()} and {R[0].tolist()}"
            )
        if np.linalg.norm(L[-1] - R[-1]) > tol:
            raise WiltfitError(
                "outline has no tip: left and right must end at the same point (the leaf tip); "
                f"got {L[-1].tolist()} and {R[-1].tolist()}"
            )
        base, tip = L[0].copy(), L[-1].copy()
        M = arrs.get("midvein")
        if M is None:
            M = np.stack([base, tip])
        if to_leaf_frame:
            d = tip - base
            if np.linalg.norm(d) <= tol:
                raise WiltfitError("outline is degenerate: its base and tip coincide")
            c, s = d / np.linalg.norm(d)
            rot = np.array([[c, s], [-s, c]])  # turns d onto +X

            def tf(a):
                return (a - base) @ rot.T

            L, R, M = tf(L), tf(R), tf(M)
            # the left curve belongs on +Y: the ring base -> right -> tip -> left must run
            # counter-clockwise
            ring = np.concatenate([R, L[::-1][1:-1]])
            x, y = ring.T
            if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) < 0:
                L, R = R, L
        L[0] = R[0] = M[0] = L[0]
        L[-1] = R[-1] = M[-1] = L[-1]
        out = cls(L, R, M, name=name)
        out.validate()
        return out

    def validate(self) -> "Outline":
        """Check that this outline can be meshed; return it unchanged.

        Raises
        ------
        WiltfitError
            If the boundary curves do not share a base and a tip, the boundary has fewer than
            three distinct points or (nearly) no area, the ring crosses or touches itself, the
            ring runs clockwise (left and right swapped), or the midvein leaves the blade.
        """
        import shapely

        scale = max(np.ptp(np.concatenate([self.left, self.right]), axis=0).max(), 1e-300)
        tol = 1e-6 * scale
        if np.linalg.norm(self.left[0] - self.right[0]) > tol or np.linalg.norm(
            self.midvein[0] - self.left[0]
        ) > tol:
            raise WiltfitError(
                "outline has no base: left, right and midvein must start at the same point"
            )
        if np.linalg.norm(self.left[-1] - self.right[-1]) > tol:
            raise WiltfitError("outline has no tip: left and right must end at the same point")
        if self.length <= tol:
            raise WiltfitError("outline is degenerate: its base and tip coincide")
        ring = _dedupe(self.polygon(), tol)
        if ring.shape[0] < 3:
            raise WiltfitError(
                f"outline is degenerate: its boundary has {ring.shape[0]} distinct points (need >= 3)"
            )
        x, y = ring.T
        signed = 0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        if abs(signed) <= 1e-6 * scale * scale:
            raise WiltfitError("outline is degenerate: its boundary encloses no area")
        lr = shapely.LinearRing(ring)
        if not lr.is_simple:
            raise WiltfitError(
                "outline boundary crosses or touches itself (self-intersecting); the left and "
                "right curves may only meet at the base and the tip"
            )
        if signed < 0:
            raise WiltfitError(
                "outline runs clockwise: the left curve must lie on +Y and the right on -Y "
                "(use Outline.from_polylines to fix the frame)"
            )
        poly = shapely.Polygon(ring)
        mid = shapely.LineString(self.midvein)
        if not poly.buffer(tol).covers(mid):
            raise WiltfitError("outline midvein leaves the leaf blade")
        return self

    def shapely(self):
        """The blade as a ``shapely.Polygon`` (cm)."""
        import shapely

        return shapely.Polygon(self.polygon())

    def resampled(self, n_per_side: int) -> "Outline":
        """The same outline with each boundary curve resampled to ``n_per_side`` points evenly
        spaced in arc length (base and tip kept)."""
        n = check_int(n_per_side, "n_per_side", 3)
        return Outline(
            _resample(self.left, n), _resample(self.right, n), self.midvein, name=self.name
        )


def _dedupe(ring: np.ndarray, tol: float) -> np.ndarray:
    keep = np.linalg.norm(ring - np.roll(ring, 1, axis=0), axis=1) > tol
    return ring[keep] if keep.any() else ring[:1]


def _resample(curve: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = np.linspace(0.0, s[-1], n)
    out = np.stack([np.interp(target, s, curve[:, 0]), np.interp(target, s, curve[:, 1])], 1)
    out[0], out[-1] = curve[0], curve[-1]
    return out


# --------------------------------------------------------------------------------------------
# parametric generator and presets


def parametric(
    length_cm: float = 12.0,
    width_cm: float | None = None,
    *,
    points_per_side: int = 44,
    midvein_points: int = 21,
    center: float = 0.35,
    lobes_per_side: int = 2,
    lobe_depth: float = 0.15,
    lobe_sharpness: float = 1.0,
    lobe_spread_deg: float = 140.0,
    basal_sinus: float = 0.5,
    tip_pointedness: float = 0.3,
    asymmetry: float = 0.0,
    name: str = "parametric",
) -> Outline:
    """A parametric leaf outline (paper §4.1): length, width, feature points and shape.

    The boundary is a radius function around a centre on the midvein: an elliptic envelope with
    a pointed tip, cut by ``lobes_per_side`` sinuses per side over ``lobe_spread_deg`` from the
    tip, and closed by a basal sinus that reaches the base at the origin (a cordate base when
    ``center > 0``). The result is star-shaped about the centre, so it never crosses itself.
    Finally the blade is scaled across the midvein to the requested width.

    Parameters
    ----------
    length_cm : float
        Base-to-tip length along the midvein (+X), cm.
    width_cm : float, optional
        Largest width across the midvein (Y extent), cm; default ``0.9 * length_cm``.
    points_per_side : int
        Feature points on each boundary curve, base and tip included (>= 5).
    midvein_points : int
        Feature points on the midvein, base and tip included (>= 2).
    center : float
        Centre of the radius function as a fraction of the length, in (0, 0.8]; the blade
        reaches behind the base (basal lobes) by up to about this much.
    lobes_per_side : int
        Sinuses per side between the tip and the basal lobe (0 for an entire margin).
    lobe_depth : float
        Depth of the sinuses as a fraction of the radius, in [0, 0.9].
    lobe_sharpness : float
        Exponent >= 0.3 shaping the sinuses: larger makes narrow, deep-cut sinuses between
        broad lobes (watermelon), 1 gives smooth undulation (cucumber).
    lobe_spread_deg : float
        Angle from the tip, seen from the centre, of the last (basal) lobe, degrees, in
        (30, 175).
    basal_sinus : float
        How sharply the blade closes in to the base behind the basal lobes, in (0, 1].
    tip_pointedness : float
        Extra length of the tip region (0 = elliptic tip), in [0, 1].
    asymmetry : float
        Relative difference in width between left and right halves, in (-0.5, 0.5).
    name : str
        Label carried into outputs.

    Returns
    -------
    Outline
        Base at the origin, tip at ``(length_cm, 0)``, left on +Y, cm.
    """
    L = check_number(length_cm, "length_cm", 0.0, lo_open=True)
    W = 0.9 * L if width_cm is None else check_number(width_cm, "width_cm", 0.0, lo_open=True)
    n = check_int(points_per_side, "points_per_side", 5)
    m = check_int(midvein_points, "midvein_points", 2)
    c = check_number(center, "center", 0.0, 0.8, lo_open=True)
    k = check_int(lobes_per_side, "lobes_per_side", 0)
    depth = check_number(lobe_depth, "lobe_depth", 0.0, 0.9)
    sharp = check_number(lobe_sharpness, "lobe_sharpness", 0.3, 20.0)
    spread = check_number(lobe_spread_deg, "lobe_spread_deg", 30.0, 175.0)
    if spread == 30.0:
        raise WiltfitError(f"lobe_spread_deg must be > 30; got {spread}")
    bs = check_number(basal_sinus, "basal_sinus", 0.0, 1.0, lo_open=True)
    tp = check_number(tip_pointedness, "tip_pointedness", 0.0, 1.0)
    asym = check_number(asymmetry, "asymmetry", -0.49, 0.49)

    cx = c * L
    theta_spread = np.deg2rad(spread)
    dense = 2000
    th = np.linspace(0.0, np.pi, dense)
    a = (L - cx) / (1.0 + tp)  # envelope radius towards the tip, before the pointed tip
    b = W / 2  # the width is fixed exactly afterwards
    env = 1.0 / np.sqrt((np.cos(th) / a) ** 2 + (np.sin(th) / b) ** 2)
    # pointed tip: stretch the envelope near theta = 0 so that r(0) = L - cx
    env = env * (1.0 + tp * np.exp(-((th / 0.3) ** 2)))
    if k > 0:
        phase = np.clip(th / theta_spread, 0.0, 1.0) * k
        s = np.sin(np.pi * phase) ** 2
        cut = 1.0 - depth * s ** sharp
    else:
        cut = np.ones_like(th)
    r = env * cut
    # basal sinus: beyond the basal lobe the boundary closes in to the base (distance cx)
    r_lobe = np.interp(theta_spread, th, r)
    behind = th > theta_spread
    u = (th[behind] - theta_spread) / (np.pi - theta_spread)
    fall = 1.0 - (1.0 - np.cos(np.pi * u)) / 2.0
    fall = fall ** (1.0 / bs)
    r[behind] = cx + (r_lobe - cx) * fall
    pts = np.stack([cx + r * np.cos(th), r * np.sin(th)], 1)
    pts[0] = [L, 0.0]
    pts[-1] = [0.0, 0.0]
    half = pts[::-1]  # base -> tip, on +Y
    ymax = half[:, 1].max()
    left = _resample(half * [1.0, (1 + asym) / ymax], n)
    right = _resample(half * [1.0, -(1 - asym) / ymax], n)
    # exact width after resampling (a scaling across the midvein keeps the ring simple)
    span = left[:, 1].max() - right[:, 1].min()
    left[:, 1] *= W / span
    right[:, 1] *= W / span
    mid = np.stack([np.linspace(0.0, L, m), np.zeros(m)], 1)
    return Outline.from_polylines(left, right, mid, name=name, to_leaf_frame=False)


PRESETS: dict[str, dict] = {
    # Cucumber (Cucumis sativus): broad, cordate, palmately 3-5 angled with shallow lobes.
    "cucumber": dict(
        width_ratio=1.0, points_per_side=44, center=0.35, lobes_per_side=2, lobe_depth=0.15,
        lobe_sharpness=1.0, lobe_spread_deg=135.0, basal_sinus=0.6, tip_pointedness=0.3,
    ),
    # Watermelon (Citrullus lanatus): deeply pinnatifid, three to five lobes with narrow sinuses.
    "watermelon": dict(
        width_ratio=0.85, points_per_side=81, center=0.3, lobes_per_side=2, lobe_depth=0.6,
        lobe_sharpness=2.5, lobe_spread_deg=130.0, basal_sinus=0.7, tip_pointedness=0.2,
    ),
}


def preset(name: str, *, length_cm: float = 12.0, **overrides) -> Outline:
    """A preset outline: ``"cucumber"`` (cordate, shallow lobes) or ``"watermelon"`` (deeply
    lobed), ``length_cm`` long (cm). Keyword overrides go to :func:`parametric`
    (``width_cm``, ``points_per_side``, ...)."""
    if not isinstance(name, str) or name not in PRESETS:
        raise WiltfitError(f"preset name must be one of {sorted(PRESETS)}; got {name!r}")
    L = check_number(length_cm, "length_cm", 0.0, lo_open=True)
    kw = dict(PRESETS[name])
    ratio = kw.pop("width_ratio")
    kw.setdefault("width_cm", ratio * L)
    kw.update(overrides)
    kw.setdefault("name", name)
    return parametric(L, **kw)


def lobe_tips(outline: Outline, center: Float[np.ndarray, "2"], count: int) -> np.ndarray:
    """Boundary points farthest from ``center`` in angle sectors: approximate lobe tips.

    Returns ``count`` points per side of the midvein (left first, from tip toward base), cm,
    chosen as local maxima of distance to ``center`` along each boundary curve, largest first.
    """
    out = []
    for curve in (outline.left, outline.right):
        d = np.linalg.norm(curve - center, axis=1)
        # local maxima excluding the tip and the base
        idx = [i for i in range(1, len(d) - 2) if d[i] >= d[i - 1] and d[i] >= d[i + 1]]
        idx = sorted(idx, key=lambda i: -d[i])[:count]
        idx = sorted(idx, key=lambda i: -curve[i, 0])
        out.extend(curve[i] for i in idx)
    return np.array(out).reshape(-1, 2)
