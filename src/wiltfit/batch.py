"""Fitting a manifest of photos: resumable, in this process or on a Dask cluster.

A *manifest* is a CSV file with a header line and one row per photo (:func:`read_manifest`).
:func:`fit_manifest` fits every row and, given an output folder ``DIR``, writes

- ``DIR/<id>/`` for each row, built under a temporary name and renamed into place (so it is
  complete or absent): ``row.json``, the row's record (status, message, traits, a hash of the
  manifest row, ...), and for a row that was fitted, converged or not, ``fit.json``,
  ``overlay.png`` and ``leaf.glb`` as ``wiltfit fit`` writes them;
- ``DIR/traits.csv``: one line per manifest row, in manifest order (:func:`traits_columns`),
  rewritten atomically as chunks finish and at the end.

**Resuming.** A rerun with the same manifest and DIR fits only the rows without a matching
record: a record matches when its hash is that of the row's cells now (a changed row is fitted
again), for a series also the hash of every row of its leaf. Error rows are recorded too and are
not retried unless their row changed or ``retry_errors=True``. A DIR that holds anything but
rows of this manifest (another manifest's results) is refused.

**Work.** Rows are grouped by their template's size bucket (the padded array shapes that one
compiled solver serves, :mod:`wiltfit.fit._template`) and view, and cut into chunks of one
bucket, the rows of one leaf's series always together: a worker compiles a bucket's solver once
(or loads it from the persistent compilation cache) and fits every row of its chunks with it.
Chunks run in this process (``workers=1``), on a ``distributed.LocalCluster`` of ``workers``
processes, or on an existing cluster (``scheduler=``). Workers write the row folders into DIR
directly; a chunk that runs again (its worker died) skips the rows already recorded, so no row
is written twice and none half.
"""

from __future__ import annotations

import csv
import difflib
import hashlib
import io
import json
import logging
import math
import os
import re
import shutil
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from ._errors import WiltfitError

log = logging.getLogger("wiltfit")

__all__ = ["fit_manifest", "read_manifest", "traits_columns", "Manifest", "ManifestRow", "STATUSES"]

#: The statuses of a row in traits.csv once a batch has finished. While it runs, rows not yet
#: done read ``pending``.
STATUSES = ("fitted", "not_converged", "error")
PENDING = "pending"
#: Traits columns of traits.csv (units in the names).
TRAITS = ("tip_drop_cm", "droop_angle_deg", "projected_area_cm2", "projected_area_ratio")
#: The first columns of traits.csv, always; ``leaf`` and ``time`` follow when the manifest has
#: them, then the manifest's other columns, carried through.
BASE_COLUMNS = ("id", "status", "message", *TRAITS, "iou", "boundary_px", "fit_seconds", "photo")
#: The record of a row, inside its folder.
RECORD = "row.json"
#: What a fitted row's folder holds.
ROW_FILES = ("fit.json", "overlay.png", "leaf.glb", RECORD)
TRAITS_CSV = "traits.csv"

#: Manifest columns wiltfit reads.
COLUMNS = (
    "photo", "template", "template_px_per_cm", "template_base", "template_tip", "preset", "length_cm",
    "px_per_cm", "base", "view", "id", "leaf", "time",
)
#: The cells a row's hash covers: everything that changes its fit (not its id, which names the
#: folder the record lies in, nor the columns carried through).
_HASHED = tuple(c for c in COLUMNS if c != "id")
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
#: The solvers a batch can use (:func:`wiltfit.fit_photo`'s names).
SOLVERS = ("levenberg-marquardt", "dogleg", "gauss-newton", "bfgs")

_ID_BAD = re.compile(r'[\x00-\x1f/\\<>:"|?*]')


# ----------------------------------------------------------------------------- the manifest
@dataclass(frozen=True)
class TemplateSpec:
    """A row's template: a flat scan (``kind="scan"``, ``source`` its absolute path, ``scale``
    its px/cm, optional base and tip pixels) or a preset (``source`` its name, ``scale`` the
    length in cm)."""

    kind: str
    source: str
    scale: float
    base: tuple[float, float] | None = None
    tip: tuple[float, float] | None = None
    cell: str = ""  # the manifest's cell, for fit.json

    def describe(self) -> dict:
        if self.kind == "scan":
            return {"scan": self.cell, "px_per_cm": self.scale}
        return {"preset": self.source, "length_cm": self.scale}


@dataclass(frozen=True, eq=False)
class ManifestRow:
    """One manifest row, read and checked.

    Attributes
    ----------
    index : int
        Position among the data rows, from 0.
    line : int
        Line of the manifest file it starts on (the header is line 1).
    id : str
        Its output folder's name.
    cells : dict
        Every cell, by column name (stripped).
    hash : str
        Hash of the cells that change its fit.
    photo : str or None
        Absolute path of the photo.
    template : TemplateSpec or None
    px_per_cm : float or None
        Photo scale, px/cm.
    base : (u, v) or None
        Leaf base pixel in the photo, a hint.
    view : {"side", "top"}
    error : str
        Why the row cannot be fitted ("" when it can).
    """

    index: int
    line: int
    id: str
    cells: dict = field(repr=False)
    hash: str
    photo: str | None = None
    template: TemplateSpec | None = None
    px_per_cm: float | None = None
    base: tuple[float, float] | None = None
    view: str = "side"
    error: str = ""

    def cell(self, name: str) -> str:
        return self.cells.get(name, "")

    @property
    def leaf(self) -> str:
        return self.cell("leaf")

    @property
    def time(self) -> str:
        return self.cell("time")


@dataclass(frozen=True, eq=False)
class Manifest:
    """A read manifest: its rows in file order and, per leaf, its series.

    Attributes
    ----------
    path : Path
    columns : tuple of str
        Column names, as in the header (lower case).
    rows : tuple of ManifestRow
    series : dict
        Leaf name -> indices of its rows that can be fitted, in time order.
    series_hash : dict
        Leaf name -> hash of all its rows (a series is fitted again when any of them changes).
    """

    path: Path
    columns: tuple[str, ...]
    rows: tuple[ManifestRow, ...]
    series: dict = field(default_factory=dict, repr=False)
    series_hash: dict = field(default_factory=dict, repr=False)

    @property
    def extra(self) -> tuple[str, ...]:
        """The columns wiltfit does not read, carried through to traits.csv."""
        return tuple(c for c in self.columns if c not in COLUMNS)


def traits_columns(manifest: Manifest) -> list[str]:
    """The columns of ``manifest``'s traits.csv: :data:`BASE_COLUMNS`, then ``leaf`` and
    ``time`` when the manifest has them, then its other columns."""
    cols = list(BASE_COLUMNS)
    cols += [c for c in ("leaf", "time") if c in manifest.columns]
    return cols + list(manifest.extra)


def _one_line(e: BaseException | str) -> str:
    return " ".join(str(e).split())


def _short_hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, ensure_ascii=True).encode()).hexdigest()[:16]


def read_manifest(path: str | os.PathLike) -> Manifest:
    """Read and check a manifest: a CSV file, a header line, one row per photo.

    Columns (names in any case; the order does not matter):

    ``photo``
        Path of the photo, relative to the manifest's folder (or absolute).
    ``template`` and ``template_px_per_cm``, or ``preset`` and ``length_cm``
        The leaf's template: a flat top-view scan and its scale (px/cm), or a preset
        (``cucumber``, ``watermelon``) and the leaf's length (cm). One pair or the other.
    ``px_per_cm``
        The photo's scale, px/cm.
    ``template_base``, ``template_tip``, ``base`` (optional)
        Pixels ``"u,v"``: the leaf base and tip in the scan, the leaf base in the photo (found
        when empty).
    ``view`` (optional)
        ``side`` (default) or ``top``.
    ``id`` (optional)
        The row's output folder name; by default the photo's file name without its extension,
        made unique with ``_2``, ``_3``, ...
    ``leaf``, ``time`` (optional)
        Rows of one leaf are a time series, fitted in ``time`` order (numbers, or ISO dates
        such as ``2024-05-01T14:30``; without a ``time`` column, in manifest order), each frame
        starting from the previous one's fit.

    Other columns are carried through to traits.csv.

    Raises
    ------
    WiltfitError
        When the manifest itself is bad: a missing or unreadable file, no header, a missing
        column, both or neither of ``template`` and ``preset``, a duplicate or unusable id, no
        rows. A bad cell (a number that is not one, a bad pixel or view) is no error here: that
        row's ``error`` says why, and the batch records it.
    """
    p = Path(path)
    if not p.is_file():
        raise WiltfitError(f"manifest {p}: no such file" if not p.exists() else f"manifest {p} is not a file")
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise WiltfitError(f"manifest {p} is not UTF-8 text (save it as CSV UTF-8)") from None
    except OSError as e:
        raise WiltfitError(f"cannot read manifest {p}: {e.strerror or e}") from None
    try:
        records = [(r, n) for r, n in _csv_records(text)]
    except csv.Error as e:
        raise WiltfitError(f"manifest {p} is not valid CSV: {e}") from None
    if not records:
        raise WiltfitError(f"manifest {p} is empty; it needs a header line (photo,px_per_cm,preset,length_cm,...) and rows")
    header, _ = records[0]
    names = [h.strip().lower() for h in header]
    if not any(n in COLUMNS for n in names):
        if len(names) == 1 and any(s in header[0] for s in (";", "\t")):
            raise WiltfitError(f"manifest {p}: columns must be separated by commas; got {header[0][:60]!r}")
        raise WiltfitError(
            f"manifest {p} has no header line: its first line must name the columns "
            f"(photo, px_per_cm, template and template_px_per_cm or preset and length_cm, ...); got {','.join(header)[:80]!r}"
        )
    data = records[1:]
    # an unnamed column is allowed only when it is empty (a trailing comma)
    keep = []
    for k, n in enumerate(names):
        if n:
            keep.append(k)
        elif any(k < len(r) and r[k].strip() for r, _ in data):
            raise WiltfitError(f"manifest {p}: column {k + 1} has values but no name in the header")
    names_kept = [names[k] for k in keep]
    dup = sorted({n for n in names_kept if names_kept.count(n) > 1})
    if dup:
        raise WiltfitError(f"manifest {p}: column {dup[0]!r} appears more than once in the header")
    _check_columns(p, names_kept)
    if not data:
        raise WiltfitError(f"manifest {p} has a header but no rows")

    base_dir = p.resolve().parent
    rows: list[ManifestRow] = []
    explicit: dict[str, int] = {}
    for i, (r, line) in enumerate(data):
        cells = {names[k]: (r[k].strip() if k < len(r) else "") for k in keep}
        rid = cells.get("id", "")
        if rid:
            problem = _bad_id(rid)
            if problem:
                raise WiltfitError(f"manifest {p}, line {line}: id {rid!r} {problem}")
            other = explicit.get(rid.casefold())
            if other is not None:
                raise WiltfitError(f"manifest {p}: id {rid!r} appears twice (lines {other} and {line}); ids name the output folders")
            explicit[rid.casefold()] = line
        extra_cells = len(r) > len(names) and any(c.strip() for c in r[len(names):])
        rows.append(_parse_row(i, line, cells, base_dir, extra_cells, len(r), len(names)))
    rows = _default_ids(rows, explicit)
    return _with_series(Manifest(p, tuple(names_kept), tuple(rows)))


def _csv_records(text: str):
    """(cells, line number) of every non-blank record."""
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    line = 1
    for rec in reader:
        if any(c.strip() for c in rec):
            yield rec, line
        line = reader.line_num + 1


def _check_columns(p: Path, names: list[str]) -> None:
    have = set(names)
    for col in ("photo", "px_per_cm"):
        if col not in have:
            raise WiltfitError(f"manifest {p} has no {col!r} column{_did_you_mean(col, names)}")
    if ("template" in have) == ("preset" in have):
        what = "both" if "template" in have else "neither"
        raise WiltfitError(
            f"manifest {p} has {what} of the columns 'template' and 'preset': give a scan per row "
            "(template, template_px_per_cm) or a preset (preset, length_cm), one or the other"
        )
    if "template" in have:
        if "template_px_per_cm" not in have:
            raise WiltfitError(f"manifest {p} has a 'template' column but no 'template_px_per_cm' (the scans' px/cm)")
        if "length_cm" in have:
            raise WiltfitError(f"manifest {p}: 'length_cm' goes with 'preset'; a scan's length comes from 'template_px_per_cm'")
    else:
        if "length_cm" not in have:
            raise WiltfitError(f"manifest {p} has a 'preset' column but no 'length_cm' (the leaves' length, cm)")
        wrong = [c for c in ("template_px_per_cm", "template_base", "template_tip") if c in have]
        if wrong:
            raise WiltfitError(f"manifest {p}: {wrong[0]!r} goes with 'template', not 'preset'")
    outputs = set(BASE_COLUMNS) - set(COLUMNS)
    for n in names:
        if n in outputs:
            raise WiltfitError(f"manifest {p}: column {n!r} is one traits.csv writes; rename it")
        if n not in COLUMNS:
            hint = _did_you_mean(n, COLUMNS, cutoff=0.8)
            if hint:
                raise WiltfitError(f"manifest {p}: unknown column {n!r}{hint}")


def _did_you_mean(name: str, choices, cutoff: float = 0.6) -> str:
    close = difflib.get_close_matches(name, [c for c in choices if c != name], n=1, cutoff=cutoff)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _bad_id(rid: str) -> str:
    if rid in (".", "..") or rid.startswith("."):
        return "may not start with a dot"
    if _ID_BAD.search(rid):
        return 'may not contain / \\ < > : " | ? * or control characters'
    if len(rid) > 200:
        return "is longer than 200 characters"
    if rid.casefold() == TRAITS_CSV:
        return f"is the name of the table ({TRAITS_CSV})"
    return ""


def _default_ids(rows: list[ManifestRow], explicit: dict[str, int]) -> list[ManifestRow]:
    """Rows without an id get their photo's stem, made unique (case-insensitively, so that the
    folders also differ on a file system that ignores case)."""
    taken = set(explicit)
    counts: dict[str, int] = {}
    out = []
    for r in rows:
        if r.id:
            out.append(r)
            continue
        photo = r.cell("photo")
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(photo.replace("\\", "/")).stem).lstrip(".") or "row"
        if stem.casefold() == TRAITS_CSV:
            stem = stem + "_"
        k = counts.get(stem.casefold(), 0)
        name = stem
        while name.casefold() in taken:
            k += 1
            name = f"{stem}_{k + 1}" if k else stem
        counts[stem.casefold()] = k
        taken.add(name.casefold())
        out.append(replace(r, id=name))
    return out


def _number(cells: dict, col: str, unit: str) -> float:
    text = cells.get(col, "")
    if not text:
        raise WiltfitError(f"{col} is empty")
    try:
        x = float(text)
    except ValueError:
        raise WiltfitError(f"{col} must be a number ({unit}); got {text!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise WiltfitError(f"{col} must be positive and finite ({unit}); got {text!r}")
    return x


def _pixel(cells: dict, col: str) -> tuple[float, float] | None:
    text = cells.get(col, "")
    if not text:
        return None
    try:
        u, v = (float(x) for x in text.split(","))
    except ValueError:
        raise WiltfitError(f"{col} must be a pixel \"u,v\" (column,row); got {text!r}") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise WiltfitError(f"{col} must be finite; got {text!r}")
    return (u, v)


def _parse_row(i, line, cells, base_dir: Path, extra_cells: bool, n_cells: int, n_cols: int) -> ManifestRow:
    h = _short_hash([[c, cells[c]] for c in _HASHED if c in cells])
    row = ManifestRow(i, line, cells.get("id", ""), cells, h)
    try:
        if extra_cells:
            raise WiltfitError(f"the row has {n_cells} cells but the header {n_cols} columns")
        photo = cells.get("photo", "")
        if not photo:
            raise WiltfitError("photo is empty")
        photo_path = str(_resolve(photo, base_dir))
        px = _number(cells, "px_per_cm", "px/cm")
        base = _pixel(cells, "base")
        view = cells.get("view", "").lower() or "side"
        if view not in ("side", "top"):
            raise WiltfitError(f"view must be 'side' or 'top'; got {cells['view']!r}")
        if "template" in cells:
            scan = cells["template"]
            if not scan:
                raise WiltfitError("template is empty")
            spec = TemplateSpec(
                "scan", str(_resolve(scan, base_dir)), _number(cells, "template_px_per_cm", "px/cm"),
                _pixel(cells, "template_base"), _pixel(cells, "template_tip"), scan,
            )
        else:
            name = cells.get("preset", "")
            if not name:
                raise WiltfitError("preset is empty")
            spec = TemplateSpec("preset", name, _number(cells, "length_cm", "cm"), cell=name)
    except WiltfitError as e:
        return replace(row, error=_one_line(e))
    return replace(row, photo=photo_path, template=spec, px_per_cm=px, base=base, view=view)


def _resolve(cell: str, base_dir: Path) -> Path:
    q = Path(os.path.expanduser(cell))
    return q if q.is_absolute() else base_dir / q


def _time_key(text: str):
    try:
        x = float(text)
        if math.isfinite(x):
            return ("number", x)
    except ValueError:
        pass
    try:
        d = datetime.fromisoformat(text)
    except ValueError:
        return None
    if d.tzinfo is not None:
        d = d.astimezone(timezone.utc).replace(tzinfo=None)
    return ("date", d)


def _with_series(m: Manifest) -> Manifest:
    """Group the rows of each leaf into a series in time order; rows whose time cannot order
    them become error rows."""
    rows = list(m.rows)
    by_leaf: dict[str, list[int]] = OrderedDict()
    for r in rows:
        if r.leaf:
            by_leaf.setdefault(r.leaf, []).append(r.index)
    has_time = "time" in m.columns
    series, hashes = {}, {}
    for leaf, idx in by_leaf.items():
        hashes[leaf] = _short_hash([rows[i].hash for i in idx])
        good = [i for i in idx if not rows[i].error]
        if has_time:
            keys = {}
            for i in good:
                t = rows[i].time
                k = _time_key(t) if t else None
                if k is None:
                    why = "time is empty" if not t else f"time must be a number or an ISO date; got {t!r}"
                    rows[i] = replace(rows[i], error=f"{why} (leaf {leaf!r} is a series ordered by time)")
                else:
                    keys[i] = k
            good = [i for i in good if i in keys]
            kinds = {keys[i][0] for i in good}
            if len(kinds) > 1:
                for i in good:
                    rows[i] = replace(rows[i], error=f"the times of leaf {leaf!r} mix numbers and dates")
                good = []
            good.sort(key=lambda i: keys[i][1])  # stable: equal times keep the manifest's order
        specs = {rows[i].template for i in good}
        if len(specs) > 1:
            for i in good:
                rows[i] = replace(rows[i], error=f"the rows of leaf {leaf!r} name different templates; a series has one")
            good = []
        series[leaf] = tuple(good)
    return replace(m, rows=tuple(rows), series=series, series_hash=hashes)


# ----------------------------------------------------------------------------- units of work
@dataclass(frozen=True, eq=False)
class _Unit:
    """What is fitted together: one row, or one leaf's series (its rows in time order)."""

    rows: tuple[ManifestRow, ...]
    series: str | None = None  # the series' hash; None for a single photo

    @property
    def first(self) -> int:
        return min(r.index for r in self.rows)


def _units(m: Manifest) -> list[_Unit]:
    units = [_Unit((r,)) for r in m.rows if not r.error and not r.leaf]
    for leaf, idx in m.series.items():
        if idx:
            units.append(_Unit(tuple(m.rows[i] for i in idx), m.series_hash[leaf]))
    units.sort(key=lambda u: u.first)
    return units


@dataclass(frozen=True)
class _Options:
    out: str | None
    solver: str
    cache: bool
    retry_errors: bool
    run: str


# ----------------------------------------------------------------------------- records
def _record(row: ManifestRow, status: str, message: str, *, series, run: str, res=None, seconds=None) -> dict:
    import socket

    from . import __version__

    rec = {
        "id": row.id, "line": row.line, "hash": row.hash, "series": series, "status": status, "message": message,
        "traits": None, "iou": None, "boundary_px": None, "fit_seconds": seconds,
        "photo": row.cell("photo"), "leaf": row.leaf or None, "time": row.time or None,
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
    from .cli._fit import _finite as f

    return f(x)


def _read_record(folder: Path) -> dict | None:
    try:
        rec = json.loads((folder / RECORD).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _is_done(rec: dict | None, row: ManifestRow, series: str | None, opt: _Options, folder: Path | None) -> bool:
    """Whether ``rec`` (a row folder's record) is this row's result, so the row is not fitted
    again."""
    if not rec or rec.get("hash") != row.hash or rec.get("series") != series or rec.get("id") != row.id:
        return False
    status = rec.get("status")
    if status not in STATUSES:
        return False
    if status == "error":
        return not opt.retry_errors or rec.get("run") == opt.run
    return folder is None or all((folder / f).is_file() for f in ROW_FILES)


def _store(opt: _Options, row: ManifestRow, rec: dict, write: Callable[[Path], None] | None = None) -> dict:
    """Write ``DIR/<id>/`` atomically: ``row.json`` and, through ``write(tmp)``, the fit's
    files. A failure to write becomes the row's error, not on disk (a rerun fits it again)."""
    if opt.out is None:
        return rec
    from . import _atomic

    folder = Path(opt.out) / row.id
    data = (json.dumps(rec, indent=1, allow_nan=False) + "\n").encode()
    try:
        if write is None:
            with _atomic.folder(folder) as tmp:
                (tmp / RECORD).write_bytes(data)
        else:
            write(data)
    except Exception as e:  # noqa: BLE001 - the batch goes on
        on_disk = _read_record(folder)
        if on_disk and on_disk.get("run") == opt.run and on_disk.get("hash") == row.hash:
            return on_disk  # another run of this task (a retry) got there first
        log.debug("writing %s failed", folder, exc_info=True)
        return {**rec, "status": "error", "message": f"could not write {folder}: {_one_line(e)}", "traits": None, "_unsaved": True}
    return rec


# ----------------------------------------------------------------------------- worker side
_PREPARED: set = set()
_TEMPLATES: "OrderedDict[TemplateSpec, Any]" = OrderedDict()
_TEMPLATE_CACHE = 16


def _prepare_process(cache: bool) -> None:
    """x64 and, unless told not to, the persistent compilation cache, as ``wiltfit fit`` sets
    them; once per process (this one, or a Dask worker)."""
    if "x64" not in _PREPARED:
        import jax

        jax.config.update("jax_enable_x64", True)
        logging.getLogger("jax").setLevel(logging.WARNING)
        _PREPARED.add("x64")
    if cache and "cache" not in _PREPARED:
        from ._cache import enable_cache

        enable_cache()
        _PREPARED.add("cache")


def _template(spec: TemplateSpec):
    """The template's LeafModel, built once per process (the last few kept)."""
    tpl = _TEMPLATES.get(spec)
    if tpl is not None:
        _TEMPLATES.move_to_end(spec)
        return tpl
    from .images import load_image
    from .model import LeafModel

    if spec.kind == "scan":
        scan = load_image(spec.source)
        for nm, q in (("template_base", spec.base), ("template_tip", spec.tip)):
            if q is not None and not (0 <= q[0] < scan.shape[1] and 0 <= q[1] < scan.shape[0]):
                raise WiltfitError(f"{nm} {q[0]:g},{q[1]:g} lies outside the scan ({scan.shape[1]}x{scan.shape[0]} px)")
        tpl = LeafModel.from_scan(scan, px_per_cm=spec.scale, base=spec.base, tip=spec.tip)
    else:
        tpl = LeafModel.from_preset(spec.source, length_cm=spec.scale)
    _TEMPLATES[spec] = tpl
    while len(_TEMPLATES) > _TEMPLATE_CACHE:
        _TEMPLATES.popitem(last=False)
    return tpl


def _bucket_of(spec: TemplateSpec, cache: bool) -> tuple:
    """``("ok", key)`` with the template's size bucket (the shapes of its padded arrays: one
    compiled solver per key), or ``("error", why)``."""
    _prepare_process(cache)
    try:
        tpl = _template(spec)
        import jax

        from .fit._fit import _layout

        lay = _layout(tpl, 1)
        return ("ok", tuple(tuple(int(n) for n in a.shape) for a in jax.tree_util.tree_leaves(lay.arrays)))
    except WiltfitError as e:
        return ("error", _one_line(e))
    except Exception as e:  # noqa: BLE001
        log.debug("template %s failed", spec, exc_info=True)
        return ("error", f"unexpected {type(e).__name__}: {_one_line(e)}")


def _fit_chunk(units: Sequence[_Unit], opt: _Options, on_rows: Callable[[int], None] | None = None) -> list[dict]:
    """Fit a chunk (units of one size bucket) and write each row's folder; the records."""
    _prepare_process(opt.cache)
    out = []
    for u in units:
        out += _fit_unit(u, opt)
        if on_rows is not None:
            on_rows(len(u.rows))
    return out


def _fit_unit(u: _Unit, opt: _Options) -> list[dict]:
    if opt.out is not None:
        folders = [Path(opt.out) / r.id for r in u.rows]
        recs = [_read_record(f) for f in folders]
        if all(_is_done(rec, r, u.series, opt, f) for rec, r, f in zip(recs, u.rows, folders)):
            return recs  # done already (this task runs again after its worker died)
    try:
        template = _template(u.rows[0].template)
    except WiltfitError as e:
        return [_store(opt, r, _record(r, "error", f"template: {_one_line(e)}", series=u.series, run=opt.run)) for r in u.rows]
    if u.series is None:
        return [_fit_single(u.rows[0], template, opt)]
    return _fit_frames(u, template, opt)


def _unexpected(e: Exception, row: ManifestRow) -> str:
    log.debug("row %s (%s) failed", row.id, row.cell("photo"), exc_info=True)
    return f"unexpected {type(e).__name__}: {_one_line(e)}"


def _load_photo(row: ManifestRow):
    from .images import load_image

    photo = load_image(row.photo)
    H, W = photo.shape[:2]
    if row.base is not None and not (0 <= row.base[0] < W and 0 <= row.base[1] < H):
        raise WiltfitError(f"base {row.cell('base')} lies outside the photo ({W}x{H} px)")
    return photo


def _fit_single(row: ManifestRow, template, opt: _Options) -> dict:
    import wiltfit.fit

    try:
        photo = _load_photo(row)
        t0 = time.perf_counter()
        res = wiltfit.fit.fit_photo(
            photo, template=template, px_per_cm=row.px_per_cm, base=row.base, view=row.view, solver=opt.solver
        )
        seconds = time.perf_counter() - t0
    except WiltfitError as e:
        return _store(opt, row, _record(row, "error", _one_line(e), series=None, run=opt.run))
    except Exception as e:  # noqa: BLE001 - one row's failure does not end the batch
        return _store(opt, row, _record(row, "error", _unexpected(e, row), series=None, run=opt.run))
    return _store_fit(opt, row, res, photo, seconds, None)


def _fit_frames(u: _Unit, template, opt: _Options) -> list[dict]:
    import wiltfit.fit

    from .fit import photo_view

    recs: dict[str, dict] = {}
    good = []
    for r in u.rows:
        try:
            photo = _load_photo(r)
            good.append((r, photo, photo_view(photo, px_per_cm=r.px_per_cm, base=r.base, view=r.view)))
        except WiltfitError as e:
            recs[r.id] = _store(opt, r, _record(r, "error", _one_line(e), series=u.series, run=opt.run))
        except Exception as e:  # noqa: BLE001
            recs[r.id] = _store(opt, r, _record(r, "error", _unexpected(e, r), series=u.series, run=opt.run))
    if good:
        t0 = time.perf_counter()
        try:
            results = wiltfit.fit.fit_series([[v] for _, _, v in good], template, solver=opt.solver)
            failure = None
        except WiltfitError as e:
            failure = _one_line(e)
        except Exception as e:  # noqa: BLE001
            failure = _unexpected(e, good[0][0])
        seconds = (time.perf_counter() - t0) / len(good)  # a series' time, shared among its frames
        for k, (r, photo, _) in enumerate(good):
            if failure is not None:
                recs[r.id] = _store(opt, r, _record(r, "error", failure, series=u.series, run=opt.run))
            else:
                recs[r.id] = _store_fit(opt, r, results[k], photo, seconds, u.series)
    return [recs[r.id] for r in u.rows]


def _store_fit(opt: _Options, row: ManifestRow, res, photo, seconds: float, series) -> dict:
    if res.traits is None:
        rec = _record(row, "error", "the fit produced no finite leaf shape", series=series, run=opt.run, res=res, seconds=seconds)
        return _store(opt, row, rec)
    status = "fitted" if res.converged else "not_converged"
    message = "" if res.converged else _one_line(res.message or res.result)
    rec = _record(row, status, message, series=series, run=opt.run, res=res, seconds=seconds)
    if opt.out is None:
        return rec

    def write(record_bytes: bytes) -> None:
        from .cli._fit import _summary, _target_mask, write_outputs

        summary = _summary(res, row.cell("photo"), row.view, row.px_per_cm, row.base, row.template.describe(), seconds)
        summary.update(id=row.id, manifest_line=row.line, leaf=row.leaf or None, time=row.time or None)
        write_outputs(
            Path(opt.out) / row.id, res, photo, summary,
            target_mask=_target_mask(res, photo, row.base, row.view), extra={RECORD: record_bytes},
        )

    return _store(opt, row, rec, write)


# ----------------------------------------------------------------------------- executors
class _InProcess:
    """Chunks run here, one after the other."""

    slots = 1
    local = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def buckets(self, specs, cache: bool) -> list:
        return [_bucket_of(s, cache) for s in specs]

    def run(self, chunks, opt: _Options, on_rows) -> Iterator[tuple[list, list | BaseException]]:
        for chunk in chunks:
            yield chunk, _fit_chunk(chunk, opt, on_rows)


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
        futs = self.client.map(_bucket_of, list(specs), cache=cache, pure=False, retries=RETRIES)
        self.futures += futs
        out = []
        for f in futs:
            try:
                out.append(f.result())
            except Exception as e:  # noqa: BLE001 - a lost worker, an import error on a worker
                out.append(("error", f"on the cluster: {type(e).__name__}: {_one_line(e)}"))
        return out

    def run(self, chunks, opt: _Options, on_rows) -> Iterator[tuple[list, list | BaseException]]:
        from distributed import as_completed

        if not chunks:
            return
        futs = {}
        for k, chunk in enumerate(chunks):
            f = self.client.submit(_fit_chunk, chunk, opt, key=f"wiltfit-chunk-{opt.run}-{k}", pure=False, retries=RETRIES)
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
                client = Client(scheduler, timeout="20s")
            except (OSError, TimeoutError, ValueError) as e:
                raise WiltfitError(f"cannot reach the Dask scheduler at {scheduler}: {_one_line(e) or type(e).__name__}") from None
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
        if p.name.startswith(".") or p.name == TRAITS_CSV or p.resolve() == manifest_file:
            continue
        rid = ids.get(p.name.casefold()) if p.is_dir() else None
        rec = _read_record(p) if rid is not None else None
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


def _table(m: Manifest, records: dict[str, dict]):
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
    if "time" in df and all(_is_number(t) for t in df["time"] if t):
        df["time"] = [float(t) if t else math.nan for t in df["time"]]
    return df


def _is_number(text: str) -> bool:
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def _write_table(out: Path, df) -> None:
    from . import _atomic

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
    opt = _Options(str(out_dir) if out_dir is not None else None, solver, bool(cache), bool(retry_errors), uuid.uuid4().hex[:12])

    records: dict[str, dict] = {}
    units = []
    for u in _units(m):
        folders = [out_dir / r.id if out_dir is not None else None for r in u.rows]
        if out_dir is not None and all(_is_done(on_disk.get(r.id), r, u.series, opt, f) for r, f in zip(u.rows, folders)):
            records.update({r.id: on_disk[r.id] for r in u.rows})
        else:
            units.append(u)
    bad_rows = []
    for r in m.rows:
        if not r.error:
            continue
        series = m.series_hash.get(r.leaf) if r.leaf else None
        if _is_done(on_disk.get(r.id), r, series, opt, None):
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
            records[r.id] = _store(opt, r, _record(r, "error", r.error, series=series, run=opt.run))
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
                        records[r.id] = _store(opt, r, _record(r, "error", f"template: {key}", series=u.series, run=opt.run))
                    bar.update(len(u.rows))
                else:
                    todo.append((u, (key, tuple(sorted({r.view for r in u.rows})))))
            chunks = _chunks(todo, chunk_size or (LOCAL_CHUNK if executor.local else None), executor.slots)
            for chunk, result in executor.run(chunks, opt, bar.update):
                if isinstance(result, BaseException):
                    why = _task_failure(result)
                    for u in chunk:
                        for r in u.rows:
                            rec = _record(r, "error", why, series=u.series, run=opt.run)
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
    df = _table(m, records)
    counts = df["status"].value_counts()
    log.debug(
        "%d rows: %d fitted, %d not converged, %d errors (%d done before)", len(df), counts.get("fitted", 0),
        counts.get("not_converged", 0), counts.get("error", 0), n_before,
    )
    return df


def _task_failure(e: BaseException) -> str:
    name = type(e).__name__
    if name == "KilledWorker":
        return "every worker that fitted it died (out of memory?); a rerun tries again"
    return f"its task failed: {name}: {_one_line(e)}; a rerun tries again"


def _chunks(todo: list, chunk_size: int | None, slots: int) -> list[list[_Unit]]:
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
