"""Wilting animations (paper §7): frames of a plant or a leaf, a morph-target GLB, a preview.

:func:`wilt` runs a schedule (``t`` per frame and joint, :mod:`wiltfit.schedule`) through a
:class:`wiltfit.plant.Plant`: every leaf of every frame through the plant's one compiled leaf
program with the hard constraints (:meth:`wiltfit.plant.Plant.leaf_poses`), then, frame by frame,
self-intersection avoidance per leaf (:mod:`wiltfit.collision`; all leaves are checked together
and the search's poses deformed together). Its :class:`Wilt` result holds every frame's vertices.

Outputs:

* :func:`write_glb` — ONE glTF binary whose mesh carries the frames as POSITION morph targets
  and an animation channel on ``weights`` that plays them in order (any standard glTF viewer
  plays it); UVs kept, materials double-sided. glTF is +Y up in metres, so a root node turns our
  +Z-up centimetres into that (the vertex data stay cm, +Z up); the same GLB writer as
  :func:`wiltfit.export.save_mesh`'s (``wiltfit._gltf``);
* :func:`write_frames` — one PLY per frame;
* :func:`write_preview` — an animated GIF (orthographic, flat shaded, a vectorised z-buffer).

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
    frame (a search from the leaf's last safe pose whenever its requested pose pierces), found
    with less work (:class:`_Avoidance`).
    """
    from tqdm.auto import tqdm

    run = _Avoidance(plant, T, t_used, V, deform)
    for k in tqdm(range(T.shape[0]), desc="self-intersection", unit="frame", disable=not progress):
        run.frame(k)
    return run.t_out, run.V_out, run.cuts


class _Avoidance:
    """The frame-by-frame search of :func:`_avoid_self_intersection`, all leaves together.

    The plant is one :class:`wiltfit.collision.MeshCheck` whose leaves never pair, so that every
    test covers all leaves at once. Per leaf it keeps the last safe pose, the pairs that pierced
    lately (most recent first) and the answers of its last search. With that:

    * a pose is first tested on the pairs that pierced lately — one of them piercing again proves
      it unsafe;
    * the culprit joints of a requested frame that pierces are found from those pairs and a test
      of only the triangles carried by joints not blamed yet (only such pairs can add a culprit),
      done for the next few frames at once while the blame holds; where nothing pierced lately,
      the requested frames are checked a window at a time;
    * the poses a search will probably ask for — guessed from the answers of the leaf's previous
      search — are deformed for all leaves in one call;
    * a test skips the triangles that did not move since the leaf's last safe pose.
    """

    _MAX_SUSPECTS = 300

    def __init__(self, plant, T, t_used, V, deform):
        from .collision import MeshCheck

        leaves = plant.leaves
        self.plant, self.T, self.t_used, self.V, self.deform = plant, T, t_used, V, deform
        self.jsl, self.vsl = plant.joint_slices, plant.vertex_slices
        self.foff = np.cumsum([0] + [x.n_faces for x in leaves])
        joff = [s.start for s in self.jsl]
        self.parent = np.concatenate([np.where(x.parent >= 0, x.parent + o, -1)
                                      for x, o in zip(leaves, joff)])
        self.check = MeshCheck(
            plant.leaf_faces, n_vertices=V.shape[1],
            joints=np.concatenate([x.joints + o for x, o in zip(leaves, joff)]),
            weights=np.concatenate([x.weights for x in leaves]), parent=self.parent,
            rest=plant.rest_vertices(),
            part=np.concatenate([np.full(x.n_faces, i) for i, x in enumerate(leaves)]))
        # the joint each vertex mostly follows (what culprit_joints reads), per triangle
        self.tri_joint = np.concatenate([x.vertex_joint + o for x, o in zip(leaves, joff)])[
            plant.leaf_faces]
        n = len(leaves)
        self.t_out, self.V_out = t_used.copy(), V.copy()
        self.cuts = np.zeros((T.shape[0], n), dtype=bool)
        # per leaf: last safe pose (t, V; None: t = 0 not yet posed) and whether it was tested
        self.safe_t = [np.zeros(x.n_joints) for x in leaves]
        self.safe_V = [None] * n
        self.proven = [False] * n
        self.suspects = [np.zeros((0, 2), dtype=np.int64) for _ in leaves]
        self.answers, self.last_answers = [[] for _ in leaves], [[] for _ in leaves]
        # requested frames checked ahead: frame -> piercing pairs; "partial" ones hold only the
        # pairs with a triangle outside blame[i]
        self.ahead = [{} for _ in leaves]
        self.partial = [False] * n
        self.blame = [np.zeros(plant.n_joints, dtype=bool) for _ in leaves]

    # -- bookkeeping

    def _leaf_faces(self, i):
        return slice(int(self.foff[i]), int(self.foff[i + 1]))

    def _closure(self, pairs) -> np.ndarray:
        """Joints of these pairs' triangles and all their ancestors (plant-wide mask)."""
        from .collision import ancestors

        return ancestors(self.parent, self.tri_joint[pairs].ravel())

    def _remember(self, i, pairs):
        if pairs.shape[0]:
            both = np.concatenate([pairs, self.suspects[i]])
            _, first = np.unique(both[:, 0] * self.foff[-1] + both[:, 1], return_index=True)
            self.suspects[i] = both[np.sort(first)][: self._MAX_SUSPECTS]

    def _pierced(self, poses) -> list[np.ndarray]:
        """For ``poses`` = [(leaf, V_leaf)], the remembered pairs that pierce in each (one test)."""
        A, B, owner = [], [], []
        for n, (i, v) in enumerate(poses):
            s = self.suspects[i]
            if s.shape[0]:
                f = self.check.faces[s] - self.vsl[i].start  # leaf-local vertices
                A.append(v[f[:, 0]])
                B.append(v[f[:, 1]])
                owner.append(np.full(s.shape[0], n))
        out = [np.zeros((0, 2), dtype=np.int64) for _ in poses]
        if not A:
            return out
        hit = self.check.pierce_triangles(np.concatenate(A), np.concatenate(B), self.V[0])
        owner = np.concatenate(owner)
        for n, (i, _) in enumerate(poses):
            sel = hit[owner == n]
            if sel.any():
                out[n] = self.suspects[i][sel]
        return out

    # -- one frame

    def frame(self, k: int) -> None:
        from .collision import CutBack

        T, jsl = self.T, self.jsl
        searches = {}
        for i, culprits in enumerate(self.requested(k)):
            if culprits is None:  # the requested pose is safe
                self.safe_t[i], self.safe_V[i] = self.t_used[k, jsl[i]], self.V[k, self.vsl[i]]
                self.proven[i] = True
            else:
                searches[i] = CutBack(self.safe_t[i], T[k, jsl[i]], culprits[jsl[i]], _CUT_STEPS)
        self.tried = {i: {} for i in searches}  # key -> (t, V) of the poses tried
        while any(not s.done for s in searches.values()):
            self.round(searches)
        for i, s in searches.items():
            if s.result is not None:  # tested safe
                self.safe_t[i], self.safe_V[i] = self.tried[i][s.result]
                self.proven[i] = True
            self.t_out[k, jsl[i]] = self.safe_t[i]
            self.V_out[k, self.vsl[i]] = self.safe_V[i]
            self.cuts[k, i] = True
            self.last_answers[i], self.answers[i] = self.answers[i], []

    def requested(self, k: int) -> list:
        """Per leaf, the culprit joints (plant-wide mask) of requested frame ``k``, or ``None``
        when it does not pierce: exactly :func:`wiltfit.collision.culprit_joints`' of all its
        piercing pairs."""
        V = self.V[k]
        n = len(self.plant.leaves)
        known = self._pierced([(i, V[self.vsl[i]]) for i in range(n)])
        hits, blamed = [None] * n, [None] * n
        for i in range(n):
            if k in self.ahead[i]:
                if not self.partial[i]:
                    hits[i] = self.ahead[i].pop(k)
                    continue
                blamed[i] = self._closure(known[i]) if known[i].shape[0] else None
                if blamed[i] is not None and not (self.blame[i] & ~blamed[i]).any():
                    hits[i] = np.concatenate([known[i], self.ahead[i].pop(k)])
            elif known[i].shape[0]:
                blamed[i] = self._closure(known[i])
        need = [i for i in range(n) if hits[i] is None]
        if need:
            # check this frame and the next ones at once, for every leaf not checked that far
            stop = min(k + _WINDOW, self.T.shape[0])
            redo = [i for i in range(n) if i in need
                    or any(f not in self.ahead[i] for f in range(k + 1, stop))]
            active = np.zeros(self.check.faces.shape[0], dtype=bool)
            bodies = None
            for i in redo:
                if blamed[i] is None and i not in need and self.partial[i]:
                    blamed[i] = self._closure(known[i]) if known[i].shape[0] else None
                face = self._leaf_faces(i)
                if blamed[i] is not None:  # pairs that can add a culprit
                    active[face] = ~blamed[i][self.tri_joint[face]].all(axis=1)
                else:  # all pairs but those inside the leaf's largest rigid body
                    if bodies is None:
                        bodies = [self.check._outside_largest(self.check.bodies(tk))
                                  for tk in self.t_used[k:stop]]
                    for b in bodies:
                        active[face] |= b[face]
            found = self.check.pairs_many(self.V[k:stop], self.t_used[k:stop], changed=active)
            for i in redo:
                face = self._leaf_faces(i)
                mine = [h[(h[:, 0] >= face.start) & (h[:, 0] < face.stop)] for h in found]
                self.ahead[i] = dict(zip(range(k + 1, stop), mine[1:]))
                self.partial[i] = blamed[i] is not None
                if blamed[i] is not None:
                    self.blame[i] = blamed[i]
                    if hits[i] is None:
                        hits[i] = np.concatenate([known[i], mine[0]])
                elif hits[i] is None:
                    hits[i] = mine[0]
        out = []
        for i in range(n):
            if hits[i].shape[0] == 0:
                out.append(None)
                continue
            self._remember(i, hits[i])
            moving = np.zeros(self.plant.n_joints, dtype=bool)
            moving[self.jsl[i]] = self.T[k, self.jsl[i]] != self.safe_t[i]
            out.append(self._closure(hits[i]) & moving)
        return out

    def guess(self, i, search) -> list:
        """The poses the search of leaf ``i`` will probably ask for, up to one call's worth."""
        copy, reqs = search.copy(), []
        n, last = len(self.answers[i]), self.last_answers[i]
        while len(reqs) < _GUESS and (req := copy.request()) is not None:
            reqs.append(req)
            m = n + len(reqs) - 1
            copy.tell(last[m] if m < len(last) else req[0][1] == 0.0)
        return reqs

    def round(self, searches) -> None:
        """Deform the poses the searches will probably ask for, then answer as many as hold."""
        leaves, deform = self.plant.leaves, self.deform
        plan = [(i, req) for i, s in searches.items() if not s.done for req in self.guess(i, s)]
        unknown = [i for i in searches if self.safe_V[i] is None]  # t = 0, not yet posed
        leaf = np.array([i for i, _ in plan] + unknown)
        t = np.stack([deform.leaf_t(i, req[1]) for i, req in plan]
                     + [np.zeros(deform.poses.n_joints) for _ in unknown])
        tu, Vr = deform.run(leaf, t)
        for r, i in enumerate(unknown, start=len(plan)):
            self.safe_V[i] = Vr[r, : leaves[i].n_vertices]
            self.proven[i] = bool(self.check.rest_is_clean)
        poses = [(i, Vr[r, : leaves[i].n_vertices]) for r, (i, _) in enumerate(plan)]
        known = self._pierced(poses)
        todo = {i: [r for r, (j, _) in enumerate(plan) if j == i] for i in searches}
        while True:
            full = {}
            for i, rows in todo.items():
                s = searches[i]
                while rows and not s.done:
                    r = rows[0]
                    key, t_req = plan[r][1]
                    if s.request()[0] != key:
                        rows.clear()  # guessed wrong: asked again in the next round
                        break
                    self.tried[i][key] = (tu[r, : leaves[i].n_joints], poses[r][1])
                    if known[r].shape[0]:
                        self._remember(i, known[r])
                        self.answers[i].append(False)
                        s.tell(False)
                        rows.pop(0)
                        continue
                    full[i] = r
                    break
            if not full:
                return
            for i, safe in self.test(full, plan, tu, poses).items():
                self.answers[i].append(safe)
                searches[i].tell(safe)
                todo[i].pop(0)

    def test(self, full, plan, tu, poses) -> dict:
        """Whether each pose ``full[i]`` (a row of the plan) of leaf ``i`` is free of
        self-intersection: one test for all, of the triangles that moved since the leaf's last
        safe pose."""
        check, leaves = self.check, self.plant.leaves
        Vp = self.V_out[0].copy()
        tp = np.zeros(self.plant.n_joints)
        active = np.zeros(check.faces.shape[0], dtype=bool)
        for i, r in full.items():
            face, vs, js = self._leaf_faces(i), self.vsl[i], self.jsl[i]
            Vp[vs], tp[js] = poses[r][1], tu[r, : leaves[i].n_joints]
            changed = None
            if self.proven[i]:
                t_full = np.zeros(self.plant.n_joints)
                t_ref = np.ones(self.plant.n_joints)
                t_full[js], t_ref[js] = plan[r][1][1], self.safe_t[i]
                changed = check.changed(t_full, t_ref)[face]
                same = check.faces[face][~changed] - vs.start
                if not np.array_equal(poses[r][1][same], self.safe_V[i][same]):
                    changed = None  # not bit for bit the last safe pose after all: test it all
            active[face] = True if changed is None else changed
        out = {i: True for i in full}
        if active.any():
            hits = check.pairs(Vp, t=tp, changed=active)
            for i in full:
                face = self._leaf_faces(i)
                h = hits[(hits[:, 0] >= face.start) & (hits[:, 0] < face.stop)]
                if h.shape[0]:
                    self._remember(i, h)
                    out[i] = False
        return out


# ----------------------------------------------------------------------------- file output


def _keyframes(n_frames: int, max_targets: int | None) -> np.ndarray:
    """Indices of at most ``max_targets`` frames spread evenly from the first to the last (all
    frames when ``max_targets`` is ``None`` or not fewer)."""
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
    frames = range(0, result.n_frames, every)
    first = result.mesh(frames[0]).export(file_type="ply")
    layout = _ply_layout(first)
    stem = _stem_vertices(result)
    out = []
    for k in frames:
        p = directory / f"frame_{k:04d}.ply"
        pos = np.concatenate([result.vertices[k], stem])
        if layout is None or layout[1].shape[0] != pos.shape[0]:
            data = result.mesh(k).export(file_type="ply")
        else:  # trimesh's bytes of the first frame with this frame's positions: only they change
            head, records, tail = layout
            records["x"], records["y"], records["z"] = pos[:, 0], pos[:, 1], pos[:, 2]
            data = head + records.tobytes() + tail
        _atomic.write_bytes(p, data)
        out.append(p)
    return out


def _stem_vertices(result) -> np.ndarray:
    stem = result.plant.stem()
    return np.zeros((0, 3)) if stem is None else np.asarray(stem.vertices)


def _ply_layout(data: bytes):
    """``(header, vertex records, rest)`` of a binary little-endian PLY whose vertex element
    leads, or ``None`` when it is laid out otherwise."""
    end = data.find(b"end_header\n")
    if end < 0:
        return None
    head = data[: end + len(b"end_header\n")]
    lines = head.decode("ascii", "replace").splitlines()
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "int": "<i4", "uint": "<u4",
             "short": "<i2", "ushort": "<u2", "char": "i1"}
    if "format binary_little_endian 1.0" not in lines:
        return None
    fields, n, seen = [], None, False
    for line in lines:
        word = line.split()
        if word[:2] == ["element", "vertex"] and not seen:
            n, seen = int(word[2]), True
        elif word and word[0] == "element" and seen:
            break
        elif seen and word[:1] == ["property"]:
            if len(word) != 3 or word[1] not in types:
                return None
            fields.append((word[2], types[word[1]]))
    names = [f for f, _ in fields]
    first_element = next((ln for ln in lines if ln.startswith("element")), "")
    if n is None or not first_element.startswith("element vertex") or names[:3] != ["x", "y", "z"]:
        return None
    dtype = np.dtype(fields)
    records = np.frombuffer(data, dtype=dtype, count=n, offset=len(head)).copy()
    return head, records, data[len(head) + n * dtype.itemsize:]


def _render(V: np.ndarray, F: np.ndarray, view: np.ndarray, box, size: int):
    """Flat-shaded orthographic render of one frame as a PIL image.

    A z-buffer scanline rasteriser, vectorised over triangles: each triangle, grown by half a
    pixel (so that slivers leave no holes), covers on each pixel row the span of pixel centres
    inside its three edges; every pixel takes the colour of the nearest triangle covering it.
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
    # the edges as e = A x + B y + C, the signed distance in pixels (positive inside), and the
    # depth as a plane z = D x + E y + G
    edges = []
    for a, b in ((p1, p2), (p2, p0), (p0, p1)):
        A, B = -sign * (b[:, 1] - a[:, 1]), sign * (b[:, 0] - a[:, 0])
        norm = np.maximum(np.hypot(A, B), 1e-12)
        edges.append((A / norm, B / norm, -(A * a[:, 0] + B * a[:, 1]) / norm))
    z0, z1, z2 = tri[:, 0, 2], tri[:, 1, 2], tri[:, 2, 2]
    inv = np.where(keep, 1.0 / np.where(keep, area, 1.0), 0.0)
    D = ((z1 - z0) * (p2[:, 1] - p0[:, 1]) - (z2 - z0) * (p1[:, 1] - p0[:, 1])) * inv
    E = ((z2 - z0) * (p1[:, 0] - p0[:, 0]) - (z1 - z0) * (p2[:, 0] - p0[:, 0])) * inv
    G = z0 - D * p0[:, 0] - E * p0[:, 1]
    # the rows of each triangle (its box grown by half a pixel), then each row's span
    y_lo = np.clip(np.floor(np.minimum(np.minimum(p0[:, 1], p1[:, 1]), p2[:, 1]) - 0.5), 0, H - 1)
    y_hi = np.clip(np.floor(np.maximum(np.maximum(p0[:, 1], p1[:, 1]), p2[:, 1]) + 0.5), 0, H - 1)
    rows = np.where(keep, y_hi - y_lo + 1, 0).astype(np.int64)
    t = np.repeat(np.arange(F.shape[0]), rows)
    y = y_lo[t] + (np.arange(t.size) - np.repeat(np.cumsum(rows) - rows, rows))
    qy = y + 0.5
    # spans within the triangle's box grown by half a pixel (a thin wedge's grown edges meet far
    # beyond its apex)
    x_lo = np.clip(np.floor(np.minimum(np.minimum(p0[:, 0], p1[:, 0]), p2[:, 0]) - 0.5), 0, W - 1)[t]
    x_hi = np.clip(np.floor(np.maximum(np.maximum(p0[:, 0], p1[:, 0]), p2[:, 0]) + 0.5), 0, W - 1)[t]
    for A, B, C in edges:  # pixel centre x + 1/2 with A (x + 1/2) + B qy + C >= -1/2
        a, rest = A[t], B[t] * qy + C[t] + 0.5
        bound = -rest / np.where(a != 0, a, 1.0) - 0.5
        x_lo = np.where(a > 0, np.maximum(x_lo, bound), x_lo)
        x_hi = np.where(a < 0, np.minimum(x_hi, bound), x_hi)
        x_hi = np.where((a == 0) & (rest < 0), -1.0, x_hi)
    x0 = np.ceil(x_lo).astype(np.int64)
    count = np.maximum(np.floor(x_hi).astype(np.int64) - x0 + 1, 0)
    r = np.repeat(np.arange(t.size), count)
    x = x0[r] + (np.arange(r.size) - np.repeat(np.cumsum(count) - count, count))
    t, y = t[r], y[r].astype(np.int64)
    z = D[t] * (x + 0.5) + E[t] * (y + 0.5) + G[t]
    pix = y * W + x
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
