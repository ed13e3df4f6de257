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
        the largest safe part, starting from the previous frame's (safe) ``t``.
    progress : bool
        Show a tqdm progress bar over the frames.

    Returns
    -------
    Wilt
    """
    import jax

    from .collision import avoid_self_intersection, self_intersections

    if not isinstance(plant, Plant):
        raise WiltfitError(f"plant must be a Plant; got {type(plant).__name__}")
    T = np.asarray(t_frames, dtype=float)
    if T.ndim != 2:
        raise WiltfitError(f"t_frames must have shape (frames, joints); got ndim {T.ndim}")
    if T.shape[1] != plant.n_joints or T.shape[0] < 1:
        raise WiltfitError(f"t_frames must have shape (frames, {plant.n_joints}); got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise WiltfitError("t_frames contains NaN or infinite values")
    f = plant.deformer(max_droop_cm=max_droop_cm, min_angle_deg=min_angle_deg)
    t_used, V = jax.jit(jax.vmap(f))(T)
    t_used = np.array(t_used)
    V = np.array(V)
    cuts = np.zeros((T.shape[0], len(plant.leaves)), dtype=bool)
    if avoid_collisions:
        from tqdm.auto import tqdm

        jsl, vsl = plant.joint_slices, plant.vertex_slices
        leaf_fns = []
        for leaf in plant.leaves:
            g = jax.jit(leaf.leaf_deformer(max_droop_cm=max_droop_cm, min_angle_deg=min_angle_deg))
            R, p = leaf.rotation, leaf.position
            leaf_fns.append(lambda t, g=g, R=R, p=p: _to_world(g(t), R, p))
        t_prev = [np.zeros(leaf.n_joints) for leaf in plant.leaves]
        bar = tqdm(range(T.shape[0]), desc="self-intersection", unit="frame", disable=not progress)
        for k in bar:
            for i, leaf in enumerate(plant.leaves):
                if self_intersections(V[k, vsl[i]], leaf.faces).shape[0]:
                    tu, v, _ = avoid_self_intersection(
                        leaf_fns[i], leaf.faces, t_prev[i], T[k, jsl[i]], parent=leaf.parent,
                        vertex_joint=leaf.vertex_joint, steps=6,
                    )
                    t_used[k, jsl[i]] = tu
                    V[k, vsl[i]] = v
                    cuts[k, i] = True
                t_prev[i] = t_used[k, jsl[i]]
        bar.close()
    return Wilt(plant=plant, t=t_used, vertices=V, cuts=cuts)


def _to_world(tv, R, p):
    t, v = tv
    return np.asarray(t), p + np.asarray(v) @ R.T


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
    """Flat-shaded orthographic render of one frame (painter's algorithm) as a PIL image."""
    from PIL import Image, ImageDraw

    W = H = size
    img = Image.new("RGB", (W, H), (245, 245, 240))
    draw = ImageDraw.Draw(img)
    X = V @ view.T  # columns: right, up, toward the viewer
    lo, hi = box
    s = 0.9 * size / max(float(np.max(hi - lo)), 1e-9)
    c = 0.5 * (lo + hi)
    u = (X[:, 0] - c[0]) * s + W / 2
    v = H / 2 - (X[:, 1] - c[1]) * s
    tri = X[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    shade = 0.35 + 0.65 * np.abs(n @ np.array([0.3, 0.5, 0.81]))
    order = np.argsort(tri[:, :, 2].mean(axis=1))  # far to near
    uv = np.stack([u, v], axis=1)
    for fi in order:
        col = (int(70 * shade[fi]), int(150 * shade[fi]), int(50 * shade[fi]))
        draw.polygon([tuple(p) for p in uv[F[fi]]], fill=col)
    return img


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
