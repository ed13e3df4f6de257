"""What a fit writes into its folder: ``fit.json``, ``overlay.png`` and ``leaf.glb``, as
``wiltfit fit``, ``wiltfit demo`` and every row of ``wiltfit batch`` write them."""

from __future__ import annotations

__all__ = ["OUTPUTS", "write_outputs", "fit_summary"]

#: The files a fit's folder holds.
OUTPUTS = ("fit.json", "overlay.png", "leaf.glb")


def write_outputs(out, res, photo, summary: dict, *, target_mask=None, extra: dict | None = None) -> None:
    """Write ``fit.json``, ``overlay.png`` and ``leaf.glb`` for a fit into folder ``out``.

    Everything goes into a temporary folder beside ``out`` that replaces ``out`` at the end, so
    ``out`` is either complete or untouched. ``target_mask`` is the silhouette drawn in the
    overlay (default: the one the fit saw); ``extra`` maps further file names to bytes.
    """
    import json
    from . import _atomic
    from .export import save_mesh
    from .fit._result import json_safe
    from .overlay import plot_fit_overlay

    with _atomic.folder(out) as tmp:
        (tmp / "fit.json").write_text(json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n")
        fitted = res.masks[0] if getattr(res, "masks", None) else None
        traits = res.traits
        title = (
            f"{'' if res.converged else 'NOT CONVERGED   '}outline within {res.boundary_px:.1f} px (IoU {res.iou:.2f})   "
            f"tip drop {traits.tip_drop_cm:.2f} cm   droop {traits.droop_angle_deg:.1f}°   "
            f"projected area {traits.projected_area_cm2:.1f} cm² ({100 * traits.projected_area_ratio:.0f}% of flat)"
        )
        if target_mask is None:
            target_mask = res.target_masks[0]
        plot_fit_overlay(photo, target_mask, fitted, mesh3d=res.mesh, path=tmp / "overlay.png", title=title)
        save_mesh(res.mesh, tmp / "leaf.glb")
        for name, data in (extra or {}).items():
            (tmp / name).write_bytes(data)


def fit_summary(res, photo_path, view, px, base, template_desc, seconds) -> dict:
    """fit.json's content: the fit's own summary and how it was made."""
    from . import __version__

    summary = res.as_dict()
    summary.update(
        {
            "photo": str(photo_path),
            "view": view,
            "px_per_cm": px,
            "base_px_given": list(base) if base is not None else None,
            "template": template_desc,
            "fit_seconds": seconds,
            "wiltfit_version": __version__,
            "units": "cm, degrees; world +Z up, leaf base at the origin",
        }
    )
    return summary
