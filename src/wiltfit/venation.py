"""Venation skeletons (paper §4.2): a tree of joints along the veins of a leaf.

A :class:`Skeleton` holds the arrays that :func:`wiltfit.pose` takes: ``rest (n, 3)`` joint
positions in cm (leaf frame, z = 0 at rest) and ``parent (n,)`` with ``parent[0] == -1`` and
``parent[i] < i``, plus which vein each joint belongs to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Float, Int

from ._errors import WiltfitError
from .kinematics import check_tree

__all__ = ["Skeleton"]


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A venation skeleton.

    Attributes
    ----------
    rest : (n, 3) float
        Joint rest positions, cm. Joint 0 is the root: the leaf base.
    parent : (n,) int
        ``parent[0] == -1``, ``0 <= parent[i] < i``.
    vein : (n,) int
        Index into ``vein_names`` of the vein each joint ends a segment of; the root belongs to
        vein 0 (the midvein, or the first primary).
    vein_names : tuple of str
        Names of the veins, e.g. ``("midvein", "secondary_L1", ...)``.
    """

    rest: Float[np.ndarray, "n 3"]
    parent: Int[np.ndarray, " n"]
    vein: Int[np.ndarray, " n"]
    vein_names: tuple[str, ...] = field(default=("midvein",))

    def __post_init__(self):
        rest = np.asarray(self.rest, dtype=float)
        if rest.ndim != 2 or rest.shape[1] != 3:
            raise WiltfitError(f"skeleton rest must have shape (n, 3); got {rest.shape}")
        parent = check_tree(self.parent)
        if parent.shape[0] != rest.shape[0]:
            raise WiltfitError(
                f"skeleton parent must have shape ({rest.shape[0]},); got {parent.shape}"
            )
        vein = np.asarray(self.vein, dtype=np.int64)
        if vein.shape != parent.shape:
            raise WiltfitError(f"skeleton vein must have shape {parent.shape}; got {vein.shape}")
        if vein.min() < 0 or vein.max() >= len(self.vein_names):
            raise WiltfitError(
                f"skeleton vein indices must lie in [0, {len(self.vein_names)}); "
                f"got {vein.min()}..{vein.max()}"
            )
        bones = np.linalg.norm(rest[1:] - rest[parent[1:]], axis=1)
        if bones.size and bones.min() <= 0:
            i = int(np.argmin(bones)) + 1
            raise WiltfitError(f"skeleton joint {i} coincides with its parent (zero-length bone)")
        for a in (rest, parent, vein):
            a.setflags(write=False)
        object.__setattr__(self, "rest", rest)
        object.__setattr__(self, "parent", parent)
        object.__setattr__(self, "vein", vein)
        object.__setattr__(self, "vein_names", tuple(self.vein_names))

    @property
    def n_joints(self) -> int:
        return int(self.rest.shape[0])

    def vein_joints(self, k: int) -> Int[np.ndarray, " m"]:
        """Indices of vein ``k``'s joints root to tip, starting with the joint it grows from."""
        idx = np.nonzero(self.vein == k)[0]
        if k != 0 and idx.size:
            idx = np.concatenate([[self.parent[idx[0]]], idx])
        return idx

    @property
    def bone_lengths(self) -> Float[np.ndarray, " n"]:
        """Length of the bone ending at each joint (0 for the root), cm."""
        out = np.zeros(self.n_joints)
        out[1:] = np.linalg.norm(self.rest[1:] - self.rest[self.parent[1:]], axis=1)
        return out
