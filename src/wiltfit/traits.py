"""Wilting traits of a deformed leaf: what a plant scientist measures.

All traits are computed from a deformed mesh (vertices in a frame with +Z up, cm) and the leaf
model it came from (rest mesh, skeleton, flat area):

- **tip drop** (cm): height of the leaf base above the leaf tip; positive = tip below base.
- **droop angle** (degrees): angle of the base→tip chord below the horizontal; 0 for a flat
  leaf, 90 for a tip hanging straight below the base, negative for a tip raised above the base.
- **projected area** (cm²): area of the leaf's shadow on the horizontal plane (the union of the
  mesh triangles projected onto XY, so folds are not counted twice) and its ratio to the flat
  leaf's area.
- **droop per vein** (degrees): the droop angle of each vein's start→end chord.

Everything here is NumPy/shapely and runs outside traced code.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Float, Int

from ._errors import WiltfitError

__all__ = ["LeafTraits", "leaf_traits", "projected_area", "chord_droop_deg"]


@dataclass(frozen=True)
class LeafTraits:
    """Wilting traits of one deformed leaf.

    Attributes
    ----------
    tip_drop_cm : float
        Base height minus tip height, cm (positive = tip below base).
    droop_angle_deg : float
        Angle of the base→tip chord below the horizontal, degrees.
    projected_area_cm2 : float
        Area of the leaf projected onto the horizontal plane, cm².
    projected_area_ratio : float
        ``projected_area_cm2`` divided by the flat leaf's area (1 for a flat leaf).
    vein_droop_deg : dict of str to float
        Droop angle of each vein's start→end chord below the horizontal, degrees.
    """

    tip_drop_cm: float
    droop_angle_deg: float
    projected_area_cm2: float
    projected_area_ratio: float
    vein_droop_deg: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict:
        """The traits as a JSON-ready dict (plain floats, keys as the attribute names)."""
        return {
            "tip_drop_cm": float(self.tip_drop_cm),
            "droop_angle_deg": float(self.droop_angle_deg),
            "projected_area_cm2": float(self.projected_area_cm2),
            "projected_area_ratio": float(self.projected_area_ratio),
            "vein_droop_deg": {k: float(v) for k, v in self.vein_droop_deg.items()},
        }


def chord_droop_deg(start: Float[np.ndarray, "3"], end: Float[np.ndarray, "3"]) -> float:
    """Angle of the chord ``start → end`` below the horizontal, degrees (+Z up).

    Positive when ``end`` lies below ``start``; 90 for straight down, -90 for straight up.
    """
    d = np.asarray(end, dtype=float) - np.asarray(start, dtype=float)
    horiz = float(np.hypot(d[0], d[1]))
    return float(np.degrees(np.arctan2(-d[2], horiz)))


def projected_area(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> float:
    """Area of a triangle mesh projected onto the horizontal (XY) plane, cm².

    Overlapping triangles (a leaf folded over itself) are counted once: the result is the area
    of the union of the projected triangles, computed with shapely.

    Parameters
    ----------
    vertices : (V, 3) float
        Vertex positions, cm, +Z up.
    faces : (F, 3) int
        Triangles as vertex indices.
    """
    import shapely

    tri = np.asarray(vertices, dtype=float)[np.asarray(faces)][:, :, :2]  # (F, 3, 2)
    # Signed doubled area; triangles seen edge-on contribute nothing and would only make shapely
    # build degenerate polygons.
    a = tri[:, 1] - tri[:, 0]
    b = tri[:, 2] - tri[:, 0]
    area2 = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    scale = max(float(np.ptp(tri.reshape(-1, 2), axis=0).max()), 1e-12)
    keep = np.abs(area2) > 1e-12 * scale * scale
    if not np.any(keep):
        return 0.0
    tri = tri[keep]
    ccw = area2[keep] > 0
    tri[~ccw] = tri[~ccw][:, ::-1]
    polys = shapely.polygons(np.concatenate([tri, tri[:, :1]], axis=1))
    # Snap to a fine grid so shared edges of neighbouring triangles merge cleanly.
    union = shapely.union_all(polys, grid_size=scale * 1e-9)
    return float(union.area)


def _check_vertices(vertices, n_rest: int) -> np.ndarray:
    v = np.asarray(vertices)
    if v.ndim != 2:
        raise WiltfitError(f"vertices must have shape (V, 3); got ndim {v.ndim}")
    if v.shape != (n_rest, 3):
        raise WiltfitError(
            f"vertices must have shape ({n_rest}, 3) like the model's mesh; got {v.shape}"
        )
    if not np.issubdtype(v.dtype, np.floating):
        raise WiltfitError(f"vertices must be floating point; got dtype {v.dtype}")
    v = v.astype(float)
    if not np.all(np.isfinite(v)):
        raise WiltfitError("vertices contain NaN or infinite coordinates")
    return v


def leaf_traits(
    vertices: Float[np.ndarray, "V 3"],
    model,
    *,
    joints: Float[np.ndarray, "n 3"] | None = None,
) -> LeafTraits:
    """Traits of a deformed leaf: tip drop, droop angle, projected area, droop per vein.

    Parameters
    ----------
    vertices : (V, 3) float
        Deformed mesh vertices, cm, in a frame with +Z up (the leaf frame of
        ``model.deform_vertices``, or the world frame after a rigid pose: the traits are
        invariant to translations and to rotations about Z). Same order as ``model.mesh``.
    model : LeafModel
        The model the mesh belongs to: its rest mesh (``model.mesh``), ``model.skeleton``,
        ``model.tip_joint`` and ``model.flat_area_cm2`` are used.
    joints : (n, 3) float, optional
        Deformed joint positions in the same frame (e.g. from :func:`wiltfit.pose`, rotated with
        the vertices). When absent, each joint is represented by the mesh vertex nearest to its
        rest position.

    Returns
    -------
    LeafTraits

    Raises
    ------
    WiltfitError
        If ``vertices`` or ``joints`` have the wrong shape or dtype, or are not finite.
    """
    # a LeafModel's own arrays (its trimesh is built only when asked for); else the mesh's
    rest = model if hasattr(model, "vertices") and hasattr(model, "faces") else model.mesh
    rest_vertices = np.asarray(rest.vertices, dtype=float)
    faces = np.asarray(rest.faces)
    v = _check_vertices(vertices, rest_vertices.shape[0])
    skel = model.skeleton
    rest_joints = np.asarray(skel.rest, dtype=float)
    n = rest_joints.shape[0]
    if joints is None:
        d2 = ((rest_joints[:, None, :] - rest_vertices[None, :, :]) ** 2).sum(-1)
        P = v[np.argmin(d2, axis=1)]
    else:
        P = np.asarray(joints)
        if P.ndim != 2:
            raise WiltfitError(f"joints must have shape (n, 3); got ndim {P.ndim}")
        if P.shape != (n, 3):
            raise WiltfitError(f"joints must have shape ({n}, 3) like the skeleton; got {P.shape}")
        if not np.issubdtype(P.dtype, np.floating):
            raise WiltfitError(f"joints must be floating point; got dtype {P.dtype}")
        P = P.astype(float)
        if not np.all(np.isfinite(P)):
            raise WiltfitError("joints contain NaN or infinite coordinates")

    base, tip = P[0], P[int(model.tip_joint)]
    tip_drop = float(base[2] - tip[2])
    droop = chord_droop_deg(base, tip)
    area = projected_area(v, faces)
    flat = float(model.flat_area_cm2)
    veins = {}
    for k, name in enumerate(skel.vein_names):
        idx = skel.vein_joints(k)
        if idx.size >= 2:
            veins[name] = chord_droop_deg(P[idx[0]], P[idx[-1]])
    return LeafTraits(
        tip_drop_cm=tip_drop,
        droop_angle_deg=droop,
        projected_area_cm2=area,
        projected_area_ratio=area / flat if flat > 0 else 0.0,
        vein_droop_deg=veins,
    )
