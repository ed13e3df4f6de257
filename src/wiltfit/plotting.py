"""Matplotlib figures of leaf meshes and their venation skeletons (3D, cm, +Z up)."""

from __future__ import annotations

import numpy as np

from ._errors import WiltfitError

__all__ = ["plot_leaf"]


def plot_leaf(
    mesh_or_model,
    skeleton=None,
    ax=None,
    *,
    t=None,
    joints=None,
    color=(0.35, 0.6, 0.25),
    edgecolor=(0.15, 0.3, 0.1),
    alpha: float = 0.85,
    skeleton_color="crimson",
    title: str | None = None,
):
    """Draw a leaf mesh in 3D, optionally with its venation skeleton.

    Parameters
    ----------
    mesh_or_model : trimesh.Trimesh or LeafModel
        The mesh to draw. A model is drawn flat, or deformed by ``t``, with its skeleton
        (posed the same way) unless ``skeleton=False``.
    skeleton : Skeleton or False, optional
        A skeleton to draw at its rest pose (or at ``joints`` if given).
    ax : mpl_toolkits.mplot3d.Axes3D, optional
        Axes to draw into; a new figure is made if omitted.
    t : (n,) float, optional
        Per-joint wilting parameters when a model is given.
    joints : (n, 3) float, optional
        Joint positions to draw the skeleton at (cm), e.g. from :func:`wiltfit.pose`.
    color, edgecolor, alpha
        Face colour, edge colour and opacity of the mesh.
    skeleton_color
        Colour of the bones.
    title : str, optional

    Returns
    -------
    mpl_toolkits.mplot3d.Axes3D
        With equal scaling on all axes; axis labels in cm.
    """
    import matplotlib.pyplot as plt
    import trimesh
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    from .model import LeafModel
    from .venation import Skeleton

    if isinstance(mesh_or_model, LeafModel):
        model = mesh_or_model
        if t is not None:
            mesh = model.deform(t)
            if joints is None:
                joints = np.asarray(model.pose(t)[0])
        else:
            mesh = model.mesh
        if skeleton is None:
            skeleton = model.skeleton
    elif isinstance(mesh_or_model, trimesh.Trimesh):
        mesh = mesh_or_model
        if t is not None:
            raise WiltfitError("t applies only when a LeafModel is given")
    else:
        raise WiltfitError(
            f"mesh_or_model must be a trimesh.Trimesh or a LeafModel; got {type(mesh_or_model).__name__}"
        )
    if skeleton is not None and skeleton is not False and not isinstance(skeleton, Skeleton):
        raise WiltfitError(f"skeleton must be a Skeleton or False; got {type(skeleton).__name__}")
    if ax is None:
        fig = plt.figure(figsize=(6, 5))
        ax = fig.add_subplot(projection="3d")
    elif not hasattr(ax, "add_collection3d"):
        raise WiltfitError("ax must be a 3D Axes (projection='3d')")
    V = np.asarray(mesh.vertices)
    tris = V[np.asarray(mesh.faces)]
    ax.add_collection3d(
        Poly3DCollection(tris, facecolor=color, edgecolor=edgecolor, linewidths=0.3, alpha=alpha)
    )
    pts = [V]
    if skeleton is not None and skeleton is not False:
        J = skeleton.rest if joints is None else np.asarray(joints, dtype=float)
        if J.shape != skeleton.rest.shape:
            raise WiltfitError(f"joints must have shape {skeleton.rest.shape}; got {J.shape}")
        segs = np.stack([J[skeleton.parent[1:]], J[1:]], axis=1)
        ax.add_collection3d(Line3DCollection(segs, colors=skeleton_color, linewidths=1.5))
        ax.scatter(*J.T, color=skeleton_color, s=6, depthshade=False)
        pts.append(J)
    P = np.concatenate(pts)
    lo, hi = P.min(axis=0), P.max(axis=0)
    c, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-6)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.set_zlabel("z (cm)")
    if title:
        ax.set_title(title)
    return ax
