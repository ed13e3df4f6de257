"""Wilting animations (paper §7): frames of a plant or a leaf, a morph-target GLB, a preview.

:func:`wilt` runs a schedule (``t`` per frame and joint, :mod:`wiltfit.schedule`) through a
:class:`wiltfit.plant.Plant`: all frames at once through one ``vmap``-ed, jitted deformation
with the hard constraints, then, frame by frame, self-intersection avoidance per leaf
(:mod:`wiltfit.collision`). Its :class:`Wilt` result holds every frame's vertices.

Outputs:

* :func:`write_glb` — ONE glTF binary whose mesh carries the frames as POSITION morph targets
  and an animation channel on ``weights`` that plays them in order (any standard glTF viewer
  plays it); UVs kept, materials double-sided. glTF is +Y up in metres, so a root node turns our
  +Z-up centimetres into that (the vertex data stay cm, +Z up); the same GLB writer as
  :func:`wiltfit.export.save_mesh`'s (``wiltfit._gltf``);
* :func:`write_frames` — one PLY per frame;
* :func:`write_preview` — an animated GIF rendered with PIL (orthographic, flat shaded).

Everything is written atomically (temporary file, then renamed into place).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float

from . import _atomic
from ._errors import WiltfitError
from .plant import Plant

__all__ = ["Wilt", "wilt", "write_glb", "write_frames", "write_preview"]


@dataclass(frozen=True, eq=False)
class Wilt:
    """Frames of a wilting plant.

    Attributes
    ----------
    plant : Plant
        What was wilted.
    t : (frames, joints) float
        Per-joint ``t`` actually used at each frame (after constraints and collision cuts).
    vertices : (frames, V, 3) float
        Leaf vertices of every frame, world cm (+Z up); the stem is static.
    cuts : (frames, leaves) bool
        Where a leaf's move had to be cut back to avoid self-intersection.
    """

    plant: Plant
    t: Float[np.ndarray, "frames joints"]
    vertices: Float[np.ndarray, "frames V 3"]
    cuts: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.vertices.shape[0])

    def mesh(self, frame: int):
        """Frame ``frame`` as one ``trimesh.Trimesh`` (leaves, then the stem), with UVs."""
        return self.plant.mesh(self.vertices[frame])


# Leaf poses per call of the compiled deformation (Plant.leaf_poses). Every call has this shape, so
# the deformation compiles once: the schedule's frames and the poses the collision search asks for
# all go through it in chunks.
_SLOTS = 12
# Poses of one leaf's collision search guessed ahead and deformed together.
_GUESS = 5
# Consecutive requested frames checked for self-intersection with one broad phase, when nothing
# pierced lately.
_WINDOW = 4
# Resolution of the collision cut: a move is cut back to a multiple of 2**-_CUT_STEPS of itself.
_CUT_STEPS = 6


def wilt(
    plant: Plant,
    t_frames: Float[np.ndarray, "frames joints"],
    *,
    max_droop_cm: float | None = None,
    min_angle_deg: float | None = None,
    avoid_collisions: bool = True,
    progress: bool = False,
) -> Wilt:
    """Deform a plant through a schedule, with constraints and self-intersection avoidance.

    Parameters
    ----------
    plant : Plant
        The plant (a single leaf is a one-leaf plant).
    t_frames : (frames, joints) float
        Requested per-joint ``t`` of every frame, leaves concatenated (e.g.
        :func:`wiltfit.schedule.plant_schedule`).
    max_droop_cm, min_angle_deg : float, optional
        Hard constraints, see :func:`wiltfit.constraints.constrained_pose`.
    avoid_collisions : bool
        Check every leaf of every frame for self-intersection and cut offending moves back to
        the largest safe part, starting from the previous frame's (safe) ``t``
        (:func:`wiltfit.collision.avoid_self_intersection`, one frame after the other).
    progress : bool
        Show a tqdm progress bar over the frames.

    Returns
    -------
    Wilt
    """
    if not isinstance(plant, Plant):
        raise WiltfitError(f"plant must be a Plant; got {type(plant).__name__}")
    T = np.asarray(t_frames, dtype=float)
    if T.ndim != 2:
        raise WiltfitError(f"t_frames must have shape (frames, joints); got ndim {T.ndim}")
    if T.shape[1] != plant.n_joints or T.shape[0] < 1:
        raise WiltfitError(f"t_frames must have shape (frames, {plant.n_joints}); got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise WiltfitError("t_frames contains NaN or infinite values")
    deform = _Poses(plant, plant.leaf_poses(max_droop_cm=max_droop_cm, min_angle_deg=min_angle_deg))
    t_used, V = deform.frames(T)
    cuts = np.zeros((T.shape[0], len(plant.leaves)), dtype=bool)
    if avoid_collisions:
        t_used, V, cuts = _avoid_self_intersection(plant, T, t_used, V, deform, progress=progress)
    return Wilt(plant=plant, t=t_used, vertices=V, cuts=cuts)


class _Poses:
    """Leaf poses in chunks of one compiled shape (:meth:`wiltfit.plant.Plant.leaf_poses`)."""

    def __init__(self, plant, poses, slots: int = _SLOTS):
        self.plant, self.poses, self.slots = plant, poses, slots

    def run(self, leaf: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses of ``leaf (m,)`` for padded ``t (m, n)``: ``t_used (m, n)``, ``V (m, Vmax, 3)``."""
        m, r = leaf.shape[0], self.slots
        pad = (-m) % r
        leaf = np.concatenate([leaf, np.repeat(leaf[-1:], pad)])
        t = np.concatenate([t, np.repeat(t[-1:], pad, axis=0)])
        out = [self.poses(leaf[a: a + r], t[a: a + r]) for a in range(0, leaf.shape[0], r)]
        tu = np.concatenate([np.asarray(o[0]) for o in out])[:m]
        V = np.concatenate([np.asarray(o[1]) for o in out])[:m]
        return tu, V

    def leaf_t(self, leaf: int, t: np.ndarray) -> np.ndarray:
        out = np.zeros(self.poses.n_joints)
        out[: t.shape[0]] = t
        return out

    def frames(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every leaf in every frame of ``T (frames, joints)``: ``t_used``, ``V (frames, V, 3)``."""
        leaves, n = self.plant.leaves, self.poses.n_joints
        jsl, vsl = self.plant.joint_slices, self.plant.vertex_slices
        F, L = T.shape[0], len(leaves)
        leaf = np.tile(np.arange(L), F)
        t = np.zeros((F * L, n))
        for i, x in enumerate(leaves):
            t[i::L, : x.n_joints] = T[:, jsl[i]]
        tu, V = self.run(leaf, t)
        t_out = np.empty(T.shape)
        V_out = np.empty((F, sum(x.n_vertices for x in leaves), 3))
        for i, x in enumerate(leaves):
            t_out[:, jsl[i]] = tu[i::L, : x.n_joints]
            V_out[:, vsl[i]] = V[i::L, : x.n_vertices]
        return t_out, V_out


def _avoid_self_intersection(plant, T, t_used, V, deform, *, progress):
    """Frame after frame, cut every leaf's piercing move back (see :func:`wilt`).

    The answer is :func:`wiltfit.collision.avoid_self_intersection`'s for every leaf of every
    frame (a search from the leaf's last safe pose whenever the requested pose pierces), found
    with less work (:class:`_Leaf` for one leaf's share):

    * a pose is first tested on the pairs that pierced lately — one of them piercing again
      proves it unsafe;
    * the culprit joints of a requested pose that pierces are found from those pairs and a test
      of only the triangles carried by joints not blamed yet;
    * where nothing pierced lately, the requested frames are checked a window at a time;
    * the poses a leaf's search will probably ask for — guessed from the answers of its previous
      search — are deformed for all leaves in one call;
    * a full test skips the triangles that did not move since the leaf's last safe pose.
    """
    from tqdm.auto import tqdm

    from .collision import CutBack

    leaves = plant.leaves
    jsl, vsl = plant.joint_slices, plant.vertex_slices
    n_frames = T.shape[0]
    state = [_Leaf(x, V[:, s], t_used[:, j]) for x, s, j in zip(leaves, vsl, jsl)]
    t_out, V_out = t_used.copy(), V.copy()
    cuts = np.zeros((n_frames, len(leaves)), dtype=bool)
    for k in tqdm(range(n_frames), desc="self-intersection", unit="frame", disable=not progress):
        searches = {}
        for i, st in enumerate(state):
            culprits = st.requested(k, T[k, jsl[i]])
            if culprits is None:  # the requested pose is safe
                st.safe(t_used[k, jsl[i]], V[k, vsl[i]])
            else:
                searches[i] = CutBack(st.t, T[k, jsl[i]], culprits, _CUT_STEPS)
        while any(not s.done for s in searches.values()):
            plan = [(i, req) for i, s in searches.items() if not s.done
                    for req in state[i].guess(s)]
            unknown = [i for i in searches if state[i].V is None]  # t = 0, not yet posed
            leaf = np.array([i for i, _ in plan] + unknown)
            t = np.stack([deform.leaf_t(i, req[1]) for i, req in plan]
                         + [np.zeros(deform.poses.n_joints) for _ in unknown])
            tu, Vr = deform.run(leaf, t)
            for r, i in enumerate(unknown, start=len(plan)):
                state[i].V = Vr[r, : leaves[i].n_vertices]
                state[i].proven = bool(state[i].check.rest_is_clean)
            for r, (i, (key, t_req)) in enumerate(plan):
                s = searches[i]
                if s.done or s.request()[0] != key:
                    continue  # guessed wrong: asked again in the next round
                n_i, v_i = leaves[i].n_joints, leaves[i].n_vertices
                s.tell(state[i].test(t_req, tu[r, :n_i], Vr[r, :v_i], key))
        for i, s in searches.items():
            t_new, v_new = state[i].finish(s)
            t_out[k, jsl[i]] = t_new
            V_out[k, vsl[i]] = v_new
            cuts[k, i] = True
    return t_out, V_out, cuts


class _Leaf:
    """One leaf's share of :func:`_avoid_self_intersection`.

    Keeps the leaf's last safe pose (``t``, ``V``), the pairs that pierced lately (most recent
    first), the piercing pairs of requested frames already checked in a window, and the answers
    of its last search (to guess the next one's).
    """

    _MAX_SUSPECTS = 1000

    def __init__(self, leaf, V_frames, t_frames):
        from .collision import MeshCheck

        self.leaf = leaf
        self.check = MeshCheck(leaf.faces, n_vertices=leaf.n_vertices, joints=leaf.joints,
                               weights=leaf.weights, parent=leaf.parent, rest=leaf.vertices)
        self._tri_joint = leaf.vertex_joint[leaf.faces]  # (F, 3): what culprit_joints reads
        self.V_frames, self.t_frames = V_frames, t_frames  # the requested frames, posed
        self.windows = {}  # frame -> its piercing pairs, from a window check
        self.partial = {}  # frame -> its piercing pairs with a triangle outside partial_blame
        self.partial_blame = np.zeros(leaf.n_joints, dtype=bool)
        self.t = np.zeros(leaf.n_joints)
        self.V = None  # mesh of self.t; None: not yet posed (t = 0)
        self.proven = False  # whether self.V was checked free of self-intersection
        self.suspects = np.zeros((0, 2), dtype=np.int64)
        self.answers, self.last_answers, self.tried = [], [], {}

    # -- the requested frame

    def requested(self, k: int, t_target: np.ndarray) -> np.ndarray | None:
        """The culprit joints of requested frame ``k``, or ``None`` when it does not pierce.

        Exactly :func:`wiltfit.collision.culprit_joints` of all its piercing pairs: only pairs
        with a triangle carried by a joint outside the blame so far can add a culprit.
        """
        from .collision import _ancestors

        V, t = self.V_frames[k], self.t_frames[k]
        check, parent = self.check, self.leaf.parent
        stop = min(k + _WINDOW, self.V_frames.shape[0])
        if k in self.windows:
            hits = self.windows.pop(k)
        else:
            known = self.suspects[check.pierce(V, self.suspects)] if self.suspects.shape[0] else None
            if known is not None and known.shape[0]:
                # only pairs with a triangle of a joint not yet blamed can add a culprit: those
                # pairs of this frame and the next ones at once, while the blame holds
                blamed = _ancestors(parent, self._tri_joint[known].ravel())
                if k not in self.partial or (self.partial_blame & ~blamed).any():
                    free = ~blamed[self._tri_joint].all(axis=1)
                    found = check.pairs_many(self.V_frames[k:stop], self.t_frames[k:stop],
                                             changed=free)
                    self.partial = dict(zip(range(k, stop), found))
                    self.partial_blame = blamed
                hits = np.concatenate([known, self.partial.pop(k)])
            else:  # nothing known: check this frame and the next ones at once
                found = check.pairs_many(self.V_frames[k:stop], self.t_frames[k:stop])
                self.windows.update(zip(range(k + 1, stop), found[1:]))
                hits = found[0]
        if hits.shape[0] == 0:
            return None
        self.suspect(hits)
        return _ancestors(parent, self._tri_joint[hits].ravel()) & (t_target != self.t)

    def safe(self, t, V):
        self.t, self.V, self.proven = t, V, True

    # -- the search

    def suspect(self, pairs):
        """Remember piercing pairs, most recent first."""
        if pairs.shape[0]:
            both = np.concatenate([pairs, self.suspects])
            _, first = np.unique(both, axis=0, return_index=True)
            self.suspects = both[np.sort(first)][: self._MAX_SUSPECTS]

    def pierced(self, V, quick: bool = False) -> bool:
        """Whether pose ``V`` pierces through a remembered pair (the recent ones tried first;
        only a few when ``quick``)."""
        lo = 0
        for hi in (64,) if quick else (64, self.suspects.shape[0]):
            if hi > lo and self.check.pierce(V, self.suspects[lo:hi]).any():
                return True
            lo = max(lo, hi)
        return False

    def guess(self, search) -> list:
        """The poses ``search`` will probably ask for, up to one call's worth."""
        copy, reqs = search.copy(), []
        n = len(self.answers)
        while len(reqs) < _GUESS and (req := copy.request()) is not None:
            reqs.append(req)
            m = n + len(reqs) - 1
            copy.tell(self.last_answers[m] if m < len(self.last_answers) else req[0][1] == 0.0)
        return reqs

    def test(self, t_request, t_used, V, key) -> bool:
        """Whether pose ``V`` (of request ``t_request``) is free of self-intersection."""
        self.tried[key] = (t_used, V)
        check = self.check
        safe = True
        if self.pierced(V, quick=key[1] == 0.0):  # the move's start is usually safe
            safe = False
        else:
            changed = None
            if self.proven:
                changed = check.changed(t_request, self.t)
                same = check.faces[~changed]
                if not np.array_equal(V[same], self.V[same]):
                    changed = None  # not bit for bit the last safe pose after all: test it all
            if changed is None or changed.any():
                h = check.pairs(V, t=t_used, changed=changed)
                if h.shape[0]:
                    self.suspect(h)
                    safe = False
        self.answers.append(safe)
        return safe

    def finish(self, search) -> tuple[np.ndarray, np.ndarray]:
        """The pose the search ended on (now the last safe one)."""
        if search.result is not None:  # tested safe
            self.t, self.V = self.tried[search.result]
            self.proven = True
        self.last_answers, self.answers, self.tried = self.answers, [], {}
        return self.t, self.V


# ----------------------------------------------------------------------------- file output


def _keyframes(n_frames: int, max_targets: int | None) -> np.ndarray:
    if max_targets is None or n_frames <= max_targets:
        return np.arange(n_frames)
    return np.unique(np.round(np.linspace(0, n_frames - 1, max_targets)).astype(np.int64))


def write_glb(
    path: str | os.PathLike,
    result: Wilt,
    *,
    fps: float = 30.0,
    max_targets: int | None = 60,
) -> Path:
    """Write the wilting as one GLB that plays as a morph-target animation.

    The leaves form one mesh whose base positions are frame 0; every key frame is a POSITION
    morph target (its displacement from frame 0); one animation, ``"wilt"``, drives the mesh's
    morph ``weights`` so that key frame ``k`` shows fully at time ``frame_k / fps`` (linear in
    between). The stem, if any, is a second, static mesh. UVs are kept (glTF's v axis points down,
    so ``v`` is stored as ``1 - v``, as trimesh does). The vertex data are cm, +Z up, under a root
    node that converts them to glTF's metres, +Y up; materials are double-sided.

    Parameters
    ----------
    path : path-like
        Output ``.glb``.
    result : Wilt
        Frames from :func:`wilt`.
    fps : float
        Playback rate, frames per second.
    max_targets : int, optional
        Keep at most this many evenly spaced key frames as morph targets (viewers interpolate
        between them); ``None`` keeps every frame.

    Returns
    -------
    Path
        The written file.
    """
    from ._gltf import MorphAnimation, Part, write_glb as _write

    if not isinstance(result, Wilt):
        raise WiltfitError(f"result must be a Wilt; got {type(result).__name__}")
    if not (np.isfinite(fps) and fps > 0):
        raise WiltfitError(f"fps must be > 0; got {fps}")
    if max_targets is not None and max_targets < 2:
        raise WiltfitError(f"max_targets must be >= 2 or None; got {max_targets}")
    plant = result.plant
    keys = _keyframes(result.n_frames, max_targets)
    parts = [Part(
        name="leaves", vertices=result.vertices[0], faces=plant.leaf_faces, uv=plant.leaf_uv,
        targets=result.vertices[keys], target_names=[f"frame_{int(k):04d}" for k in keys],
    )]
    stem = plant.stem()
    if stem is not None:
        parts.append(Part(name="stem", vertices=np.asarray(stem.vertices), faces=np.asarray(stem.faces),
                          color=(0.35, 0.45, 0.20, 1.0), roughness=0.9))
    return _write(
        path, parts, root_name="plant",
        animation=MorphAnimation(name="wilt", part=0, times=keys / float(fps)),
        extras={"frames": int(result.n_frames), "fps": float(fps)},
    )


def write_frames(directory: str | os.PathLike, result: Wilt, *, every: int = 1) -> list[Path]:
    """Write frames as binary PLY files ``frame_0000.ply``… (leaves and stem, cm, +Z up)."""
    if not isinstance(every, (int, np.integer)) or every < 1:
        raise WiltfitError(f"every must be an integer >= 1; got {every!r}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for k in range(0, result.n_frames, every):
        p = directory / f"frame_{k:04d}.ply"
        _atomic.write_bytes(p, result.mesh(k).export(file_type="ply"))
        out.append(p)
    return out


def _render(V: np.ndarray, F: np.ndarray, view: np.ndarray, box, size: int):
    """Flat-shaded orthographic render of one frame as a PIL image.

    A z-buffer rasteriser, vectorised over triangles: every pixel whose centre lies within half
    a pixel of a triangle (so that slivers leave no holes) takes the colour of the nearest one.
    """
    from PIL import Image

    W = H = size
    X = V @ view.T  # columns: right, up, toward the viewer
    lo, hi = box
    s = 0.9 * size / max(float(np.max(hi - lo)), 1e-9)
    c = 0.5 * (lo + hi)
    px = np.stack([(X[:, 0] - c[0]) * s + W / 2, H / 2 - (X[:, 1] - c[1]) * s], axis=1)
    tri = X[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    shade = 0.35 + 0.65 * np.abs(n @ np.array([0.3, 0.5, 0.81]))
    colour = (shade[:, None] * np.array([70, 150, 50])).astype(np.uint8)
    p0, p1, p2 = px[F[:, 0]], px[F[:, 1]], px[F[:, 2]]
    area = (p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (p2[:, 0] - p0[:, 0])
    keep = np.abs(area) > 1e-9
    sign = np.where(area < 0, -1.0, 1.0)
    # per triangle: its edges as e = A x + B y + C, the signed distance in pixels (positive
    # inside), and its depth as a plane z = D x + E y + G
    coef = np.empty((F.shape[0], 4, 3))
    for k, (a, b) in enumerate(((p1, p2), (p2, p0), (p0, p1))):
        A, B = -sign * (b[:, 1] - a[:, 1]), sign * (b[:, 0] - a[:, 0])
        norm = np.maximum(np.hypot(A, B), 1e-12)
        coef[:, k] = np.stack([A, B, -(A * a[:, 0] + B * a[:, 1])], axis=1) / norm[:, None]
    z0, z1, z2 = tri[:, 0, 2], tri[:, 1, 2], tri[:, 2, 2]
    inv = np.where(keep, 1.0 / np.where(keep, area, 1.0), 0.0)
    D = ((z1 - z0) * (p2[:, 1] - p0[:, 1]) - (z2 - z0) * (p1[:, 1] - p0[:, 1])) * inv
    E = ((z2 - z0) * (p1[:, 0] - p0[:, 0]) - (z1 - z0) * (p2[:, 0] - p0[:, 0])) * inv
    coef[:, 3] = np.stack([D, E, z0 - D * p0[:, 0] - E * p0[:, 1]], axis=1)
    coef = coef.astype(np.float32)
    # the pixels of each triangle's box, grown by half a pixel; centres at +0.5
    pmin = np.clip(np.floor(np.minimum(np.minimum(p0, p1), p2) - 0.5), 0, size - 1).astype(np.int32)
    pmax = np.clip(np.floor(np.maximum(np.maximum(p0, p1), p2) + 0.5), 0, size - 1).astype(np.int32)
    span = np.where(keep[:, None], pmax - pmin + 1, 0)
    count = span[:, 0] * span[:, 1]
    t = np.repeat(np.arange(F.shape[0], dtype=np.int32), count)
    local = np.arange(t.size, dtype=np.int32) - np.repeat((np.cumsum(count) - count).astype(np.int32), count)
    sx = span[t, 0]
    x = pmin[t, 0] + local % sx
    y = pmin[t, 1] + local // sx
    qx, qy = x.astype(np.float32) + 0.5, y.astype(np.float32) + 0.5
    ct = coef[t]  # (samples, 4, 3)
    inside = np.ones(t.size, dtype=bool)
    for k in range(3):
        inside &= ct[:, k, 0] * qx + ct[:, k, 1] * qy + ct[:, k, 2] >= -0.5
    ct, t, qx, qy = ct[inside], t[inside], qx[inside], qy[inside]
    z = ct[:, 3, 0] * qx + ct[:, 3, 1] * qy + ct[:, 3, 2]
    pix = (y[inside] * W + x[inside]).astype(np.int64)
    # nearest last within each pixel: one sort on (pixel, depth rank)
    rank = np.empty(z.size, dtype=np.int64)
    rank[np.argsort(z, kind="stable")] = np.arange(z.size)
    order = np.argsort(pix * (z.size + 1) + rank)
    pix, t = pix[order], t[order]
    last = np.append(pix[1:] != pix[:-1], True)
    img = np.empty((H * W, 3), dtype=np.uint8)
    img[:] = (245, 245, 240)
    img[pix[last]] = colour[t[last]]
    return Image.fromarray(img.reshape(H, W, 3))


def write_preview(
    path: str | os.PathLike,
    result: Wilt,
    *,
    n_images: int = 30,
    size: int = 320,
    azimuth_deg: float = -60.0,
    elevation_deg: float = 20.0,
    fps: float = 15.0,
) -> Path:
    """An animated GIF of the wilting (``n_images`` evenly spaced frames), PIL-rendered."""
    if not (isinstance(n_images, (int, np.integer)) and n_images >= 1):
        raise WiltfitError(f"n_images must be an integer >= 1; got {n_images!r}")
    if not (isinstance(size, (int, np.integer)) and size >= 16):
        raise WiltfitError(f"size must be an integer >= 16; got {size!r}")
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    toward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    right = np.cross([0.0, 0.0, 1.0], toward)
    right /= np.linalg.norm(right)
    up = np.cross(toward, right)
    view = np.stack([right, up, toward])
    keys = _keyframes(result.n_frames, n_images)
    mesh0 = result.mesh(0)
    F = np.asarray(mesh0.faces)
    nleaf = result.vertices.shape[1]
    frames_V = [np.concatenate([result.vertices[k], np.asarray(mesh0.vertices)[nleaf:]]) for k in keys]
    allX = np.concatenate(frames_V) @ view.T
    box = (allX.min(axis=0)[:2], allX.max(axis=0)[:2])
    images = [_render(Vk, F, view, box, int(size)) for Vk in frames_V]
    import io

    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:],
                   duration=int(1000 / fps), loop=0)
    path = Path(path)
    _atomic.write_bytes(path, buf.getvalue())
    return path
