"""Venation skeletons (paper §4.2): a tree of joints along the veins of a leaf.

A :class:`Skeleton` holds the arrays that :func:`wiltfit.pose` takes: ``rest (n, 3)`` joint
positions in cm (leaf frame, z = 0 at rest) and ``parent (n,)`` with ``parent[0] == -1`` and
``parent[i] < i``, plus which vein each joint belongs to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Float, Int

from ._errors import WiltfitError
from .images import check_int, check_number, check_points, finite_vector
from .kinematics import check_tree
from .outline import Outline

__all__ = [
    "Skeleton",
    "VeinSpec",
    "skeleton_from_veins",
    "pinnate",
    "actinodromous",
    "midvein_spec",
    "joints_along",
    "check_inside",
]


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A venation skeleton.

    Attributes
    ----------
    rest : (n, 3) float
        Joint rest positions, cm. Joint 0 is the root: the leaf base.
    parent : (n,) int
        ``parent[0] == -1``, ``0 <= parent[i] < i``.
    vein : (n,) int
        Index into ``vein_names`` of the vein each joint ends a segment of; the root belongs to
        vein 0 (the midvein, or the first primary).
    vein_names : tuple of str
        Names of the veins, e.g. ``("midvein", "secondary_L1", ...)``.
    """

    rest: Float[np.ndarray, "n 3"]
    parent: Int[np.ndarray, " n"]
    vein: Int[np.ndarray, " n"]
    vein_names: tuple[str, ...] = field(default=("midvein",))

    def __post_init__(self):
        rest = np.asarray(self.rest, dtype=float)
        if rest.ndim != 2 or rest.shape[1] != 3:
            raise WiltfitError(f"skeleton rest must have shape (n, 3); got {rest.shape}")
        parent = check_tree(self.parent)
        if parent.shape[0] != rest.shape[0]:
            raise WiltfitError(
                f"skeleton parent must have shape ({rest.shape[0]},); got {parent.shape}"
            )
        vein = np.asarray(self.vein, dtype=np.int64)
        if vein.shape != parent.shape:
            raise WiltfitError(f"skeleton vein must have shape {parent.shape}; got {vein.shape}")
        if vein.min() < 0 or vein.max() >= len(self.vein_names):
            raise WiltfitError(
                f"skeleton vein indices must lie in [0, {len(self.vein_names)}); "
                f"got {vein.min()}..{vein.max()}"
            )
        bones = np.linalg.norm(rest[1:] - rest[parent[1:]], axis=1)
        if bones.size and bones.min() <= 0:
            i = int(np.argmin(bones)) + 1
            raise WiltfitError(f"skeleton joint {i} coincides with its parent (zero-length bone)")
        for a in (rest, parent, vein):
            a.setflags(write=False)
        object.__setattr__(self, "rest", rest)
        object.__setattr__(self, "parent", parent)
        object.__setattr__(self, "vein", vein)
        object.__setattr__(self, "vein_names", tuple(self.vein_names))

    @property
    def n_joints(self) -> int:
        return int(self.rest.shape[0])

    def vein_joints(self, k: int) -> Int[np.ndarray, " m"]:
        """Indices of vein ``k``'s joints root to tip, starting with the joint it grows from."""
        idx = np.nonzero(self.vein == k)[0]
        if k != 0 and idx.size:
            idx = np.concatenate([[self.parent[idx[0]]], idx])
        return idx

    @property
    def bone_lengths(self) -> Float[np.ndarray, " n"]:
        """Length of the bone ending at each joint (0 for the root), cm."""
        out = np.zeros(self.n_joints)
        out[1:] = np.linalg.norm(self.rest[1:] - self.rest[self.parent[1:]], axis=1)
        return out


@dataclass(frozen=True)
class VeinSpec:
    """One vein of a venation skeleton (paper §4.2): start point, end point, segment count.

    Attributes
    ----------
    name : str
        Vein name, unique within a skeleton (``"midvein"``, ``"secondary_L1"``, ...).
    start : (2,) float
        Start point, cm, leaf frame. The first vein starts at the leaf base (the root joint);
        a later vein is attached to the joint of its ``parent`` vein nearest to ``start``, and
        its first segment runs from that joint.
    end : (2,) float
        End point, cm.
    segments : int
        Number of equal segments the vein is cut into (its joints, not counting the start).
    parent : str or None
        Name of the vein this one grows from; ``None`` only for the first vein.
    path : (k, 2) float, optional
        Points of a curved course between ``start`` and ``end`` (cm; e.g. a curved midvein
        along the leaf's centreline): the joints are placed along it instead of on the straight
        line, so that every bone (a straight segment between joints) stays on the blade (see
        :func:`joints_along`). ``None``: the straight line.
    """

    name: str
    start: tuple[float, float]
    end: tuple[float, float]
    segments: int
    parent: str | None = None
    path: tuple[tuple[float, float], ...] | None = None


def joints_along(
    path: Float[np.ndarray, "k 2"], segments: int, blade=None
) -> Float[np.ndarray, "n 2"]:
    """``segments + 1`` points along a polyline, from its first point to its last, cm.

    Without ``blade``: evenly spaced by arc length on the polyline. With ``blade`` (a shapely
    polygon): the polyline is first replaced by as few straight pieces as keep on the blade and
    within a small tolerance of it (0.5 % of its length, more if needed); their corners become
    points and each piece gets a share of the segments in proportion to its length (at least
    one), evenly spaced on it. Every straight segment between consecutive points then lies on
    the blade: a curved midvein's bones cut no corner off the leaf (a tip curled into a hook
    gets a joint at the bend). If the path needs more corners than ``segments`` allows, the
    even spacing is returned.
    """
    segments = check_int(segments, "segments", 1)
    path = check_points(path, "path", min_count=1, unit="cm")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 0])
    path = path[keep]
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(arc[-1])
    if total <= 0:
        raise WiltfitError("a vein path has zero length")

    def even(poly_pts, n):
        sg = np.linalg.norm(np.diff(poly_pts, axis=0), axis=1)
        ac = np.concatenate([[0.0], np.cumsum(sg)])
        t = np.linspace(0.0, ac[-1], n + 1)
        return np.column_stack([np.interp(t, ac, poly_pts[:, 0]), np.interp(t, ac, poly_pts[:, 1])])

    if blade is None or len(path) == 2:
        return even(path, segments)
    grown = blade.buffer(1e-6 * total)
    corners = None
    for tol in total * np.array([0.005, 0.01, 0.02, 0.04]):
        corners = _pull_string(path, grown, float(tol))
        if len(corners) - 1 <= segments:
            break
    if corners is None or len(corners) - 1 > segments:
        return even(path, segments)
    lengths = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    share = np.maximum(1, np.floor(segments * lengths / lengths.sum()).astype(int))
    while share.sum() > segments:  # take back from the longest pieces per segment
        share[int(np.argmax(np.where(share > 1, lengths / share, -np.inf)))] -= 1
    while share.sum() < segments:  # give to the pieces with the longest segments
        share[int(np.argmax(lengths / share))] += 1
    pts = [corners[:1]]
    for (p, q), n in zip(zip(corners[:-1], corners[1:]), share):
        pts.append(p + (q - p) * (np.arange(1, n + 1) / n)[:, None])
    return np.vstack(pts)


def _pull_string(path: np.ndarray, grown, tol: float) -> np.ndarray:
    """Greedy simplification: from each corner, the farthest later vertex of ``path`` whose
    chord lies in ``grown`` and passes within ``tol`` of every vertex it skips."""
    import shapely

    n = len(path)

    def ok(i, j):
        if not grown.covers(shapely.LineString([path[i], path[j]])):
            return False
        if j <= i + 1:
            return True
        p, q = path[i], path[j]
        d = q - p
        L = float(np.linalg.norm(d))
        r = path[i + 1 : j] - p
        if L == 0:
            return bool(np.all(np.linalg.norm(r, axis=1) <= tol))
        off = np.abs(r[:, 0] * d[1] - r[:, 1] * d[0]) / L
        return bool(np.all(off <= tol))

    out = [0]
    i = 0
    while i < n - 1:
        # the farthest vertex reachable: bisect on the last one that works, stepping on
        lo, hi = i + 1, n - 1
        if ok(i, hi):
            lo = hi
        else:
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if ok(i, mid):
                    lo = mid
                else:
                    hi = mid
        out.append(lo)
        i = lo
    return path[out]


def skeleton_from_veins(
    veins: list[VeinSpec], outline: Outline | None = None
) -> Skeleton:
    """Build a :class:`Skeleton` from vein specs.

    Parameters
    ----------
    veins : list of VeinSpec
        The first is the main vein (midvein or first primary) and starts at the root joint;
        every later vein names a ``parent`` listed before it and is attached to that vein's
        joint nearest to its ``start``.
    outline : Outline, optional
        If given, every vein segment must lie inside the blade (:func:`check_inside`).

    Returns
    -------
    Skeleton
        Joints in vein order (root first), z = 0, cm.

    Raises
    ------
    WiltfitError
        If ``veins`` is empty, a name repeats, a ``parent`` is unknown or comes later, a vein
        has fewer than one segment or zero length, or a vein leaves the outline.
    """
    if isinstance(veins, VeinSpec):
        veins = [veins]
    veins = list(veins)
    if not veins:
        raise WiltfitError("veins must list at least one VeinSpec")
    names: list[str] = []
    rest = []
    parent: list[int] = []
    vein_of: list[int] = []
    joints_of: dict[str, list[int]] = {}
    for k, spec in enumerate(veins):
        if not isinstance(spec, VeinSpec):
            raise WiltfitError(f"veins[{k}] must be a VeinSpec; got {type(spec).__name__}")
        if spec.name in joints_of:
            raise WiltfitError(f"veins[{k}].name {spec.name!r} is used twice")
        seg = check_int(spec.segments, f"veins[{k}].segments", 1)
        start = finite_vector(spec.start, f"veins[{k}].start", 2, "a point (x, y) in cm")
        end = finite_vector(spec.end, f"veins[{k}].end", 2, "a point (x, y) in cm")
        if k == 0:
            if spec.parent is not None:
                raise WiltfitError(f"veins[0].parent must be None (the first vein is the root); got {spec.parent!r}")
            rest.append(start)
            parent.append(-1)
            vein_of.append(0)
            attach = 0
            joints_of[spec.name] = [0]
        else:
            if spec.parent not in joints_of:
                raise WiltfitError(
                    f"veins[{k}].parent must name an earlier vein ({sorted(joints_of)}); got {spec.parent!r}"
                )
            cand = joints_of[spec.parent]
            d = np.linalg.norm(np.asarray(rest)[cand] - start, axis=1)
            attach = cand[int(np.argmin(d))]
            start = rest[attach]
            joints_of[spec.name] = [attach]
        if np.linalg.norm(end - start) <= 1e-9 * max(1.0, np.abs(end).max()):
            raise WiltfitError(f"veins[{k}] ({spec.name!r}) has zero length")
        prev = attach
        if spec.path is None:
            points = [start + (end - start) * (s / seg) for s in range(1, seg + 1)]
        else:
            course = check_points(spec.path, f"veins[{k}].path", min_count=1, unit="cm")
            course = np.vstack([start, course, end])
            points = list(joints_along(course, seg, None if outline is None else outline.shapely())[1:])
        for p in points:
            rest.append(p)
            parent.append(prev)
            vein_of.append(k)
            prev = len(rest) - 1
            joints_of[spec.name].append(prev)
        names.append(spec.name)
    xyz = np.zeros((len(rest), 3))
    xyz[:, :2] = np.asarray(rest)
    sk = Skeleton(xyz, np.array(parent, dtype=np.int64), np.array(vein_of, dtype=np.int64), tuple(names))
    if outline is not None:
        check_inside(sk, outline)
    return sk


def check_inside(skeleton: Skeleton, outline: Outline) -> None:
    """Raise :class:`WiltfitError` naming the first vein that leaves the outline's blade."""
    import shapely

    poly = outline.shapely()
    tol = 1e-6 * max(outline.length, 1e-300)
    grown = poly.buffer(tol)
    a = skeleton.rest[skeleton.parent[1:], :2]
    b = skeleton.rest[1:, :2]
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    ok = shapely.covers(grown, lines)
    if not np.all(ok):
        j = int(np.nonzero(~ok)[0][0]) + 1
        vname = skeleton.vein_names[skeleton.vein[j]]
        raise WiltfitError(
            f"vein {vname!r} leaves the outline (segment to joint {j} at "
            f"{np.round(skeleton.rest[j, :2], 3).tolist()} cm)"
        )


def _ray_exit(poly, origin: np.ndarray, direction: np.ndarray, far: float) -> float:
    """Distance from ``origin`` along ``direction`` to where the ray first leaves ``poly``."""
    import shapely

    d = direction / np.linalg.norm(direction)
    # start a hair inside so a ray from a boundary point (the base) is not cut at once
    eps = 1e-9 * far
    line = shapely.LineString([origin + eps * d, origin + far * d])
    inter = poly.intersection(line)
    best = 0.0
    for g in getattr(inter, "geoms", [inter]):
        if g.is_empty or g.geom_type != "LineString":
            continue
        c = np.asarray(g.coords)
        if np.linalg.norm(c[0] - (origin + eps * d)) < 1e-7 * far:
            best = max(best, float(np.linalg.norm(c[-1] - origin)))
    return best


def midvein_spec(outline: Outline, segments: int) -> VeinSpec:
    """The midvein of a skeleton for ``outline``: the straight base→tip line (the leaf frame's
    +X axis) if it lies on the blade, else the outline's own midvein (a curved leaf, whose
    straight chord leaves the blade: the midvein follows the leaf's centreline, and
    :func:`joints_along` places its joints so that no bone leaves the blade)."""
    import shapely

    base, tip = outline.base, outline.tip
    tol = 1e-6 * max(outline.length, 1e-300)
    if outline.shapely().buffer(tol).covers(shapely.LineString([base, tip])) or len(outline.midvein) < 3:
        return VeinSpec("midvein", tuple(base), tuple(tip), segments)
    course = tuple(map(tuple, np.asarray(outline.midvein)[1:-1]))
    return VeinSpec("midvein", tuple(base), tuple(tip), segments, path=course)


def _midvein_joints(spec: VeinSpec, outline: Outline) -> np.ndarray:
    base, end = np.asarray(spec.start, float), np.asarray(spec.end, float)
    if spec.path is None:
        return base + (end - base) * (np.arange(spec.segments + 1) / spec.segments)[:, None]
    course = np.vstack([base, np.asarray(spec.path, float), end])
    return joints_along(course, spec.segments, outline.shapely())


def _tangent(points: np.ndarray, j: int) -> np.ndarray:
    a, b = points[max(j - 1, 0)], points[min(j + 1, len(points) - 1)]
    d = b - a
    return d / np.linalg.norm(d)


def pinnate(
    outline: Outline,
    *,
    midvein_segments: int = 20,
    secondaries_per_side: int = 1,
    secondary_segments: int = 4,
    first: float = 0.15,
    last: float = 0.6,
    angle_deg: float = 50.0,
    reach: float = 0.85,
    ends: Float[np.ndarray, "k 2"] | None = None,
) -> Skeleton:
    """Pinnate venation: a midvein with secondaries attached along it on both sides.

    Parameters
    ----------
    outline : Outline
        The blade; the midvein follows a straight base→tip line, or the outline's own midvein
        where that line would leave the blade (a curved leaf; see :func:`midvein_spec`).
    midvein_segments : int
        Segments of the midvein (>= 1).
    secondaries_per_side : int
        Secondary veins on each side (>= 0).
    secondary_segments : int
        Segments of each secondary (>= 1).
    first, last : float
        Where along the midvein (fraction of its length) the first and last secondaries attach.
    angle_deg : float
        Angle between each secondary and the midvein (toward the tip), degrees, in (0, 180).
    reach : float
        How far toward the margin a secondary runs, as a fraction of the distance from its
        joint to the margin along its direction, in (0, 1).
    ends : (2 * secondaries_per_side, 2) float, optional
        Points the secondaries aim at instead of ``angle_deg`` (e.g. lobe tips), cm, in the
        order L1, R1, L2, R2, ...; each vein runs ``reach`` of the way from its joint to its
        point.

    Returns
    -------
    Skeleton
        Vein 0 is ``"midvein"``; secondaries are ``"secondary_L1"``, ``"secondary_R1"``, ...
        (L = +Y side), numbered from the base.
    """
    if not isinstance(outline, Outline):
        raise WiltfitError(f"outline must be an Outline; got {type(outline).__name__}")
    nm = check_int(midvein_segments, "midvein_segments", 1)
    ns = check_int(secondaries_per_side, "secondaries_per_side", 0)
    nseg = check_int(secondary_segments, "secondary_segments", 1)
    f0 = check_number(first, "first", 0.0, 1.0)
    f1 = check_number(last, "last", 0.0, 1.0)
    ang = check_number(angle_deg, "angle_deg", 0.0, 180.0, lo_open=True)
    if ang == 180.0:
        raise WiltfitError(f"angle_deg must be < 180; got {ang}")
    rch = check_number(reach, "reach", 0.0, 1.0, lo_open=True)
    if rch == 1.0:
        raise WiltfitError(f"reach must be < 1; got {rch}")
    base, tip = outline.base, outline.tip
    specs = [midvein_spec(outline, nm)]
    mid = _midvein_joints(specs[0], outline)
    poly = outline.shapely()
    far = 4.0 * (np.ptp(outline.polygon(), axis=0).max() + 1.0)
    chord = (tip - base) / np.linalg.norm(tip - base)
    a = np.deg2rad(ang)
    fr = [f0] if ns == 1 else list(np.linspace(f0, f1, ns))
    if ends is not None:
        e = np.asarray(ends)
        if e.ndim != 2:
            raise WiltfitError(f"ends must be a 2-D array (k, 2); got ndim {e.ndim}")
        if e.shape != (2 * ns, 2):
            raise WiltfitError(f"ends must have shape ({2 * ns}, 2) for secondaries_per_side={ns}; got {e.shape}")
        e = e.astype(float)
    for i, f in enumerate(fr[:ns]):
        # snap to a midvein joint so the secondary starts exactly where it attaches
        j = max(0, min(nm, int(round(f * nm))))
        start = mid[j]
        # secondaries leave at their angle to the midvein where they join it
        axis = chord if specs[0].path is None else _tangent(mid, j)
        normal = np.array([-axis[1], axis[0]])
        for side, sgn in (("L", 1.0), ("R", -1.0)):
            if ends is not None:
                p = e[2 * i + (0 if side == "L" else 1)]
                specs.append(VeinSpec(f"secondary_{side}{i + 1}", tuple(start), tuple(start + rch * (p - start)), nseg, "midvein"))
                continue
            d = np.cos(a) * axis + sgn * np.sin(a) * normal
            dist = _ray_exit(poly, start, d, far)
            if dist <= 0:
                raise WiltfitError(
                    f"secondary {side}{i + 1} cannot grow from {start.round(3).tolist()} at "
                    f"angle_deg={ang}: it leaves the outline at once"
                )
            specs.append(VeinSpec(f"secondary_{side}{i + 1}", tuple(start), tuple(start + rch * dist * d), nseg, "midvein"))
    return skeleton_from_veins(specs, outline)


def actinodromous(
    outline: Outline,
    *,
    primaries: int = 5,
    segments: int = 10,
    spread_deg: float = 75.0,
    reach: float = 0.85,
    ends: Float[np.ndarray, "k 2"] | None = None,
) -> Skeleton:
    """Actinodromous (palmate) venation: several primaries radiating from the base.

    Parameters
    ----------
    outline : Outline
        The blade. The first primary is the midvein (base → tip, ``segments`` segments; along
        the outline's midvein where the straight line would leave the blade).
    primaries : int
        Number of primary veins including the midvein, odd split evenly to the two sides
        (>= 1).
    segments : int
        Segments of each primary (>= 1).
    spread_deg : float
        Angle from the midvein of the outermost primaries, degrees, in (0, 180).
    reach : float
        Fraction of the way to the margin each lateral primary runs, in (0, 1).
    ends : (k, 2) float, optional
        Explicit end points for the ``primaries - 1`` lateral primaries (e.g. lobe tips), cm;
        overrides ``spread_deg``. Each end is pulled in by ``reach`` toward the base.

    Returns
    -------
    Skeleton
        Vein 0 is ``"midvein"``, then ``"primary_L1"``, ``"primary_R1"``, ... from the midvein
        outward.
    """
    if not isinstance(outline, Outline):
        raise WiltfitError(f"outline must be an Outline; got {type(outline).__name__}")
    npr = check_int(primaries, "primaries", 1)
    seg = check_int(segments, "segments", 1)
    spread = check_number(spread_deg, "spread_deg", 0.0, 180.0, lo_open=True)
    if spread == 180.0:
        raise WiltfitError(f"spread_deg must be < 180; got {spread}")
    rch = check_number(reach, "reach", 0.0, 1.0, lo_open=True)
    if rch == 1.0:
        raise WiltfitError(f"reach must be < 1; got {rch}")
    base, tip = outline.base, outline.tip
    specs = [midvein_spec(outline, seg)]
    poly = outline.shapely()
    far = 4.0 * (np.ptp(outline.polygon(), axis=0).max() + 1.0)
    axis = (tip - base) / np.linalg.norm(tip - base)
    normal = np.array([-axis[1], axis[0]])
    lateral = npr - 1
    if ends is not None:
        e = np.asarray(ends)
        if e.ndim != 2:
            raise WiltfitError(f"ends must be a 2-D array (k, 2); got ndim {e.ndim}")
        if e.shape != (lateral, 2):
            raise WiltfitError(f"ends must have shape ({lateral}, 2) for primaries={npr}; got {e.shape}")
        for i, p in enumerate(e.astype(float)):
            side = "L" if (p - base) @ normal >= 0 else "R"
            specs.append(VeinSpec(f"primary_{side}{i + 1}", tuple(base), tuple(base + rch * (p - base)), seg, "midvein"))
        return skeleton_from_veins(specs, outline)
    per_side = (lateral + 1) // 2
    for i in range(per_side):
        a = np.deg2rad(spread) * (i + 1) / per_side
        for side, sgn in (("L", 1.0), ("R", -1.0)):
            if len(specs) > lateral:
                break
            d = np.cos(a) * axis + sgn * np.sin(a) * normal
            dist = _ray_exit(poly, base, d, far)
            if dist <= 0:
                raise WiltfitError(
                    f"primary {side}{i + 1} at {np.rad2deg(a):.0f} degrees leaves the outline at "
                    "the base; reduce spread_deg"
                )
            specs.append(VeinSpec(f"primary_{side}{i + 1}", tuple(base), tuple(base + rch * dist * d), seg, "midvein"))
    return skeleton_from_veins(specs, outline)
