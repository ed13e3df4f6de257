"""Running a batch: the output folder checked, the rows grouped into chunks of one size bucket,
the chunks run here or on a Dask cluster, traits.csv written from the records.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
import uuid
from collections import OrderedDict
from pathlib import Path
from typing import Any, Iterator

from .._errors import WiltfitError
from ._manifest import BASE_COLUMNS, PENDING, TRAITS, TRAITS_CSV, Manifest, read_manifest, traits_columns
from ._work import (
    Options, Unit, bucket_of, fit_chunk, is_done, one_line, read_record, make_record, store, units_of,
)

log = logging.getLogger("wiltfit")

__all__ = ["fit_manifest", "SOLVERS", "MAX_CHUNK", "LOCAL_CHUNK", "RETRIES", "AUTO_THREADS"]

#: Rows per chunk at most (by default); a chunk is one task.
MAX_CHUNK = 16
#: Rows per chunk in this process (traits.csv is rewritten after each).
LOCAL_CHUNK = 8
#: Times a Dask task is run again after it raised (a lost worker's tasks are rescheduled anyway).
RETRIES = 2
#: traits.csv is rewritten at most this often while a batch runs, s.
REWRITE_S = 1.0
#: Threads per worker process of ``workers="auto"``: on a 2-core machine one process of two
#: threads fitted a small batch about 10 % faster than two processes of one thread (each
#: process loads the compiled solver once; see the README).
AUTO_THREADS = 2
#: How long to try reaching a scheduler given by address.
CONNECT_TIMEOUT = "20s"
#: The solvers a batch can use (:func:`wiltfit.fit_photo`'s names).
SOLVERS = ("levenberg-marquardt", "dogleg", "gauss-newton", "bfgs")


#: Threads that build a local batch's templates (to find their size buckets).
BUCKET_THREADS = min(os.cpu_count() or 1, 4)


class _InProcess:
    """Chunks run here, one after the other."""

    slots = 1
    local = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def buckets(self, specs, cache: bool) -> list:
        # every template is built here to find its bucket: BUCKET_THREADS at once (a build is
        # NumPy, OpenCV and SciPy work that leaves the GIL for much of its time)
        if BUCKET_THREADS < 2 or len(specs) < 2:
            return [bucket_of(s, cache) for s in specs]
        from concurrent.futures import ThreadPoolExecutor

        from ._work import _prepare_process

        _prepare_process(cache)
        with ThreadPoolExecutor(max_workers=BUCKET_THREADS, thread_name_prefix="wiltfit-buckets") as pool:
            return list(pool.map(lambda s: bucket_of(s, cache), specs))

    def run(self, chunks, opt: Options, on_rows) -> Iterator[tuple[list, list | BaseException]]:
        for chunk in chunks:
            yield chunk, fit_chunk(chunk, opt, on_rows)


class _OnDask:
    """Chunks are Dask tasks on a distributed cluster (a LocalCluster we start, or one the
    caller has)."""

    local = False

    def __init__(self, client, owned=()):
        self.client = client
        self.owned = list(owned)
        self.futures = []

    @property
    def slots(self) -> int:
        try:
            return max(1, sum(self.client.nthreads().values()))
        except Exception:  # noqa: BLE001
            return 1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        try:
            if self.futures:
                self.client.cancel([f for f in self.futures if not f.done()])
        finally:
            for thing in reversed(self.owned):
                try:
                    thing.close()
                except Exception:  # noqa: BLE001 - closing a cluster on the way out
                    log.debug("closing %r failed", thing, exc_info=True)
        return False

    def buckets(self, specs, cache: bool) -> list:
        if not specs:
            return []
        futs = self.client.map(bucket_of, list(specs), cache=cache, pure=False, retries=RETRIES)
        self.futures += futs
        out = []
        for f in futs:
            try:
                out.append(f.result())
            except Exception as e:  # noqa: BLE001 - a lost worker, an import error on a worker
                out.append(("error", f"on the cluster: {type(e).__name__}: {one_line(e)}"))
        return out

    def run(self, chunks, opt: Options, on_rows) -> Iterator[tuple[list, list | BaseException]]:
        from distributed import as_completed

        if not chunks:
            return
        futs = {}
        for k, chunk in enumerate(chunks):
            f = self.client.submit(fit_chunk, chunk, opt, key=f"wiltfit-chunk-{opt.run}-{k}", pure=False, retries=RETRIES)
            futs[f.key] = (f, chunk)
        self.futures += [f for f, _ in futs.values()]
        for f in as_completed([f for f, _ in futs.values()]):
            chunk = futs[f.key][1]
            try:
                yield chunk, f.result()
            except Exception as e:  # noqa: BLE001 - KilledWorker, a task that raised RETRIES times
                yield chunk, e
            on_rows(sum(len(u.rows) for u in chunk))


def _executor(workers, threads_per_worker, scheduler, auto=False):
    if scheduler is not None:
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - a dependency
            raise WiltfitError("scheduler= needs dask.distributed (pip install 'dask[distributed]')") from None
        if isinstance(scheduler, Client):
            return _OnDask(scheduler)
        if isinstance(scheduler, str):
            try:
                client = Client(scheduler, timeout=CONNECT_TIMEOUT)
            except (OSError, TimeoutError, ValueError) as e:
                raise WiltfitError(f"cannot reach the Dask scheduler at {scheduler}: {one_line(e) or type(e).__name__}") from None
            return _OnDask(client, [client])
        if hasattr(scheduler, "scheduler_address"):  # a cluster object: LocalCluster, SLURMCluster, ...
            client = Client(scheduler)
            return _OnDask(client, [client])
        raise WiltfitError(f"scheduler must be an address (tcp://HOST:PORT), a distributed.Client or a cluster; got {type(scheduler).__name__}")
    if workers == 1 and not auto:
        return _InProcess()
    from distributed import Client, LocalCluster

    cores = os.cpu_count() or 1
    threads = threads_per_worker or (AUTO_THREADS if auto else max(1, cores // workers))
    cluster = LocalCluster(
        n_workers=workers, threads_per_worker=threads, processes=True,
        dashboard_address=None, silence_logs=logging.ERROR,
    )
    client = Client(cluster)
    return _OnDask(client, [cluster, client])


def _n_workers(workers) -> int:
    if workers == "auto":
        return max(1, (os.cpu_count() or 1) // AUTO_THREADS)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise WiltfitError(f"workers must be a positive integer or 'auto'; got {workers!r}")
    return workers


# ----------------------------------------------------------------------------- the output folder
def _existing(out: Path, m: Manifest) -> dict[str, dict]:
    """The records already in ``out``; refuses (WiltfitError) a folder that holds anything but
    rows of this manifest (and its table). Writes nothing."""
    if not out.exists():
        parent = out.resolve().parent
        if not parent.is_dir():
            raise WiltfitError(f"the folder above --out does not exist: {parent}")
        if not os.access(parent, os.W_OK):
            raise WiltfitError(f"cannot write into {parent} (for --out {out})")
        return {}
    if not out.is_dir():
        raise WiltfitError(f"--out {out} exists and is not a folder")
    if not os.access(out, os.W_OK):
        raise WiltfitError(f"cannot write into --out {out}")
    ids = {r.id.casefold(): r.id for r in m.rows}
    manifest_file = m.path.resolve()
    records, other = {}, []
    for p in sorted(out.iterdir()):
        if p.name.startswith(".") or p.name in (TRAITS_CSV, *REPORT_FILES) or p.resolve() == manifest_file:
            continue
        rid = ids.get(p.name.casefold()) if p.is_dir() else None
        rec = read_record(p) if rid is not None else None
        if rec is None or rec.get("id") != p.name:
            other.append(p.name)
            continue
        records[rid] = rec
    if other:
        shown = ", ".join(other[:3]) + (f" and {len(other) - 3} more" if len(other) > 3 else "")
        raise WiltfitError(
            f"--out {out} holds {shown}, not rows of {m.path.name} (another manifest's results?); "
            "choose a new folder, or remove them"
        )
    return records


def _clean(out: Path, m: Manifest) -> None:
    """Remove what a killed run left: temporary row folders and tables (hidden names)."""
    prefixes = tuple(f".{r.id}." for r in m.rows) + (f".{TRAITS_CSV}.",)
    for p in out.iterdir():
        if p.name.startswith(prefixes):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                try:
                    p.unlink()
                except OSError:
                    pass


def _table(m: Manifest, records: dict[str, dict], *, typed: bool = False):
    """traits.csv as a DataFrame: the cells as the manifest has them, or (``typed``) with a
    ``time`` column of numbers as numbers."""
    import pandas as pd

    cols = traits_columns(m)
    numeric = (*TRAITS, "iou", "boundary_px", "fit_seconds")
    rows = []
    for r in m.rows:
        rec = records.get(r.id)
        d = {c: r.cell(c) for c in cols if c not in BASE_COLUMNS}
        d.update(id=r.id, photo=r.cell("photo"))
        if rec is None:
            d.update(status=PENDING, message="")
        else:
            d.update(status=rec["status"], message=rec.get("message") or "")
            for k in TRAITS:
                d[k] = (rec.get("traits") or {}).get(k)
            for k in ("iou", "boundary_px", "fit_seconds"):
                d[k] = rec.get(k)
        rows.append(d)
    df = pd.DataFrame(rows, columns=cols)
    for c in numeric:
        df[c] = pd.to_numeric(df[c], errors="coerce").astype(float)
    if typed and "time" in df and all(_is_number(t) for t in df["time"] if t):
        df["time"] = [float(t) if t else math.nan for t in df["time"]]
    return df


def _is_number(text: str) -> bool:
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def _write_table(out: Path, df) -> None:
    from .. import _atomic

    _atomic.write_bytes(out / TRAITS_CSV, df.to_csv(index=False, lineterminator="\n").encode())


# ----------------------------------------------------------------------------- the entry point
def fit_manifest(
    manifest: str | os.PathLike | Manifest,
    out: str | os.PathLike | None = None,
    *,
    workers: int | str = 1,
    threads_per_worker: int | None = None,
    scheduler: Any = None,
    chunk_size: int | None = None,
    retry_errors: bool = False,
    solver: str = "levenberg-marquardt",
    cache: bool = True,
    progress: bool = True,
):
    """Fit every row of a manifest; the traits table (and, with ``out``, the files of
    ``wiltfit batch``).

    Parameters
    ----------
    manifest : path or Manifest
        The CSV manifest (see :func:`read_manifest` for its columns).
    out : path, optional
        Output folder: ``out/<id>/`` per row and ``out/traits.csv``. A rerun into the same
        folder fits only the rows not done yet. Without it, nothing is written and nothing is
        resumed.
    workers : int or "auto"
        1 (default): fit in this process, no Dask. N > 1: a ``distributed.LocalCluster`` of N
        worker processes. ``"auto"``: a LocalCluster using every core, one process per
        :data:`AUTO_THREADS` cores.
    threads_per_worker : int, optional
        Threads of each LocalCluster worker (default: the cores shared among the workers;
        :data:`AUTO_THREADS` for ``"auto"``).
    scheduler : str, distributed.Client or cluster, optional
        An existing Dask cluster instead: a scheduler address (``"tcp://HOST:PORT"``), a
        client, or a cluster object (``dask_jobqueue.SLURMCluster``, ``LocalCluster``, ...).
        Its workers need wiltfit installed and must see the photos, scans and ``out`` at the
        same paths.
    chunk_size : int, optional
        Rows per task (default: a bucket's rows spread over twice the cluster's threads, at
        most :data:`MAX_CHUNK`; :data:`LOCAL_CHUNK` in this process). A leaf's series is never
        split.
    retry_errors : bool
        Fit again the rows recorded as errors by an earlier run (a photo since added).
    solver : str
        As for :func:`wiltfit.fit_photo`.
    cache : bool
        Use the persistent compilation cache (:func:`wiltfit._cache.cache_dir`).
    progress : bool
        A progress bar on stderr (rows done, rows/s, time left).

    Returns
    -------
    pandas.DataFrame
        One row per manifest row, in manifest order, with the columns of traits.csv
        (:func:`traits_columns`): ``status`` is ``fitted``, ``not_converged`` (traits and files
        written, ``message`` says why) or ``error`` (``message`` says why; traits empty).
        Traits and ``iou``, ``boundary_px``, ``fit_seconds`` are floats (NaN where absent), a
        ``time`` column of numbers is numbers; the other cells are the manifest's text.

    Raises
    ------
    WiltfitError
        When the manifest is bad (:func:`read_manifest`), ``out`` holds anything but rows of
        this manifest, an argument is wrong, or the scheduler cannot be reached; then nothing
        is written.

    Notes
    -----
    In this process (``workers=1``) the fit turns on ``jax_enable_x64`` and the persistent
    compilation cache, as ``wiltfit fit`` does; Dask workers do the same in theirs.
    """
    from tqdm.auto import tqdm

    m = manifest if isinstance(manifest, Manifest) else read_manifest(manifest)
    if scheduler is not None and workers != 1:
        raise WiltfitError("give workers= or scheduler=, not both")
    n_workers = _n_workers(workers) if scheduler is None else 1
    if threads_per_worker is not None and (isinstance(threads_per_worker, bool) or not isinstance(threads_per_worker, int) or threads_per_worker < 1):
        raise WiltfitError(f"threads_per_worker must be a positive integer; got {threads_per_worker!r}")
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise WiltfitError(f"chunk_size must be a positive integer; got {chunk_size!r}")
    if solver not in SOLVERS:
        raise WiltfitError(f"solver must be one of {', '.join(SOLVERS)}; got {solver!r}")
    out_dir = Path(out) if out is not None else None
    on_disk = _existing(out_dir, m) if out_dir is not None else {}
    opt = Options(str(out_dir) if out_dir is not None else None, solver, bool(cache), bool(retry_errors), uuid.uuid4().hex[:12])

    records: dict[str, dict] = {}
    units = []
    for u in units_of(m):
        folders = [out_dir / r.id if out_dir is not None else None for r in u.rows]
        if out_dir is not None and all(is_done(on_disk.get(r.id), r, u.series, opt, f) for r, f in zip(u.rows, folders)):
            records.update({r.id: on_disk[r.id] for r in u.rows})
        else:
            units.append(u)
    bad_rows = []
    for r in m.rows:
        if not r.error:
            continue
        series = m.series_hash.get(r.leaf) if r.in_series else None
        if is_done(on_disk.get(r.id), r, series, opt, None):
            records[r.id] = on_disk[r.id]
        else:
            bad_rows.append((r, series))
    n_before = len(records)

    executor = _executor(n_workers, threads_per_worker, scheduler, auto=workers == "auto")  # before anything is written
    with executor:
        if out_dir is not None:
            out_dir.mkdir(exist_ok=True)
            _clean(out_dir, m)
        for r, series in bad_rows:
            records[r.id] = store(opt, r, make_record(r, "error", r.error, series=series, run=opt.run))
        last = [0.0]

        def rewrite(force=False):
            if out_dir is not None and (force or time.monotonic() - last[0] >= REWRITE_S):
                _write_table(out_dir, _table(m, records))
                last[0] = time.monotonic()

        bar = tqdm(total=len(m.rows), initial=len(records), desc="wiltfit batch", unit="row", disable=not progress, dynamic_ncols=True)
        try:
            rewrite(force=True)
            # size buckets (and template errors), then chunks of one bucket each
            specs = list(OrderedDict.fromkeys(u.rows[0].template for u in units))
            keys = dict(zip(specs, executor.buckets(specs, opt.cache)))
            todo = []
            for u in units:
                kind, key = keys[u.rows[0].template]
                if kind == "error":
                    for r in u.rows:
                        records[r.id] = store(opt, r, make_record(r, "error", f"template: {key}", series=u.series, run=opt.run))
                    bar.update(len(u.rows))
                else:
                    # one compiled solver per bucket and kind of input (a photo's view, or a cloud)
                    kinds = tuple(sorted({"points" if r.is_points else r.view for r in u.rows}))
                    todo.append((u, (key, kinds)))
            chunks = _chunks(todo, chunk_size or (LOCAL_CHUNK if executor.local else None), executor.slots)
            for chunk, result in executor.run(chunks, opt, bar.update):
                if isinstance(result, BaseException):
                    why = _task_failure(result)
                    for u in chunk:
                        for r in u.rows:
                            rec = make_record(r, "error", why, series=u.series, run=opt.run)
                            records[r.id] = {**rec, "_unsaved": True}
                else:
                    for rec in result:
                        records[rec["id"]] = rec
                rewrite()
        finally:
            bar.close()
            if out_dir is not None:
                rewrite(force=True)
    if out_dir is not None:
        _clean(out_dir, m)
        _report(out_dir)
    df = _table(m, records, typed=True)
    counts = df["status"].value_counts()
    log.debug(
        "%d rows: %d fitted, %d not converged, %d errors (%d done before)", len(df), counts.get("fitted", 0),
        counts.get("not_converged", 0), counts.get("error", 0), n_before,
    )
    return df


#: What the batch report adds to the output folder (:func:`wiltfit.report.write_report`).
REPORT_FILES = ("report.html", "report_files")


def _report(out: Path) -> None:
    """``out/report.html`` for the batch; a report that cannot be made costs a warning, not the
    batch (``wiltfit report DIR`` rebuilds it)."""
    from ..report import write_report

    try:
        write_report(out)
    except Exception as e:  # the fits are written; the page is a view of them
        log.warning("%s: the batch report was not written (%s); run `wiltfit report %s`", out, e, out)


def _task_failure(e: BaseException) -> str:
    name = type(e).__name__
    if name == "KilledWorker":
        return "every worker that fitted it died (out of memory?); a rerun tries again"
    return f"its task failed: {name}: {one_line(e)}; a rerun tries again"


def _chunks(todo: list, chunk_size: int | None, slots: int) -> list[list[Unit]]:
    """Chunks of units of one bucket each, buckets in the order they first appear."""
    by: dict = OrderedDict()
    for u, key in todo:
        by.setdefault(key, []).append(u)
    chunks = []
    for us in by.values():
        n = sum(len(u.rows) for u in us)
        size = chunk_size or max(1, min(MAX_CHUNK, math.ceil(n / (2 * slots))))
        cur, rows = [], 0
        for u in us:
            cur.append(u)
            rows += len(u.rows)
            if rows >= size:
                chunks.append(cur)
                cur, rows = [], 0
        if cur:
            chunks.append(cur)
    return chunks
