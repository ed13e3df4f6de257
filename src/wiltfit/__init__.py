"""wiltfit: the venation-skeleton wilting model of Lu, Zhao & Guo (2009), fitted to photographs.

Conventions everywhere: centimetres and degrees at public boundaries, right-handed world with +Z
up, a leaf at rest flat in the XY plane with its base at the origin and its midvein along +X;
images are ``(H, W, 3)`` uint8 RGB arrays, pixel ``(u, v) = (column, row)``.
"""

from importlib.metadata import PackageNotFoundError, version as _version

from ._errors import WiltfitError as WiltfitError
from .kinematics import pose as pose
from .model import LeafModel as LeafModel
from .outline import Outline as Outline
from .traits import LeafTraits as LeafTraits, leaf_traits as leaf_traits
from .venation import Skeleton as Skeleton, VeinSpec as VeinSpec

try:
    __version__ = _version("wiltfit")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
