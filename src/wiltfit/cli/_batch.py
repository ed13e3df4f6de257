"""``wiltfit batch``: fit every photo (or point cloud) of a CSV manifest, resumably, optionally on
a Dask cluster.

::

    wiltfit batch MANIFEST.csv --out DIR [--workers N | --scheduler tcp://HOST:PORT]

Writes ``DIR/<id>/`` per row (``row.json``, and ``fit.json``, ``overlay.png`` (``points.png`` for a
point cloud), ``leaf.glb`` for a fitted row) and ``DIR/traits.csv``, one line per manifest row in manifest order. Exit status
0 when every row was fitted; 3 when some did not converge or failed (each has its one-line
reason in traits.csv); 2 with one line on stderr and nothing written when the manifest itself is
bad. Running the same command again fits only the rows not done yet. See
:mod:`wiltfit.batch`.
"""

from __future__ import annotations

import argparse
import logging

from ._fit import one_line_error

log = logging.getLogger("wiltfit")

#: Lines of warnings about rows at the end (the rest are in traits.csv).
SHOW_ROWS = 10


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer; got {text!r}")
    return n


def _workers(text: str):
    if text == "auto":
        return text
    try:
        return _positive_int(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be a positive integer or 'auto'; got {text!r}") from None


def register(subparsers) -> None:
    from ..batch import SOLVERS

    p = subparsers.add_parser(
        "batch",
        help="fit every photo or point cloud of a CSV manifest: a folder per row and traits.csv (resumable, Dask)",
        description=(
            "Fit every row of MANIFEST (CSV with a header; columns photo, px_per_cm, and template "
            "with template_px_per_cm or preset with length_cm; optional template_base, "
            "template_tip, base, view, id, leaf, time; paths relative to the manifest's folder). "
            "A row may name a point cloud in a points column instead of a photo (optional "
            "points_unit, base_xyz, seed_xyz, label; no px_per_cm). "
            "Photo rows of one leaf are fitted as a time series in time order. Writes DIR/<id>/ per row "
            "and DIR/traits.csv; a rerun fits only the rows not done yet. Exit status 0 when every "
            "row was fitted, 3 when some were not, 2 when the manifest is bad."
        ),
    )
    p.add_argument("manifest", metavar="MANIFEST", help="CSV manifest, one row per photo or point cloud")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (a rerun into it resumes)")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=_workers, default=1, metavar="N",
        help="worker processes of a local Dask cluster; 'auto': every core, 2 threads a process (default 1: this process, no Dask)",
    )
    where.add_argument(
        "--scheduler", metavar="ADDR",
        help="address of a running Dask scheduler (tcp://HOST:PORT) whose workers fit the rows",
    )
    p.add_argument(
        "--threads-per-worker", type=_positive_int, default=None, metavar="T",
        help="threads of each --workers process (default: the cores shared among them)",
    )
    p.add_argument("--chunk-size", type=_positive_int, default=None, metavar="K", help="rows per task (default: automatic)")
    p.add_argument("--retry-errors", action="store_true", help="fit again the rows an earlier run recorded as errors")
    p.add_argument("--solver", default="levenberg-marquardt", choices=SOLVERS, help="optimistix solver (default levenberg-marquardt)")
    p.add_argument("--no-cache", action="store_true", help="do not use the persistent cache (compiled solvers, templates)")
    p.add_argument(
        "-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
        help="no progress bar; print only errors",
    )
    p.error = one_line_error(p)
    p.set_defaults(func=run)


class _QuietDask(logging.Filter):
    """Dask's own news (workers starting, connections, ...) below an error is not ours to print."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR or not record.name.startswith(("distributed", "dask", "tornado", "bokeh"))


def run(args: argparse.Namespace) -> int:
    from tqdm.contrib.logging import logging_redirect_tqdm

    from ..batch import fit_manifest

    quiet = bool(getattr(args, "quiet", False))
    root = logging.getLogger()
    level = root.level  # restored at the end: the command may run inside a longer process
    if quiet:
        root.setLevel(logging.ERROR)
    quiet_dask = _QuietDask()
    handlers = list(root.handlers)
    for h in handlers:
        h.addFilter(quiet_dask)
    try:
        with logging_redirect_tqdm(loggers=[log]):
            df = fit_manifest(
                args.manifest, args.out, workers=args.workers if args.scheduler is None else 1,
                threads_per_worker=args.threads_per_worker, scheduler=args.scheduler, chunk_size=args.chunk_size,
                retry_errors=args.retry_errors, solver=args.solver, cache=not args.no_cache, progress=not quiet,
            )
    finally:
        for h in handlers:
            h.removeFilter(quiet_dask)
        root.setLevel(level)
    for status, what in (("error", "error"), ("not_converged", "not converged")):
        bad = df[df["status"] == status]
        for _, r in bad.head(SHOW_ROWS).iterrows():
            log.warning("%s: %s: %s", r["id"], what, r["message"])
        if len(bad) > SHOW_ROWS:
            log.warning("... and %d more rows %s (see traits.csv)", len(bad) - SHOW_ROWS, what)
    counts = df["status"].value_counts()
    n_ok = int(counts.get("fitted", 0))
    log.info(
        "%s: %d of %d rows fitted, %d not converged, %d errors; traits in %s",
        args.out, n_ok, len(df), int(counts.get("not_converged", 0)), int(counts.get("error", 0)),
        f"{args.out}/traits.csv",
    )
    return 0 if n_ok == len(df) else 3
