"""A point cloud read for a fit, as ``wiltfit fit CLOUD`` and a ``points`` row of ``wiltfit batch``
read it: which paths are clouds, the leaf picked out of the file, the base hint checked.

The numbers a user gives with a cloud (``--base-xyz``, ``--seed-xyz``; the manifest's
``base_xyz``, ``seed_xyz``) are in cm, in the cloud's frame after its unit is converted.
"""

from __future__ import annotations

import math
from pathlib import Path

from ._errors import WiltfitError
from .points import _EXTS

__all__ = ["POINTS_EXTS", "is_points_path", "parse_xyz", "load_leaf_cloud", "check_base_xyz"]

#: Extensions of the point-cloud files :func:`wiltfit.read_points` reads (lower case).
POINTS_EXTS = _EXTS


def is_points_path(path) -> bool:
    """Whether ``path``'s extension is a point-cloud format (anything else is a photo)."""
    return Path(str(path).replace("\\", "/")).suffix.lower() in POINTS_EXTS


def parse_xyz(text: str | None, name: str, form: str = "X,Y,Z") -> tuple[float, float, float] | None:
    """``"x,y,z"`` as three finite floats (cm); None for None or ""."""
    if text is None or not str(text).strip():
        return None
    try:
        x, y, z = (float(s) for s in str(text).split(","))
    except ValueError:
        raise WiltfitError(f"{name} must be a point {form} in cm (the cloud's frame); got {text!r}") from None
    if not all(math.isfinite(c) for c in (x, y, z)):
        raise WiltfitError(f"{name} must be finite; got {text!r}")
    return (x, y, z)


def load_leaf_cloud(path, *, unit: str = "cm", seed_xyz=None, label: int | None = None):
    """``(cloud, n_read)``: the leaf's points from the file ``path`` (in ``unit``, converted to
    cm) and how many points the file held. With ``seed_xyz`` and/or ``label`` the leaf is picked
    out of a whole-plant cloud by :func:`wiltfit.select_leaf`; without them it is the whole
    cloud. Raises :class:`WiltfitError` (naming the file) for what :func:`wiltfit.read_points`
    and :func:`wiltfit.select_leaf` refuse."""
    from .points import read_points, select_leaf

    cloud = read_points(path, unit=unit)
    n_read = len(cloud)
    if seed_xyz is not None or label is not None:
        try:
            cloud = select_leaf(cloud, seed_xyz=seed_xyz, label=label)
        except WiltfitError as e:
            raise WiltfitError(f"point file {str(path)!r}: {e}") from None
    return cloud, n_read


def check_base_xyz(base_xyz, cloud, length_cm: float, name: str = "--base-xyz") -> None:
    """Refuse a base hint farther from every point of ``cloud`` than the leaf is long (a hint in
    another unit or frame)."""
    if base_xyz is None:
        return
    import numpy as np
    from scipy.spatial import cKDTree

    d, _ = cKDTree(cloud.xyz).query(np.asarray(base_xyz, dtype=float))
    if d > length_cm:
        shown = ",".join(f"{c:g}" for c in base_xyz)
        raise WiltfitError(
            f"{name} {shown} is {d:.3g} cm from the nearest point of the cloud, more than the leaf's length "
            f"({length_cm:.3g} cm): give it in cm, in the cloud's frame"
        )
