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

__all__ = ["POINTS_EXTS", "SIZE_RATIO", "is_points_path", "parse_xyz", "load_leaf_cloud", "check_size", "check_base_xyz"]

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


#: A leaf's cloud is refused when its size (the diagonal of the box between the 1st and 99th
#: percentiles of each coordinate, so that a few stray points do not count) is less than the leaf's
#: length over this, or more than this times it: a single leaf, wilted or flat, with a stem or
#: parts of its neighbours, lies well inside; a cloud read in the wrong unit (10x off) does not.
SIZE_RATIO = 4.0


def check_size(cloud, length_cm: float, unit: str, unit_name: str = "--points-unit", pick: str = "--seed-xyz or --label") -> None:
    """Refuse a cloud far smaller or larger than the leaf's length: the wrong unit, or (larger)
    a whole plant from which no leaf was picked."""
    import numpy as np

    from .points import UNITS

    lo, hi = np.percentile(cloud.xyz, [1.0, 99.0], axis=0)
    size = float(np.linalg.norm(hi - lo))
    if length_cm / SIZE_RATIO <= size <= SIZE_RATIO * length_cm:
        return
    f = UNITS[unit]
    others = ", ".join(f"in {u!r} {size / f * g:.3g} cm" for u, g in UNITS.items() if u != unit)
    why = f"is the {unit_name} right? ({others})"
    if size > SIZE_RATIO * length_cm:
        why += f", or is it a plant, to pick the leaf from with {pick}?"
    raise WiltfitError(
        f"the cloud is {size:.3g} cm across (read in {unit!r}) and the leaf {length_cm:.3g} cm long: {why}"
    )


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
