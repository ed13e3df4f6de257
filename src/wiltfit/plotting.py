"""Matplotlib figures of leaf meshes and their venation skeletons (3D, cm, +Z up), and of point
clouds against a fitted mesh.

:func:`plot_points_fit` builds its figure on :class:`matplotlib.figure.Figure` directly (no pyplot
state), so it is safe to make from scripts, tests and the command line.
"""

from __future__ import annotations

import numpy as np

from ._errors import WiltfitError

__all__ = ["plot_leaf", "plot_points_fit"]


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


def _surface_samples(V: np.ndarray, F: np.ndarray, max_samples: int = 120_000) -> np.ndarray:
    """Points spread over every triangle of a mesh: a barycentric lattice of the same number of
    steps per edge on every face (at least 2), as fine as ``max_samples`` allows, plus the
    vertices."""
    k = 2
    while (k + 2) * (k + 3) // 2 * len(F) <= max_samples and k < 64:
        k += 1
    i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
    keep = i + j <= k
    a, b = i[keep] / k, j[keep] / k
    w = np.column_stack([1.0 - a - b, a, b])  # (m, 3)
    pts = np.einsum("mk,fkd->fmd", w, V[F]).reshape(-1, 3)
    return np.concatenate([V, pts])


def plot_points_fit(
    xyz,
    mesh_vertices,
    mesh_faces,
    path=None,
    *,
    title: str | None = None,
    max_points: int = 20000,
):
    """A point cloud against a fitted leaf mesh: a 3D view and side and top projections.

    Parameters
    ----------
    xyz : (N, 3) float or PointCloud
        The points, cm.
    mesh_vertices : (M, 3) float
        The mesh's vertices, cm.
    mesh_faces : (F, 3) int
        Its triangles, indices into ``mesh_vertices``.
    path : str or os.PathLike, optional
        Write the figure here as a PNG (atomically; 100 dpi, 1300 x 560 px).
    title : str, optional
        A title over the figure.
    max_points : int, optional
        Draw at most this many points (an even random subset, the same every time).

    Returns
    -------
    matplotlib.figure.Figure
        Left, a 3D view (+Z up) of the points coloured by their distance to the mesh and the
        mesh as a translucent surface; right, the side (X-Z) and top (X-Y) projections with the
        mesh's triangles over the points, equal aspect, axes in cm; one colour bar, in mm.

    Raises
    ------
    WiltfitError
        Points or vertices that are not finite ``(k, 3)`` arrays, faces that are not
        ``(F, 3)`` indices into the vertices, or ``max_points`` < 1.

    Notes
    -----
    A point's distance is to the nearest of many points spread evenly over every triangle
    (``scipy.spatial.cKDTree``), so it is at most about half that lattice's spacing too large:
    a picture, not a measurement.
    """
    import io

    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from scipy.spatial import cKDTree

    from . import _atomic
    from .images import check_int
    from .points import PointCloud, check_cloud

    if isinstance(xyz, PointCloud):
        xyz = xyz.xyz
    P = check_cloud(xyz, "xyz")
    V = check_cloud(mesh_vertices, "mesh_vertices")
    F = np.asarray(mesh_faces)
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
        raise WiltfitError(f"mesh_faces must be an (F, 3) array of triangles, F >= 1; got shape {F.shape}")
    if F.dtype.kind not in "iu":
        raise WiltfitError(f"mesh_faces must hold vertex indices (integers); got dtype {F.dtype}")
    if F.min() < 0 or F.max() >= len(V):
        raise WiltfitError(f"mesh_faces index vertices {F.min()}..{F.max()}, but there are {len(V)}")
    F = F.astype(np.int64)
    n_max = check_int(max_points, "max_points", 1)
    if len(P) > n_max:
        P = P[np.sort(np.random.default_rng(0).choice(len(P), n_max, replace=False))]
    dist_mm, _ = cKDTree(_surface_samples(V, F)).query(P)
    dist_mm = dist_mm * 10.0
    vmax = max(float(np.percentile(dist_mm, 99)), 1e-3)

    fig = Figure(figsize=(13, 5.6), layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=(1.15, 1.0))
    ax3 = fig.add_subplot(grid[:, 0], projection="3d")
    side = fig.add_subplot(grid[0, 1])
    top = fig.add_subplot(grid[1, 1])
    kw = dict(c=dist_mm, cmap="viridis", vmin=0.0, vmax=vmax, s=2, linewidths=0)
    sc = ax3.scatter(P[:, 0], P[:, 1], P[:, 2], depthshade=False, **kw)
    ax3.add_collection3d(
        Poly3DCollection(V[F], facecolor=(0.35, 0.6, 0.25, 0.25), edgecolor=(0.15, 0.3, 0.1, 0.3), linewidths=0.2)
    )
    both = np.concatenate([P, V])
    lo, hi = both.min(axis=0), both.max(axis=0)
    span = np.maximum(hi - lo, 1e-6)
    pad = 0.03 * span.max()
    ax3.set_xlim(lo[0] - pad, hi[0] + pad)
    ax3.set_ylim(lo[1] - pad, hi[1] + pad)
    ax3.set_zlim(lo[2] - pad, hi[2] + pad)
    ax3.set_box_aspect(tuple(span + 2 * pad))
    ax3.view_init(elev=25, azim=-60)
    ax3.set_xlabel("X (cm)")
    ax3.set_ylabel("Y (cm)")
    ax3.set_zlabel("Z (cm)")
    ax3.set_title("3D (+Z up)", fontsize=10)
    for ax, (i, j), name in ((side, (0, 2), "side (X-Z)"), (top, (0, 1), "top (X-Y)")):
        ax.scatter(P[:, i], P[:, j], rasterized=True, **kw)
        ax.triplot(V[:, i], V[:, j], F, color=(0.8, 0.1, 0.1), linewidth=0.3, alpha=0.6)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("X (cm)")
        ax.set_ylabel(("X", "Y", "Z")[j] + " (cm)")
        ax.set_title(name, fontsize=10)
    cb = fig.colorbar(sc, ax=[side, top], shrink=0.9)
    cb.set_label("distance to the mesh (mm)")
    if title:
        fig.suptitle(title)
    if path is not None:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100)
        _atomic.write_bytes(path, buf.getvalue())
    return fig
