"""Where the fit starts: the pose, base pixel and wilting profile guessed from the silhouettes.

Nothing here needs the truth, nor a base pixel (a given one is a hint: the candidates near it
are kept too). Two sources of starts, both plain NumPy/OpenCV:

- **a top view** is registered rigidly: the template's outline, turned in 5° steps and in both
  mirror images, placed on the silhouette's centroid and scored by its IoU at a coarse
  resolution. The best turns give the azimuth and the base pixel.
- **a side view**'s base is one end of the silhouette's centreline (the longest path through
  its skeleton) or one of its far left/right ends. From each such base the leaf is tried at
  several azimuths (both mirror images, for a template that is not its own mirror image),
  inclinations and wilting profiles: uniform bends of the midvein of 0-90° in all, and bends
  that grow toward the tip.

Every candidate is scored by the first stage's cost in one vectorised call, and the best few
(kept apart in base, mirror image and azimuth) go on to the solver.
"""

from __future__ import annotations

import math

import numpy as np

from ._template import Layout

__all__ = ["profiles", "BENDS_UNIFORM", "BENDS_RISING", "centreline", "side_base_candidates", "register_top", "candidates", "pick_diverse"]

#: Total bends of the midvein (deg, summed over its joints) tried from every starting pose.
BENDS_UNIFORM = (0.5, 15.0, 35.0, 60.0, 90.0)
BENDS_RISING = (40.0, 80.0)
#: Slope of the logit of t along the midvein's arc for a bend that grows toward the tip.
RISE = 3.0


def centreline(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The longest path through the silhouette's skeleton: ``(end_a, end_b, path (k, 2))`` in
    px ``(u, v)``. For a leaf seen from the side, one end is its base and the other its tip."""
    from scipy import ndimage
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra
    from skimage.morphology import skeletonize

    m = np.asarray(mask, dtype=bool)
    lab, n = ndimage.label(m)
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        m = lab == int(np.argmax(sizes))
    sk = skeletonize(m)
    v, u = np.nonzero(sk)
    if u.size < 2:
        v, u = np.nonzero(m)
        c = np.array([u.mean(), v.mean()])
        return c, c, c[None]
    index = -np.ones(m.shape, dtype=np.int64)
    index[v, u] = np.arange(u.size)
    rows, cols, w = [], [], []
    H, W = m.shape
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        vv, uu = v + dv, u + du
        ok = (vv >= 0) & (vv < H) & (uu >= 0) & (uu < W)
        j = np.full(u.size, -1)
        j[ok] = index[vv[ok], uu[ok]]
        ok = j >= 0
        rows.append(np.flatnonzero(ok))
        cols.append(j[ok])
        w.append(np.full(ok.sum(), math.hypot(dv, du)))
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    G = coo_matrix((w, (rows, cols)), shape=(u.size, u.size)).tocsr()
    d0 = dijkstra(G, directed=False, indices=0)
    d0[~np.isfinite(d0)] = -1
    a = int(np.argmax(d0))
    da, pred = dijkstra(G, directed=False, indices=a, return_predecessors=True)
    da[~np.isfinite(da)] = -1
    b = int(np.argmax(da))
    path = [b]
    while path[-1] != a and pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    pts = np.column_stack([u, v]).astype(float)
    p = pts[path[::-1]]
    return p[0], p[-1], p


#: Fractions of the centreline's length, from either end, where a side view's base is tried:
#: a cordate leaf's basal lobes reach past its base, which then lies inside the silhouette.
BASE_FRACTIONS = (0.0, 0.1)


def side_base_candidates(mask: np.ndarray) -> list[np.ndarray]:
    """Candidate pixels of the leaf base in a side view: points of the centreline at
    ``BASE_FRACTIONS`` of its length from either end, and the middle of the silhouette's
    leftmost and rightmost columns (when not near those)."""
    a, b, path = centreline(mask)
    rows, cols = np.nonzero(mask)
    width = cols.max() - cols.min() + 1
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    for f in BASE_FRACTIONS:
        for s in (f * cum[-1], (1 - f) * cum[-1]):
            out.append(path[int(np.argmin(np.abs(cum - s)))])
    for u0 in (cols.min(), cols.max()):
        near = np.abs(cols - u0) <= max(2, 0.03 * width)
        p = np.array([float(u0), float(np.mean(rows[near]))])
        if min(np.linalg.norm(p - q) for q in out) > 0.1 * width:
            out.append(p)
    return out


def register_top(mask: np.ndarray, template, px_per_cm: float, *, step_deg: float = 5.0, keep: int = 3):
    """Rigid registration of the template's flat outline to a top-view silhouette.

    Returns up to ``keep`` ``(azimuth_rad, mirrored, base_px (2,), iou)``, best first, each a
    distinct turn: the outline turned by the azimuth (and mirrored in Y when ``mirrored``: the
    leaf seen from below) and placed with its area centroid on the silhouette's.
    """
    import cv2

    m = np.asarray(mask, dtype=bool)
    rows, cols = np.nonzero(m)
    span = max(np.ptp(rows), np.ptp(cols)) + 1
    f = min(1.0, 160.0 / span)
    small = cv2.resize(m.astype(np.float32), None, fx=f, fy=f, interpolation=cv2.INTER_AREA) >= 0.5
    if small.sum() < 4:
        small = cv2.resize(m.astype(np.uint8), None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST) > 0
    sr, sc = np.nonzero(small)
    c_small = np.array([sc.mean(), sr.mean()])
    ring = np.asarray(template.outline.polygon(), dtype=float)
    x, y = ring.T
    a2 = x * np.roll(y, -1) - np.roll(x, -1) * y
    A = 0.5 * a2.sum()
    cx = ((x + np.roll(x, -1)) * a2).sum() / (6 * A)
    cy = ((y + np.roll(y, -1)) * a2).sum() / (6 * A)
    s = float(px_per_cm) * f
    area_s = small.sum()
    results = []
    for mirrored in (False, True):
        yy = -y if mirrored else y
        ccy = -cy if mirrored else cy
        for deg in np.arange(0.0, 360.0, step_deg):
            th = math.radians(deg)
            c, sn = math.cos(th), math.sin(th)
            X = c * (x - cx) - sn * (yy - ccy)
            Y = sn * (x - cx) + c * (yy - ccy)
            poly = np.column_stack([c_small[0] + s * X, c_small[1] - s * Y])
            img = np.zeros(small.shape, dtype=np.uint8)
            cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
            inter = np.count_nonzero(img.astype(bool) & small)
            union = area_s + np.count_nonzero(img) - inter
            # the base (leaf origin) in full-resolution pixels
            bx = c * (0 - cx) - sn * (0 - ccy)
            by = sn * (0 - cx) + c * (0 - ccy)
            base = (c_small + np.array([s * bx, -s * by])) / f
            results.append((th, mirrored, base, inter / max(union, 1)))
    results.sort(key=lambda r: -r[3])
    out = []
    for r in results:
        if all(r[1] != o[1] or abs(_wrap(r[0] - o[0])) > math.radians(20) for o in out):
            out.append(r)
        if len(out) == keep:
            break
    return out


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _logit(t):
    t = np.clip(t, 1e-9, 1 - 1e-9)
    return np.log(t / (1 - t))


def profiles(lay: Layout, model) -> list[np.ndarray]:
    """Profile coefficients of the starting wilts: uniform and tip-ward growing bends of the
    midvein of the totals in ``BENDS_*`` (side veins bend as the midvein's start does)."""
    mid = lay.veins[0]
    n_mid = max(len(mid) - 1, 1)
    s = lay.arc[mid[1:]]
    out = []
    for total in BENDS_UNIFORM:
        # a horizontal bone turns by about t radians: spread the total over the joints
        t = min(math.radians(total) / n_mid, 0.9)
        z0 = float(_logit(t))
        out.append(lay.profile((z0, 0.0, 0.0), (min(z0, float(_logit(0.05))), 0.0, 0.0)))
    for total in BENDS_RISING:
        target = min(math.radians(total) / n_mid, 0.9)
        lo, hi = -20.0, 5.0
        for _ in range(40):  # mean t along the midvein = target
            c = 0.5 * (lo + hi)
            if np.mean(1 / (1 + np.exp(-(c + RISE * (s - 0.5))))) > target:
                hi = c
            else:
                lo = c
        z0 = 0.5 * (lo + hi)
        out.append(lay.profile((z0, RISE, 0.0), (min(z0, float(_logit(0.05))), 0.0, 0.0)))
    return out


def candidates(views, lay: Layout, model, *, anchors, starts=None):
    """Starting parameter vectors ``(N, p)`` and a key per candidate (for :func:`pick_diverse`).

    ``anchors`` are the cameras' anchor pixels: a candidate base ``b`` in view ``k`` becomes
    the offset ``b - anchors[k]``.
    """
    from ..camera import OrthographicCamera

    profiles_ = profiles(lay, model)
    nv = len(views)
    ortho = all(isinstance(v.camera, OrthographicCamera) for v in views)
    tops = [k for k, v in enumerate(views) if ortho and v.view == "top"]
    sides = [k for k, v in enumerate(views) if ortho and v.view == "side"]
    signs = (1.0,) if lay.symmetric else (1.0, -1.0)
    L = float(model.length_cm)
    Y, keys = [], []

    def offsets_for(bases: dict) -> np.ndarray:
        off = np.zeros((nv, 2))
        for k, b in bases.items():
            off[k] = np.asarray(b, dtype=float) - np.asarray(anchors[k], dtype=float)
        return off

    def add(az, inc, roll, bases, key):
        off = offsets_for(bases)
        for j, coef in enumerate(profiles_):
            Y.append(lay.pack(az, inc, roll, 0.0, off, coef, np.zeros(lay.n_joints)))
            keys.append(key + (j,))

    if starts is not None:
        for i, (az_d, inc_d) in enumerate(starts):
            add(math.radians(az_d), math.radians(inc_d), 0.0, {}, ("given", i, 0, 0))
        return np.array(Y), keys

    regs = []
    if tops:
        k = tops[0]
        v = views[k]
        regs = register_top(v.mask, model, float(v.camera.px_per_cm))
        if v.base_known:  # a given base: the turns that put the base near it come first
            b0 = np.asarray(v.camera.anchor, dtype=float)
            regs = sorted(regs, key=lambda r: np.linalg.norm(r[2] - b0))
    if sides:
        k = sides[0]
        v = views[k]
        s_px = float(v.camera.px_per_cm)
        if v.base_known:
            bases = [np.asarray(v.camera.anchor, dtype=float)]
        else:
            bases = side_base_candidates(v.mask)
        rows, cols = np.nonzero(v.mask)
        for ib, b in enumerate(bases):
            right = (cols.mean() - b[0]) >= 0
            if regs:
                pose_list = [(r[0], math.pi if r[1] else 0.0, {tops[0]: r[2]}, (ir, int(r[1]))) for ir, r in enumerate(regs)]
            else:
                reach = (cols.max() - cols.min()) / max(s_px * L, 1e-9)
                az_list = sorted({round(a, 3) for a in (math.acos(min(max(reach, 0.15), 0.97)), *np.radians([15, 40, 60, 75]))})
                pose_list = []
                for ia, a in enumerate(az_list):
                    for sg in signs:
                        az = sg * a if right else math.pi - sg * a
                        pose_list.append((az, 0.0, {}, (ia, int(sg < 0))))
            for az, roll, extra, pk in pose_list:
                for ii, inc in enumerate(np.radians([-10.0, 15.0, 40.0])):
                    add(az, inc, roll, {k: b, **extra}, ("side", ib) + pk + (ii,))
    elif regs:
        for ir, (az, mirrored, base, _) in enumerate(regs):
            for ii, inc in enumerate(np.radians([0.0, 20.0])):
                add(az, inc, math.pi if mirrored else 0.0, {tops[0]: base}, ("top", ir, int(mirrored), ii))
    else:  # pinhole views: a spread of azimuths about the anchor
        for ia, a in enumerate(np.radians([-60, -30, 0, 30, 60, 120, 150, 180, 210, 240])):
            for ii, inc in enumerate(np.radians([0.0, 30.0])):
                add(a, inc, 0.0, {}, ("any", ia, 0, ii))
    return np.array(Y), keys


def pick_diverse(losses: np.ndarray, keys: list, k: int) -> list[int]:
    """Indices of the ``k`` lowest finite losses whose keys (without the profile) differ; then
    the next lowest of any key when too few differ."""
    order = [int(i) for i in np.argsort(np.where(np.isfinite(losses), losses, np.inf))]
    picked, seen = [], set()
    for i in order:
        key = keys[i][:-2]  # base, turn, mirror image
        if key not in seen and np.isfinite(losses[i]):
            picked.append(i)
            seen.add(key)
        if len(picked) == k:
            return picked
    for i in order:
        if i not in picked:
            picked.append(i)
        if len(picked) == k:
            break
    return picked
