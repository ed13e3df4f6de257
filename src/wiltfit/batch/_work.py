"""What a worker runs: a chunk of rows of one size bucket fitted, and each row's folder written.

The same functions run in this process (``workers=1``) and in Dask workers. A row's folder is
built under a temporary name and renamed into place with its record (``row.json``) inside, so
it is complete or absent; a chunk that runs again after its worker died skips the rows already
recorded.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

from .._errors import WiltfitError
from ._manifest import RECORD, STATUSES, TRAITS, Manifest, ManifestRow, TemplateSpec, one_line, row_files

log = logging.getLogger("wiltfit")


@dataclass(frozen=True, eq=False)
class Unit:
    """What is fitted together: one row, or one leaf's series (its rows in time order)."""

    rows: tuple[ManifestRow, ...]
    series: str | None = None  # the series' hash; None for a single photo or point cloud

    @property
    def first(self) -> int:
        return min(r.index for r in self.rows)


def units_of(m: Manifest) -> list[Unit]:
    units = [Unit((r,)) for r in m.rows if not r.error and not r.in_series]
    for leaf, idx in m.series.items():
        if idx:
            units.append(Unit(tuple(m.rows[i] for i in idx), m.series_hash[leaf]))
    units.sort(key=lambda u: u.first)
    return units


@dataclass(frozen=True)
class Options:
    out: str | None
    solver: str
    cache: bool
    retry_errors: bool
    run: str


# ----------------------------------------------------------------------------- records
def make_record(row: ManifestRow, status: str, message: str, *, series, run: str, res=None, seconds=None) -> dict:
    import socket

    from .. import __version__

    rec = {
        "id": row.id, "line": row.line, "hash": row.hash, "series": series, "status": status, "message": message,
        "traits": None, "iou": None, "boundary_px": None, "fit_seconds": seconds,
        "photo": row.cell("photo"), "leaf": row.leaf or None, "time": row.time or None,
        **({"input": "points", "points": row.cell("points")} if row.is_points else {}),
        "worker": f"{socket.gethostname()}:{os.getpid()}",
        "finished": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        "run": run, "wiltfit_version": __version__,
    }
    if res is not None:
        if res.traits is not None:
            tr = res.traits.as_dict()
            rec["traits"] = {k: tr[k] for k in TRAITS}
        rec["iou"] = float(res.iou)
        rec["boundary_px"] = float(res.boundary_px)
    return _finite(rec)


def _finite(x):
    from ..fit._result import json_safe

    return json_safe(x)


def read_record(folder: Path) -> dict | None:
    try:
        rec = json.loads((folder / RECORD).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def is_done(rec: dict | None, row: ManifestRow, series: str | None, opt: Options, folder: Path | None) -> bool:
    """Whether ``rec`` (a row folder's record) is this row's result, so the row is not fitted
    again."""
    if not rec or rec.get("hash") != row.hash or rec.get("series") != series or rec.get("id") != row.id:
        return False
    status = rec.get("status")
    if status not in STATUSES:
        return False
    if status == "error":
        return not opt.retry_errors or rec.get("run") == opt.run
    return folder is None or all((folder / f).is_file() for f in row_files(row))


def store(opt: Options, row: ManifestRow, rec: dict, write: Callable[[Path], None] | None = None) -> dict:
    """Write ``DIR/<id>/`` atomically: ``row.json`` and, through ``write(tmp)``, the fit's
    files. A failure to write becomes the row's error, not on disk (a rerun fits it again)."""
    if opt.out is None:
        return rec
    from .. import _atomic

    folder = Path(opt.out) / row.id
    data = (json.dumps(rec, indent=1, allow_nan=False) + "\n").encode()
    try:
        if write is None:
            with _atomic.folder(folder) as tmp:
                (tmp / RECORD).write_bytes(data)
        else:
            write(data)
    except Exception as e:  # noqa: BLE001 - the batch goes on
        on_disk = read_record(folder)
        if on_disk and on_disk.get("run") == opt.run and on_disk.get("hash") == row.hash:
            return on_disk  # another run of this task (a retry) got there first
        log.debug("writing %s failed", folder, exc_info=True)
        return {**rec, "status": "error", "message": f"could not write {folder}: {one_line(e)}", "traits": None, "_unsaved": True}
    return rec


# ----------------------------------------------------------------------------- worker side
_PREPARED: set = set()
_TEMPLATES: "OrderedDict[TemplateSpec, Any]" = OrderedDict()
_TEMPLATE_CACHE = 16
#: Every template built in this process, pickled (about 1.2 MB for a scan's, loaded in about a
#: millisecond), up to this many bytes: a batch builds each row's template to find its size
#: bucket and again to fit it, and with the compilation cache off (no template cache on disk)
#: the objects kept above were too few for a batch of many templates (0.6-0.9 s a build).
_TEMPLATE_BYTES_MAX = 256 * 2**20
_PICKLED: "OrderedDict[TemplateSpec, bytes]" = OrderedDict()
_TEMPLATE_LOCK = threading.RLock()


def _prepare_process(cache: bool) -> None:
    """x64 and, unless told not to, the persistent compilation cache, as ``wiltfit fit`` sets
    them; once per process (this one, or a Dask worker)."""
    if "x64" not in _PREPARED:
        import jax

        jax.config.update("jax_enable_x64", True)
        logging.getLogger("jax").setLevel(logging.WARNING)
        _PREPARED.add("x64")
    if cache and "cache" not in _PREPARED:
        from .._cache import enable_cache

        enable_cache()
        _PREPARED.add("cache")


def _template(spec: TemplateSpec):
    """The template's LeafModel, built once per process (the last few kept). Threads may call
    it at once (a row's helper thread, the bucket threads, a Dask worker's threads): the kept
    templates are looked up and stored under a lock, a new one is built outside it."""
    import pickle

    with _TEMPLATE_LOCK:
        tpl = _TEMPLATES.get(spec)
        if tpl is not None:
            _TEMPLATES.move_to_end(spec)
            return tpl
        data = _PICKLED.get(spec)
        if data is not None:
            _PICKLED.move_to_end(spec)
    if data is not None:
        return _keep(spec, pickle.loads(data))
    from .._cache import cached_template
    from ..images import load_image

    if spec.kind == "scan":
        scan = load_image(spec.source)
        for nm, q in (("template_base", spec.base), ("template_tip", spec.tip)):
            if q is not None and not (0 <= q[0] < scan.shape[1] and 0 <= q[1] < scan.shape[0]):
                raise WiltfitError(f"{nm} {q[0]:g},{q[1]:g} lies outside the scan ({scan.shape[1]}x{scan.shape[0]} px)")
        tpl = cached_template(scan=scan, px_per_cm=spec.scale, base=spec.base, tip=spec.tip)
    else:
        tpl = cached_template(preset=spec.source, length_cm=spec.scale)
    try:
        data = pickle.dumps(tpl, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:  # noqa: BLE001 -- a speed-up only
        log.debug("template %s not kept pickled", spec, exc_info=True)
        data = None
    with _TEMPLATE_LOCK:
        if data is not None:
            _PICKLED[spec] = data
        while _PICKLED and sum(len(b) for b in _PICKLED.values()) > _TEMPLATE_BYTES_MAX:
            _PICKLED.popitem(last=False)
    return _keep(spec, tpl)


def _keep(spec: TemplateSpec, tpl):
    """``tpl``, kept among the last ``_TEMPLATE_CACHE`` templates used."""
    with _TEMPLATE_LOCK:
        _TEMPLATES[spec] = tpl
        while len(_TEMPLATES) > _TEMPLATE_CACHE:
            _TEMPLATES.popitem(last=False)
    return tpl


def bucket_of(spec: TemplateSpec, cache: bool) -> tuple:
    """``("ok", key)`` with the template's size bucket (the shapes of its padded arrays: one
    compiled solver per key), or ``("error", why)``."""
    _prepare_process(cache)
    try:
        tpl = _template(spec)
        import jax

        from ..fit._fit import layout_of

        lay = layout_of(tpl, 1)
        return ("ok", tuple(tuple(int(n) for n in a.shape) for a in jax.tree_util.tree_leaves(lay.arrays)))
    except WiltfitError as e:
        return ("error", one_line(e))
    except Exception as e:  # noqa: BLE001
        log.debug("template %s failed", spec, exc_info=True)
        return ("error", f"unexpected {type(e).__name__}: {one_line(e)}")


#: Rows of photos are fitted in a pipeline: while this thread fits one row, a helper thread
#: reads and segments the next row's photo and writes the last row's folder (its figure, GLB
#: and record). A fit keeps about 1.4 of 2 cores busy; the segmentation and the figure fill
#: the rest. False fits and writes each row in turn.
OVERLAP = True


def fit_chunk(units: Sequence[Unit], opt: Options, on_rows: Callable[[int], None] | None = None) -> list[dict]:
    """Fit a chunk (units of one size bucket) and write each row's folder; the records."""
    _prepare_process(opt.cache)
    if not OVERLAP or len(units) < 2:
        out = []
        for u in units:
            out += _fit_prepared(u, _prepared(u, opt), opt)()
            if on_rows is not None:
                on_rows(len(u.rows))
        return out
    from concurrent.futures import ThreadPoolExecutor

    out: list[dict] = []
    # one helper thread: its tasks run in the order given (the next row's photo, then the
    # last row's folder), so a row's folder is written while the row after it is fitted
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="wiltfit-rows")
    try:
        ahead = pool.submit(_prepared, units[0], opt)
        writing = None
        for i, u in enumerate(units):
            prep = ahead.result()
            if i + 1 < len(units):
                ahead = pool.submit(_prepared, units[i + 1], opt)
            finish = _fit_prepared(u, prep, opt)
            if writing is not None:
                out += _landed(writing, on_rows)
            writing = (pool.submit(finish), len(u.rows))
        out += _landed(writing, on_rows)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return out


def _landed(writing, on_rows) -> list[dict]:
    future, n = writing
    recs = future.result()
    if on_rows is not None:
        on_rows(n)
    return recs


@dataclass
class _Prepared:
    """A unit made ready by the helper thread: its records where it is done already or failed
    before its fit, else its template and (for a single photo) the photo and its view."""

    records: list | None = None
    template: Any = None
    photo: Any = None
    view: Any = None
    seconds: float = 0.0


def _prepared(u: Unit, opt: Options) -> _Prepared:
    done = _done_records(u, opt)
    if done is not None:
        return _Prepared(records=done)
    try:
        template = _template(u.rows[0].template)
    except WiltfitError as e:
        return _Prepared(records=[
            store(opt, r, make_record(r, "error", f"template: {one_line(e)}", series=u.series, run=opt.run)) for r in u.rows
        ])
    if u.series is not None or u.rows[0].is_points:
        return _Prepared(template=template)  # fitted as before, in the fitting thread
    from ..fit import photo_view

    row = u.rows[0]
    try:
        photo = _load_photo(row)
        t0 = time.perf_counter()
        view = photo_view(photo, px_per_cm=row.px_per_cm, base=row.base, view=row.view)
        return _Prepared(template=template, photo=photo, view=view, seconds=time.perf_counter() - t0)
    except Exception as e:  # noqa: BLE001 - one row's failure does not end the batch
        return _Prepared(records=[store(opt, row, make_record(row, "error", _failure(e, row), series=None, run=opt.run))])


def _fit_prepared(u: Unit, prep: _Prepared, opt: Options) -> Callable[[], list[dict]]:
    """Fit a prepared unit in this thread; what writes its folders and gives its records."""
    if prep.records is not None:
        return lambda: prep.records
    if prep.view is None:  # a series or a point cloud: fitted and written here, as before
        recs = _fit_template(u, prep.template, opt)
        return lambda: recs
    import wiltfit.fit

    row = u.rows[0]
    try:
        t0 = time.perf_counter()
        res = wiltfit.fit.fit_views([prep.view], prep.template, solver=opt.solver)
        seconds = prep.seconds + time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001 - one row's failure does not end the batch
        rec = make_record(row, "error", _failure(e, row), series=None, run=opt.run)
    else:
        return lambda: [_store_fit(opt, row, res, prep.photo, seconds, None)]
    return lambda: [store(opt, row, rec)]


def _done_records(u: Unit, opt: Options) -> list[dict] | None:
    """The unit's records where all its rows are done already (this task runs again after its
    worker died), else None."""
    if opt.out is None:
        return None
    folders = [Path(opt.out) / r.id for r in u.rows]
    recs = [read_record(f) for f in folders]
    if all(is_done(rec, r, u.series, opt, f) for rec, r, f in zip(recs, u.rows, folders)):
        return recs
    return None


def _fit_template(u: Unit, template, opt: Options) -> list[dict]:
    """A series or a point cloud's row, fitted and written."""
    if u.series is None:
        return [_fit_cloud(u.rows[0], template, opt)]
    return _fit_frames(u, template, opt)


def _failure(e: Exception, row: ManifestRow) -> str:
    """A row's one-line error: a WiltfitError's own message, anything else as unexpected (its
    traceback in the debug log)."""
    if isinstance(e, WiltfitError):
        return one_line(e)
    log.debug("row %s (%s) failed", row.id, row.source, exc_info=True)
    return f"unexpected {type(e).__name__}: {one_line(e)}"


def _load_photo(row: ManifestRow):
    from ..images import load_image

    photo = load_image(row.photo)
    H, W = photo.shape[:2]
    if row.base is not None and not (0 <= row.base[0] < W and 0 <= row.base[1] < H):
        raise WiltfitError(f"base {row.cell('base')} lies outside the photo ({W}x{H} px)")
    return photo


def _fit_cloud(row: ManifestRow, template, opt: Options) -> dict:
    """A point cloud's row: the leaf read (and picked out of a plant), fitted by
    :func:`wiltfit.fit_points`."""
    import wiltfit.fit

    from .._points_input import check_base_xyz, check_size, load_leaf_cloud

    try:
        cloud, n_read = load_leaf_cloud(row.points, unit=row.points_unit, seed_xyz=row.seed_xyz, label=row.label)
        check_size(cloud, float(template.length_cm), row.points_unit, "points_unit", "seed_xyz or label")
        check_base_xyz(row.base_xyz, cloud, float(template.length_cm), "base_xyz")
        t0 = time.perf_counter()
        res = wiltfit.fit.fit_points(cloud, template, base=row.base_xyz, solver=opt.solver)
        seconds = time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001 - one row's failure does not end the batch
        return store(opt, row, make_record(row, "error", _failure(e, row), series=None, run=opt.run))
    return _store_fit(opt, row, res, (cloud, n_read), seconds, None)


def _fit_frames(u: Unit, template, opt: Options) -> list[dict]:
    import wiltfit.fit

    from ..fit import photo_view

    recs: dict[str, dict] = {}
    good = []
    for r in u.rows:
        try:
            photo = _load_photo(r)
            good.append((r, photo, photo_view(photo, px_per_cm=r.px_per_cm, base=r.base, view=r.view)))
        except Exception as e:  # noqa: BLE001
            recs[r.id] = store(opt, r, make_record(r, "error", _failure(e, r), series=u.series, run=opt.run))
    if good:
        t0 = time.perf_counter()
        try:
            results = wiltfit.fit.fit_series([[v] for _, _, v in good], template, solver=opt.solver)
            failure = None
        except Exception as e:  # noqa: BLE001
            failure = _failure(e, good[0][0])
        seconds = (time.perf_counter() - t0) / len(good)  # a series' time, shared among its frames
        for k, (r, photo, _) in enumerate(good):
            if failure is not None:
                recs[r.id] = store(opt, r, make_record(r, "error", failure, series=u.series, run=opt.run))
            else:
                recs[r.id] = _store_fit(opt, r, results[k], photo, seconds, u.series)
    return [recs[r.id] for r in u.rows]


def _store_fit(opt: Options, row: ManifestRow, res, photo, seconds: float, series) -> dict:
    """Record a fitted row and write its folder; ``photo`` is the photo, or for a point cloud
    ``(cloud, points read)``."""
    if res.traits is None:
        rec = make_record(row, "error", "the fit produced no finite leaf shape", series=series, run=opt.run, res=res, seconds=seconds)
        return store(opt, row, rec)
    status = "fitted" if res.converged else "not_converged"
    message = "" if res.converged else one_line(res.message or res.result)
    rec = make_record(row, status, message, series=series, run=opt.run, res=res, seconds=seconds)
    if opt.out is None:
        return rec

    def write(record_bytes: bytes) -> None:
        from ..outputs import fit_summary, points_summary, write_outputs

        source = photo
        if row.is_points:
            source, n_read = photo
            summary = points_summary(
                res, row.cell("points"), row.points_unit, len(source), row.template.describe(), seconds,
                n_read=n_read, base_xyz=row.base_xyz, seed_xyz=row.seed_xyz, label=row.label,
            )
        else:
            summary = fit_summary(res, row.cell("photo"), row.view, row.px_per_cm, row.base, row.template.describe(), seconds)
        summary.update(id=row.id, manifest_line=row.line, leaf=row.leaf or None, time=row.time or None)
        write_outputs(
            Path(opt.out) / row.id, res, source, summary,
            extra={RECORD: record_bytes},
        )

    return store(opt, row, rec, write)


