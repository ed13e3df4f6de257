"""What a fit writes into its folder, as ``wiltfit fit``, ``wiltfit demo`` and every row of
``wiltfit batch`` write them: ``fit.json``, ``leaf.glb`` and a figure of the fit against what it
was fitted to, ``overlay.png`` for a photo or ``points.png`` for a point cloud."""

from __future__ import annotations

__all__ = ["OUTPUTS", "POINTS_OUTPUTS", "outputs_for", "write_outputs", "fit_summary", "points_summary"]

#: The files a photo fit's folder holds.
OUTPUTS = ("fit.json", "overlay.png", "leaf.glb")
#: The files a point-cloud fit's folder holds.
POINTS_OUTPUTS = ("fit.json", "points.png", "leaf.glb")

_UNITS = "cm, degrees; world +Z up, leaf base at the origin"


def outputs_for(source) -> tuple[str, ...]:
    """The files :func:`write_outputs` writes for ``source`` (a photo, or a point cloud)."""
    return POINTS_OUTPUTS if _is_cloud(source) else OUTPUTS


def _is_cloud(source) -> bool:
    from .points import PointCloud

    return isinstance(source, PointCloud)


def write_outputs(out, res, photo, summary: dict, *, target_mask=None, extra: dict | None = None) -> None:
    """Write ``fit.json``, the figure and ``leaf.glb`` for a fit into folder ``out``.

    ``photo`` is what was fitted: the photo (``(H, W, 3)``; the figure is ``overlay.png``, the
    fit's outline over the photo) or, for :func:`wiltfit.fit_points`, the
    :class:`wiltfit.PointCloud` (the figure is ``points.png``: the cloud with the fitted mesh
    placed over it at ``res.pose["base_xyz"]``, :func:`wiltfit.plotting.plot_points_fit`).
    ``leaf.glb`` holds the fitted mesh with its base at the origin either way.

    Everything goes into a temporary folder beside ``out`` that replaces ``out`` at the end, so
    ``out`` is either complete or untouched. ``target_mask`` is the silhouette drawn in the
    overlay (default: the one the fit saw); ``extra`` maps further file names to bytes.
    """
    import json
    from . import _atomic
    from .fit._result import json_safe

    with _atomic.folder(out) as tmp:
        (tmp / "fit.json").write_text(json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n")
        if _is_cloud(photo):
            _points_figure(tmp / "points.png", res, photo)
        else:
            _photo_overlay(tmp / "overlay.png", res, photo, target_mask)
        _leaf_glb(tmp / "leaf.glb", res)
        for name, data in (extra or {}).items():
            (tmp / name).write_bytes(data)


def _template_of(res):
    """The template of a fit that carries its vertices and template (its GLB and figures are
    drawn from those arrays, with no trimesh to load), else None (use its ``mesh``)."""
    tpl = getattr(res, "template", None)
    return tpl if tpl is not None and getattr(res, "vertices", None) is not None else None


def _leaf_glb(path, res) -> None:
    """``leaf.glb`` of a fit."""
    from .export import save_glb, save_mesh

    tpl = _template_of(res)
    if tpl is None:
        save_mesh(res.mesh, path)
    else:
        save_glb(path, res.vertices, tpl.faces, uv=tpl.uv, texture=tpl.texture)


def _fitted_mesh(res):
    """The fitted leaf for a figure: anything with ``vertices`` and ``faces``."""
    from types import SimpleNamespace

    tpl = _template_of(res)
    return res.mesh if tpl is None else SimpleNamespace(vertices=res.vertices, faces=tpl.faces)


def _traits_line(traits) -> str:
    return (
        f"tip drop {traits.tip_drop_cm:.2f} cm   droop {traits.droop_angle_deg:.1f}°   "
        f"projected area {traits.projected_area_cm2:.1f} cm² ({100 * traits.projected_area_ratio:.0f}% of flat)"
    )


def _photo_overlay(path, res, photo, target_mask) -> None:
    from .overlay import plot_fit_overlay

    fitted = res.masks[0] if getattr(res, "masks", None) else None
    title = (
        f"{'' if res.converged else 'NOT CONVERGED   '}outline within {res.boundary_px:.1f} px (IoU {res.iou:.2f})   "
        + _traits_line(res.traits)
    )
    if target_mask is None:
        target_mask = res.target_masks[0]
    plot_fit_overlay(photo, target_mask, fitted, mesh3d=_fitted_mesh(res), path=path, title=title)


def _points_figure(path, res, cloud) -> None:
    import numpy as np

    from .plotting import plot_points_fit

    q = res.quality[0] if res.quality else {}
    near = ""
    if "median_cm" in q:
        near = f"points within {10 * q['median_cm']:.1f} mm of the leaf (median), coverage {100 * q.get('coverage', float('nan')):.0f}%   "
    title = f"{'' if res.converged else 'NOT CONVERGED   '}{near}" + _traits_line(res.traits)
    placed = np.asarray(res.vertices, dtype=float) + np.asarray(res.pose["base_xyz"], dtype=float)
    plot_points_fit(cloud.xyz, placed, np.asarray(_fitted_mesh(res).faces), path=path, title=title)


def _summary(res, source: dict, template_desc, seconds, units: str = _UNITS) -> dict:
    from . import __version__

    summary = res.as_dict()
    summary.update(source)
    summary.update({"template": template_desc, "fit_seconds": seconds, "wiltfit_version": __version__, "units": units})
    return summary


def fit_summary(res, photo_path, view, px, base, template_desc, seconds) -> dict:
    """fit.json's content for a photo: the fit's own summary and how it was made."""
    source = {
        "photo": str(photo_path),
        "view": view,
        "px_per_cm": px,
        "base_px_given": list(base) if base is not None else None,
    }
    return _summary(res, source, template_desc, seconds)


def points_summary(
    res, points_path, unit: str, n_points: int, template_desc, seconds, *,
    n_read: int | None = None, base_xyz=None, seed_xyz=None, label=None,
) -> dict:
    """fit.json's content for a point cloud: the fit's own summary (``pose["base_xyz"]`` where
    the leaf base is in the cloud's frame, ``quality`` its distances to the points; ``iou`` and
    ``boundary_px`` null) and how it was made: ``"input": "points"``, the file, its unit, the
    points fitted (``n_points``) and read (``n_points_read``), how the leaf was picked from them
    (``selection``: ``seed_xyz`` and ``label``, or null for the whole cloud) and the base hint."""
    selection = None
    if seed_xyz is not None or label is not None:
        selection = {
            "seed_xyz": [float(x) for x in seed_xyz] if seed_xyz is not None else None,
            "label": int(label) if label is not None else None,
        }
    source = {
        "input": "points",
        "points": str(points_path),
        "points_unit": unit,
        "n_points": int(n_points),
        "n_points_read": int(n_read if n_read is not None else n_points),
        "selection": selection,
        "base_xyz_given": [float(x) for x in base_xyz] if base_xyz is not None else None,
    }
    units = _UNITS + "; pose.base_xyz: where the base is in the cloud's frame (cm)"
    return _summary(res, source, template_desc, seconds, units)
