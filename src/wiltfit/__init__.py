"""wiltfit: the venation-skeleton wilting model of Lu, Zhao & Guo (2009), fitted to photographs.

Conventions everywhere: centimetres and degrees at public boundaries, right-handed world with +Z
up, a leaf at rest flat in the XY plane with its base at the origin and its midvein along +X;
images are ``(H, W, 3)`` uint8 RGB arrays, pixel ``(u, v) = (column, row)``.

The public names below are imported on first use, so that ``import wiltfit`` (and the command
line's ``--help``) does not pay for JAX and OpenCV until they are needed. Submodules
(``wiltfit.plotting``, ``wiltfit.export``, ...) load the same way.
"""

from importlib import import_module as _import_module
from importlib.metadata import PackageNotFoundError, version as _version
from typing import TYPE_CHECKING

from ._errors import WiltfitError as WiltfitError

# module -> the public names it provides
_EXPORTS = {
    "animate": ('Wilt', 'wilt', 'write_glb'),
    "batch": ('fit_manifest', 'read_manifest'),
    "camera": ('OrthographicCamera', 'PinholeCamera', 'gravity_in_leaf', 'leaf_rotation', 'side_camera', 'top_camera'),
    "collision": ('avoid_self_intersection', 'self_intersections'),
    "constraints": ('apply_constraints', 'constrained_pose', 'constraint_residuals'),
    "fit": ('FitResult', 'View', 'fit_batch', 'fit_photo', 'fit_points', 'fit_series', 'fit_views'),
    "images": ('load_image',),
    "kinematics": ('pose',),
    "markers": ('MarkerScale', 'detect_aruco_scale', 'estimate_camera'),
    "model": ('LeafModel',),
    "outline": ('Outline',),
    "plant": ('LeafInstance', 'Plant', 'cucumber_plant', 'strip_leaf'),
    "points": ('PointCloud', 'check_cloud', 'points_from_depth', 'read_points', 'select_leaf', 'write_points_ply'),
    "report": ('write_report',),
    "scan": ('ScanTemplate', 'template_from_scan'),
    "schedule": ('plant_schedule', 'wilting_schedule'),
    "segmentation": ('segment_components', 'segment_leaf'),
    "silhouette": ('Silhouette',),
    "traits": ('LeafTraits', 'leaf_traits'),
    "venation": ('Skeleton', 'VeinSpec'),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}

__all__ = ["WiltfitError", *sorted(_WHERE)]


def __getattr__(name: str):
    mod = _WHERE.get(name)
    if mod is not None:
        value = getattr(_import_module(f".{mod}", __name__), name)
        globals()[name] = value
        return value
    try:
        return _import_module(f".{name}", __name__)
    except ModuleNotFoundError as e:
        if e.name != f"{__name__}.{name}":
            raise
    raise AttributeError(f"module 'wiltfit' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_WHERE))


if TYPE_CHECKING:  # static analysers and IDEs see plain imports
    from .animate import Wilt as Wilt, wilt as wilt, write_glb as write_glb
    from .batch import fit_manifest as fit_manifest, read_manifest as read_manifest
    from .camera import OrthographicCamera as OrthographicCamera, PinholeCamera as PinholeCamera, gravity_in_leaf as gravity_in_leaf, leaf_rotation as leaf_rotation, side_camera as side_camera, top_camera as top_camera
    from .collision import avoid_self_intersection as avoid_self_intersection, self_intersections as self_intersections
    from .constraints import apply_constraints as apply_constraints, constrained_pose as constrained_pose, constraint_residuals as constraint_residuals
    from .fit import FitResult as FitResult, View as View, fit_batch as fit_batch, fit_photo as fit_photo, fit_points as fit_points, fit_series as fit_series, fit_views as fit_views
    from .images import load_image as load_image
    from .kinematics import pose as pose
    from .markers import MarkerScale as MarkerScale, detect_aruco_scale as detect_aruco_scale, estimate_camera as estimate_camera
    from .model import LeafModel as LeafModel
    from .outline import Outline as Outline
    from .plant import LeafInstance as LeafInstance, Plant as Plant, cucumber_plant as cucumber_plant, strip_leaf as strip_leaf
    from .points import PointCloud as PointCloud, check_cloud as check_cloud, points_from_depth as points_from_depth, read_points as read_points, select_leaf as select_leaf, write_points_ply as write_points_ply
    from .report import write_report as write_report
    from .scan import ScanTemplate as ScanTemplate, template_from_scan as template_from_scan
    from .schedule import plant_schedule as plant_schedule, wilting_schedule as wilting_schedule
    from .segmentation import segment_components as segment_components, segment_leaf as segment_leaf
    from .silhouette import Silhouette as Silhouette
    from .traits import LeafTraits as LeafTraits, leaf_traits as leaf_traits
    from .venation import Skeleton as Skeleton, VeinSpec as VeinSpec

try:
    __version__ = _version("wiltfit")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
