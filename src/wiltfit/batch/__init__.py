"""Fitting a manifest of photos (and point clouds): resumable, in this process or on a Dask cluster.

A *manifest* is a CSV file with a header line and one row per photo or point cloud
(:func:`read_manifest`). :func:`fit_manifest` fits every row (a photo with
:func:`wiltfit.fit_photo`, a cloud with :func:`wiltfit.fit_points`) and, given an output folder
``DIR``, writes

- ``DIR/<id>/`` for each row, built under a temporary name and renamed into place (so it is
  complete or absent): ``row.json``, the row's record (status, message, traits, a hash of the
  manifest row, ...), and for a row that was fitted, converged or not, ``fit.json``,
  ``overlay.png`` (``points.png`` for a cloud) and ``leaf.glb`` as ``wiltfit fit`` writes them;
- ``DIR/traits.csv``: one line per manifest row, in manifest order (:func:`traits_columns`),
  rewritten atomically as chunks finish and at the end.

**Resuming.** A rerun with the same manifest and DIR fits only the rows without a matching
record: a record matches when its hash is that of the row's cells now (a changed row is fitted
again), for a series also the hash of every row of its leaf. Error rows are recorded too and are
not retried unless their row changed or ``retry_errors=True``. A DIR that holds anything but
rows of this manifest (another manifest's results) is refused.

**Work.** Rows are grouped by their template's size bucket (the padded array shapes that one
compiled solver serves, :mod:`wiltfit.fit._template`) and view (or point cloud), and cut into
chunks of one bucket, the rows of one leaf's series always together: a worker compiles a
bucket's solver once (or loads it from the persistent compilation cache) and fits every row of
its chunks with it. Chunks run in this process (``workers=1``), on a
``distributed.LocalCluster`` of ``workers`` processes, or on an existing cluster
(``scheduler=``). Workers write the row folders into DIR directly; a chunk that runs again (its
worker died) skips the rows already recorded, so no row is written twice and none half.
"""


from ._manifest import BASE_COLUMNS as BASE_COLUMNS
from ._manifest import COLUMNS as COLUMNS
from ._manifest import STATUSES as STATUSES
from ._manifest import TRAITS_CSV as TRAITS_CSV
from ._manifest import Manifest as Manifest
from ._manifest import ManifestRow as ManifestRow
from ._manifest import TemplateSpec as TemplateSpec
from ._manifest import read_manifest as read_manifest
from ._manifest import traits_columns as traits_columns
from ._run import SOLVERS as SOLVERS
from ._run import fit_manifest as fit_manifest

__all__ = [
    "fit_manifest", "read_manifest", "traits_columns", "Manifest", "ManifestRow", "TemplateSpec",
    "STATUSES", "BASE_COLUMNS", "COLUMNS", "TRAITS_CSV", "SOLVERS",
]
