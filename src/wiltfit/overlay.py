"""Overlay figures of a fit: the photo, the extracted silhouette and the fitted outline side by
side, plus a 3D view of the fitted leaf.

Matplotlib, outside traced code. Figures are built on :class:`matplotlib.figure.Figure` directly
(no pyplot state), so they are safe to make from scripts, tests and the command line.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float, UInt8

from ._errors import WiltfitError

__all__ = ["plot_fit_overlay", "outline_from_mask"]

_FIT_COLOUR = "#ff3b30"
_MASK_COLOUR = "#1e90ff"


def outline_from_mask(mask: Bool[np.ndarray, "H W"]) -> list[Float[np.ndarray, "k 2"]]:
    """Outer boundaries of a bool mask as closed ``(k, 2)`` pixel polylines ``(u, v)``."""
    import cv2

    m = np.ascontiguousarray(np.asarray(mask, dtype=np.uint8))
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return [c[:, 0, :].astype(float) for c in contours if len(c) >= 3]


def _as_outlines(fitted, shape) -> list[np.ndarray]:
    """The fitted outline as a list of (k, 2) pixel polylines, from any accepted form."""
    if isinstance(fitted, (list, tuple)):
        out = []
        for i, c in enumerate(fitted):
            a = np.asarray(c, dtype=float)
            if a.ndim != 2 or a.shape[1] != 2:
                raise WiltfitError(f"fitted_outline_px[{i}] must have shape (k, 2); got {a.shape}")
            out.append(a)
        return out
    a = np.asarray(fitted)
    if a.dtype == bool:
        if a.shape != shape:
            raise WiltfitError(
                f"fitted_outline_px as a mask must have the photo's shape {shape}; got {a.shape}"
            )
        return outline_from_mask(a)
    if a.ndim != 2 or a.shape[1] != 2:
        raise WiltfitError(
            f"fitted_outline_px must be a (k, 2) pixel polyline, a list of them, or a bool mask; "
            f"got shape {a.shape}"
        )
    return [a.astype(float)]


def plot_fit_overlay(
    photo: UInt8[np.ndarray, "H W 3"],
    target_mask: Bool[np.ndarray, "H W"],
    fitted_outline_px,
    mesh3d=None,
    path: str | os.PathLike | None = None,
    *,
    title: str | None = None,
    dpi: int = 110,
):
    """Photo, extracted silhouette and fitted outline side by side, and the fitted leaf in 3D.

    Parameters
    ----------
    photo : (H, W, 3) uint8
        The RGB photo that was fitted.
    target_mask : (H, W) bool
        The silhouette extracted from it (what the fit saw).
    fitted_outline_px : (k, 2) float, list of (k, 2) float, or (H, W) bool
        The fitted leaf's outline in photo pixels ``(u, v)``: polylines, or the rendered fit as
        a mask (its boundary is drawn).
    mesh3d : trimesh.Trimesh, optional
        The fitted, deformed leaf (cm, +Z up) for a 3D panel.
    path : str or path-like, optional
        Write the figure here (format from the suffix, e.g. ``.png``), atomically.
    title : str, optional
        A figure title (e.g. IoU and traits).
    dpi : int
        Resolution when saving.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    WiltfitError
        If the photo, mask or outline have the wrong shape or dtype, or the folder of ``path``
        does not exist.
    """
    from matplotlib.figure import Figure

    img = np.asarray(photo)
    if img.ndim != 3:
        raise WiltfitError(f"photo must have shape (H, W, 3); got ndim {img.ndim}")
    if img.shape[2] != 3:
        raise WiltfitError(f"photo must have shape (H, W, 3); got {img.shape}")
    if img.dtype != np.uint8:
        raise WiltfitError(f"photo must be uint8 RGB; got dtype {img.dtype}")
    m = np.asarray(target_mask)
    if m.ndim != 2:
        raise WiltfitError(f"target_mask must have shape (H, W); got ndim {m.ndim}")
    if m.shape != img.shape[:2]:
        raise WiltfitError(f"target_mask must have the photo's shape {img.shape[:2]}; got {m.shape}")
    if m.dtype != bool:
        raise WiltfitError(f"target_mask must be bool; got dtype {m.dtype}")
    outlines = _as_outlines(fitted_outline_px, m.shape)
    if path is not None:
        target = Path(path)
        if not target.parent.is_dir():
            raise WiltfitError(f"the folder of path does not exist: {target.parent}")

    H, W = m.shape
    ncol = 3 if mesh3d is not None else 2
    fig = Figure(figsize=(3.6 * ncol, 3.6 * max(H / W, 0.5) + 0.6), layout="constrained")
    # the panels show the leaf's part of the photo (a leaf is often a small part of it), as
    # images no finer than twice the panel's pixels at ``dpi`` (drawn in photo pixels)
    u0, v0, u1, v1 = _window(m, outlines)
    most = max(int(2 * 3.6 * dpi), 16)
    extent = (u0 - 0.5, u1 - 0.5, v1 - 0.5, v0 - 0.5)
    ax0 = fig.add_subplot(1, ncol, 1)
    ax0.imshow(_shrunk(img[v0:v1, u0:u1], most), extent=extent)
    for c in outlines:
        cc = np.vstack([c, c[:1]])
        ax0.plot(cc[:, 0], cc[:, 1], color=_FIT_COLOUR, lw=1.2)
    ax0.set_title("photo + fitted outline", fontsize=9)
    ax1 = fig.add_subplot(1, ncol, 2)
    ax1.imshow(_shrunk(m[v0:v1, u0:u1].astype(np.uint8) * 255, most), cmap="gray", vmin=0, vmax=255, extent=extent)
    for c in outline_from_mask(m):
        cc = np.vstack([c, c[:1]])
        ax1.plot(cc[:, 0], cc[:, 1], color=_MASK_COLOUR, lw=1.0)
    for c in outlines:
        cc = np.vstack([c, c[:1]])
        ax1.plot(cc[:, 0], cc[:, 1], color=_FIT_COLOUR, lw=1.2, ls="--")
    ax1.set_title("silhouette (blue) vs fit (red)", fontsize=9)
    for ax in (ax0, ax1):
        ax.set_xlim(u0 - 0.5, u1 - 0.5)
        ax.set_ylim(v1 - 0.5, v0 - 0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    if mesh3d is not None:
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        v = np.asarray(mesh3d.vertices, dtype=float)
        f = np.asarray(mesh3d.faces)
        ax2 = fig.add_subplot(1, ncol, 3, projection="3d")
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        shade = 0.45 + 0.55 * np.abs(n @ np.array([0.3, -0.4, 0.87]))
        colours = np.clip(np.array([0.3, 0.6, 0.22])[None] * shade[:, None], 0, 1)
        ax2.add_collection3d(Poly3DCollection(tri, facecolors=colours, edgecolors=(0, 0, 0, 0.15), linewidths=0.2))
        lo, hi = v.min(0), v.max(0)
        c, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-6)
        ax2.set_xlim(c[0] - r, c[0] + r)
        ax2.set_ylim(c[1] - r, c[1] + r)
        ax2.set_zlim(c[2] - r, c[2] + r)
        ax2.set_box_aspect((1, 1, 1))
        ax2.view_init(elev=20, azim=-60)
        ax2.set_xlabel("X (cm)", fontsize=7)
        ax2.set_ylabel("Y (cm)", fontsize=7)
        ax2.set_zlabel("Z (cm)", fontsize=7)
        ax2.tick_params(labelsize=6)
        ax2.set_title("fitted leaf (3D, +Z up)", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=9)
    if path is not None:
        _save_atomic(fig, Path(path), dpi)
    return fig


#: The panels show the silhouette and the fitted outline with this fraction of their extent
#: around them (at least ``WINDOW_MIN_PX``), widened to the photo's shape.
WINDOW_MARGIN = 0.3
WINDOW_MIN_PX = 24


def _window(mask: np.ndarray, outlines: list[np.ndarray]) -> tuple[int, int, int, int]:
    """``(u0, v0, u1, v1)``: the part of the photo the panels show. The silhouette and the
    fitted outline with a margin, widened to the photo's aspect ratio and kept inside it; the
    whole photo where they are empty or fill most of it."""
    H, W = mask.shape
    vs, us = np.nonzero(mask)
    pts = [np.stack([us, vs], axis=1).astype(float)] if len(us) else []
    pts += [c[np.all(np.isfinite(c), axis=1)] for c in outlines]
    pts = [p for p in pts if len(p)]
    if not pts:
        return 0, 0, W, H
    p = np.concatenate(pts)
    lo, hi = np.maximum(p.min(axis=0), 0), np.minimum(p.max(axis=0) + 1, (W, H))
    if np.any(hi <= lo):
        return 0, 0, W, H
    size = hi - lo
    pad = max(WINDOW_MARGIN * float(size.max()), WINDOW_MIN_PX)
    w, h = size + 2 * pad
    w, h = max(w, h * W / H), max(h, w * H / W)  # the photo's shape
    if w >= W or h >= H:
        return 0, 0, W, H
    c = (lo + hi) / 2
    u0 = int(round(min(max(c[0] - w / 2, 0), W - w)))
    v0 = int(round(min(max(c[1] - h / 2, 0), H - h)))
    return u0, v0, min(u0 + int(round(w)), W), min(v0 + int(round(h)), H)


def _shrunk(a: np.ndarray, most: int) -> np.ndarray:
    """``a`` averaged down (OpenCV's area interpolation) to at most ``most`` pixels across."""
    import cv2

    h, w = a.shape[:2]
    f = most / max(h, w)
    if f >= 1.0:
        return a
    return cv2.resize(a, (max(int(round(w * f)), 1), max(int(round(h * f)), 1)), interpolation=cv2.INTER_AREA)


def _save_atomic(fig, path: Path, dpi: int) -> None:
    import io

    from . import _atomic

    fmt = path.suffix.lstrip(".").lower() or "png"
    buf = io.BytesIO()
    # "tight": the 3D axes' labels reach beyond what the constrained layout reserves
    fig.savefig(buf, dpi=dpi, format=fmt, bbox_inches="tight", pad_inches=0.08)
    _atomic.write_bytes(path, buf.getvalue())
