"""Fitting the wilting model to photographs: per-joint t and the leaf's pose from silhouettes.

The unknowns are the leaf's pose in the photo (azimuth, inclination, roll, a scale, and per view
the pixel of the leaf base) and the per-joint wilting parameter ``t = sigmoid(z)``, in [0, 1] by
construction, ``z`` a low-dimensional profile along each vein plus a per-joint correction. In a
fit with a side view, and in a point cloud's, a side vein's ``t`` may also go below 0, down to
-0.5: the half-blade folded up along the midrib, which eq. (1) alone (a turn toward straight
down) cannot bend (see :mod:`._template`).

- :mod:`._template`: a template as padded arrays (one compiled solver per size bucket) and the
  parameter vector's layout;
- :mod:`._objective`: the residual (silhouette terms in every view, weak priors), the stages'
  settings and the compiled solver;
- :mod:`._starts`: starting poses, base pixels and wilting profiles from the silhouettes;
- :mod:`._fit`: the stage driver and the entry points (one view, several, a series, a batch);
- :mod:`._points`: the same engine fitted to a 3D point cloud (:func:`fit_points`);
- :mod:`._result`: :class:`FitResult`, rendering, IoU and the convergence judgement.
"""

from ._fit import View as View
from ._fit import fit_batch as fit_batch
from ._fit import fit_photo as fit_photo
from ._fit import fit_series as fit_series
from ._fit import fit_views as fit_views
from ._fit import guess_base as guess_base
from ._fit import photo_view as photo_view
from ._fit import prefetch as prefetch
from ._points import fit_points as fit_points
from ._result import FitResult as FitResult
from ._result import fit_quality as fit_quality
from ._result import iou as iou
from ._result import render_mask as render_mask

__all__ = ["FitResult", "View", "fit_views", "fit_photo", "fit_points", "fit_series", "fit_batch", "guess_base", "photo_view", "prefetch", "render_mask", "iou", "fit_quality"]
