"""Leaf outlines (paper §4.1): two boundary curves and a midvein, in the leaf frame.

An :class:`Outline` is what every later stage starts from. Coordinates are centimetres, the leaf
flat in the XY plane with its base (petiole junction) at the origin and its tip at ``(L, 0)`` on
+X; +Y is the leaf's left.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Float

from ._errors import WiltfitError

__all__ = ["Outline"]


@dataclass(frozen=True, eq=False)
class Outline:
    """A leaf outline: two boundary curves from base to tip and a midvein curve.

    Attributes
    ----------
    left : (a, 2) float
        Boundary on the +Y side, from the base ``(0, 0)`` to the tip ``(L, 0)``, cm.
    right : (b, 2) float
        Boundary on the -Y side, from the base to the tip, cm.
    midvein : (m, 2) float
        Midvein feature points from the base to the tip, cm.
    name : str
        A label (preset name, scan file name) carried into outputs.
    """

    left: Float[np.ndarray, "a 2"]
    right: Float[np.ndarray, "b 2"]
    midvein: Float[np.ndarray, "m 2"]
    name: str = field(default="leaf")

    def __post_init__(self):
        for nm in ("left", "right", "midvein"):
            a = np.asarray(getattr(self, nm), dtype=float)
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 2:
                raise WiltfitError(f"outline {nm} must have shape (k, 2) with k >= 2; got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise WiltfitError(f"outline {nm} contains NaN or infinite coordinates")
            a.setflags(write=False)
            object.__setattr__(self, nm, a)

    @property
    def base(self) -> Float[np.ndarray, "2"]:
        """The leaf base (petiole junction), normally ``(0, 0)``."""
        return self.midvein[0]

    @property
    def tip(self) -> Float[np.ndarray, "2"]:
        """The leaf tip, normally ``(L, 0)``."""
        return self.midvein[-1]

    @property
    def length(self) -> float:
        """Straight base-to-tip distance, cm."""
        return float(np.linalg.norm(self.tip - self.base))

    def polygon(self) -> Float[np.ndarray, "p 2"]:
        """The closed boundary as one counter-clockwise ring (first point not repeated).

        Goes base → along ``right`` → tip → back along ``left`` → (base).
        """
        ring = np.concatenate([self.right, self.left[::-1][1:-1]], axis=0)
        return ring

    @property
    def area(self) -> float:
        """Area enclosed by the boundary, cm²."""
        x, y = self.polygon().T
        return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
