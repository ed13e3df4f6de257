"""Reading and checking a batch manifest: a CSV file, a header line, one row per photo or point
cloud.

A bad manifest (a missing column, a duplicate id, ...) raises :class:`wiltfit.WiltfitError`; a
bad cell only makes its row an error row (:attr:`ManifestRow.error`), which the batch records
and goes on.
"""

from __future__ import annotations

import csv
import difflib
import hashlib
import io
import json
import math
import os
import re
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

from .._errors import WiltfitError

__all__ = [
    "Manifest", "ManifestRow", "TemplateSpec", "read_manifest", "traits_columns",
    "STATUSES", "PENDING", "TRAITS", "BASE_COLUMNS", "COLUMNS", "RECORD", "ROW_FILES", "POINTS_ROW_FILES",
    "TRAITS_CSV", "row_files",
]

#: The statuses of a row in traits.csv once a batch has finished. While it runs, rows not yet
#: done read ``pending``.
STATUSES = ("fitted", "not_converged", "error")
PENDING = "pending"
#: Traits columns of traits.csv (units in the names).
TRAITS = ("tip_drop_cm", "droop_angle_deg", "projected_area_cm2", "projected_area_ratio")
#: The first columns of traits.csv, always; ``points`` follows when the manifest has it, then
#: ``leaf`` and ``time`` when it has them, then the manifest's other columns, carried through.
BASE_COLUMNS = ("id", "status", "message", *TRAITS, "iou", "boundary_px", "fit_seconds", "photo")
#: The record of a row, inside its folder.
RECORD = "row.json"
#: What a fitted row's folder holds: a photo's, and a point cloud's.
ROW_FILES = ("fit.json", "overlay.png", "leaf.glb", RECORD)
POINTS_ROW_FILES = ("fit.json", "points.png", "leaf.glb", RECORD)
TRAITS_CSV = "traits.csv"

#: Manifest columns wiltfit reads.
COLUMNS = (
    "photo", "template", "template_px_per_cm", "template_base", "template_tip", "preset", "length_cm",
    "px_per_cm", "base", "view", "id", "leaf", "time",
    "points", "points_unit", "base_xyz", "seed_xyz", "label",
)
#: The columns of a photo row only, and of a point-cloud row only.
PHOTO_COLUMNS = ("px_per_cm", "base", "view")
POINTS_COLUMNS = ("points_unit", "base_xyz", "seed_xyz", "label")
#: The cells a row's hash covers: everything that changes its fit (not its id, which names the
#: folder the record lies in, nor the columns carried through).
_HASHED = tuple(c for c in COLUMNS if c != "id")

_ID_BAD = re.compile(r'[\x00-\x1f/\\<>:"|?*]')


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

    A row names a photo (``photo``) or a point cloud (``points``); the attributes of the other
    kind are None.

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
        The photo's view ("" for a point cloud).
    points : str or None
        Absolute path of the point cloud.
    points_unit : {"mm", "cm", "m"} or None
        Its coordinates' unit.
    base_xyz, seed_xyz : (x, y, z) or None
        Where the leaf base is (a hint) and a point on the leaf (which picks the leaf out of a
        plant), cm, in the cloud's frame.
    label : int or None
        The leaf's label in the cloud.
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
    points: str | None = None
    points_unit: str | None = None
    base_xyz: tuple[float, float, float] | None = None
    seed_xyz: tuple[float, float, float] | None = None
    label: int | None = None

    def cell(self, name: str) -> str:
        return self.cells.get(name, "")

    @property
    def leaf(self) -> str:
        return self.cell("leaf")

    @property
    def is_points(self) -> bool:
        """Whether the row names a point cloud (its ``points`` cell), not a photo."""
        return bool(self.cell("points")) and not self.cell("photo")

    @property
    def source(self) -> str:
        """The photo's or point cloud's cell, as the manifest has it."""
        return self.cell("points") if self.is_points else self.cell("photo")

    @property
    def in_series(self) -> bool:
        """Whether the row is a frame of its leaf's series: a photo with a ``leaf``. A point
        cloud is fitted on its own (its ``leaf`` and ``time`` are carried through)."""
        return bool(self.leaf) and not self.is_points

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
        Leaf name -> indices of its photo rows that can be fitted, in time order.
    series_hash : dict
        Leaf name -> hash of all its photo rows (a series is fitted again when any of them
        changes).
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
    """The columns of ``manifest``'s traits.csv: :data:`BASE_COLUMNS`, then ``points``,
    ``leaf`` and ``time`` when the manifest has them, then its other columns."""
    cols = list(BASE_COLUMNS)
    cols += [c for c in ("points", "leaf", "time") if c in manifest.columns]
    return cols + list(manifest.extra)


def row_files(row: ManifestRow) -> tuple[str, ...]:
    """What the folder of ``row`` holds once fitted (:data:`ROW_FILES` or :data:`POINTS_ROW_FILES`)."""
    return POINTS_ROW_FILES if row.is_points else ROW_FILES


def one_line(e: BaseException | str) -> str:
    return " ".join(str(e).split())


def _short_hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, ensure_ascii=True).encode()).hexdigest()[:16]


def read_manifest(path: str | os.PathLike) -> Manifest:
    """Read and check a manifest: a CSV file, a header line, one row per photo or point cloud.

    Columns (names in any case; the order does not matter):

    ``photo``
        Path of the photo, relative to the manifest's folder (or absolute).
    ``points``
        Instead of ``photo`` (a manifest may have both columns, each row fills one): a point
        cloud of the leaf, a file :func:`wiltfit.read_points` reads (``.ply``, ``.xyz``,
        ``.txt``, ``.csv``, ``.pts``, ``.las``, ``.laz``), fitted by :func:`wiltfit.fit_points`.
    ``template`` and ``template_px_per_cm``, or ``preset`` and ``length_cm``
        The leaf's template: a flat top-view scan and its scale (px/cm), or a preset
        (``cucumber``, ``watermelon``) and the leaf's length (cm). One pair or the other.
    ``px_per_cm``
        The photo's scale, px/cm (a manifest with a ``photo`` column has it; empty in a point
        cloud's row).
    ``template_base``, ``template_tip``, ``base`` (optional)
        Pixels ``"u,v"``: the leaf base and tip in the scan, the leaf base in the photo (found
        when empty).
    ``view`` (optional)
        ``side`` (default) or ``top``.
    ``points_unit``, ``base_xyz``, ``seed_xyz``, ``label`` (optional; point clouds only)
        The cloud's unit (``mm``, ``cm`` (default), ``m``); where the leaf base is, a hint
        ``"x,y,z"`` (cm, in the cloud's frame after its unit is converted); a point ``"x,y,z"``
        on the leaf and/or the leaf's integer label, which pick it out of a whole-plant cloud
        (:func:`wiltfit.select_leaf`; without them the whole cloud is the leaf).
    ``id`` (optional)
        The row's output folder name; by default the photo's (or point cloud's) file name
        without its extension, made unique with ``_2``, ``_3``, ...
    ``leaf``, ``time`` (optional)
        Photo rows of one leaf are a time series, fitted in ``time`` order (numbers, or ISO
        dates such as ``2024-05-01T14:30``; without a ``time`` column, in manifest order), each
        frame starting from the previous one's fit. A point cloud's row is fitted on its own;
        its ``leaf`` and ``time`` are carried through.

    Other columns are carried through to traits.csv.

    Raises
    ------
    WiltfitError
        When the manifest itself is bad: a missing or unreadable file, no header, a missing
        column, both or neither of ``template`` and ``preset``, a point-cloud column without a
        ``points`` column (or a photo column without ``photo``), a duplicate or unusable id, no
        rows. A bad cell (a number that is not one, a bad pixel, point or view, a row with both
        or neither of a photo and a point cloud) is no error here: that row's ``error`` says
        why, and the batch records it.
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
    if "photo" not in have and "points" not in have:
        raise WiltfitError(f"manifest {p} has no 'photo' column (nor 'points', for point clouds){_did_you_mean('photo', names)}")
    if "photo" in have:
        if "px_per_cm" not in have:
            raise WiltfitError(f"manifest {p} has no 'px_per_cm' column{_did_you_mean('px_per_cm', names)}")
    else:
        wrong = [c for c in PHOTO_COLUMNS if c in have]
        if wrong:
            raise WiltfitError(f"manifest {p}: {wrong[0]!r} goes with 'photo', and the manifest has only point clouds ('points')")
    if "points" not in have:
        wrong = [c for c in POINTS_COLUMNS if c in have]
        if wrong:
            raise WiltfitError(
                f"manifest {p}: {wrong[0]!r} goes with 'points' (point clouds), and the manifest has none; "
                "rename it to carry it through to traits.csv"
            )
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
    """Rows without an id get their photo's (or point cloud's) stem, made unique (case-insensitively, so that the
    folders also differ on a file system that ignores case)."""
    taken = set(explicit)
    counts: dict[str, int] = {}
    out = []
    for r in rows:
        if r.id:
            out.append(r)
            continue
        source = r.cell("photo") or r.cell("points")
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(source.replace("\\", "/")).stem).lstrip(".") or "row"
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


def _xyz(cells: dict, col: str) -> tuple[float, float, float] | None:
    from .._points_input import parse_xyz

    return parse_xyz(cells.get(col, ""), col, form='"x,y,z"')


def _label(cells: dict) -> int | None:
    text = cells.get("label", "")
    if not text:
        return None
    try:
        return int(text)
    except ValueError:
        raise WiltfitError(f"label must be an integer (the leaf's label in the cloud); got {text!r}") from None


def _points_cells(cells: dict, base_dir: Path) -> dict:
    """A point-cloud row's own fields, checked."""
    from .._points_input import POINTS_EXTS, is_points_path
    from ..points import UNITS

    wrong = [c for c in PHOTO_COLUMNS if cells.get(c, "")]
    if wrong:
        raise WiltfitError(f"{wrong[0]} goes with a photo, not a point cloud (points)")
    points = cells["points"]
    if not is_points_path(points):
        raise WiltfitError(f"points must be a point-cloud file ({' '.join(POINTS_EXTS)}); got {points!r}")
    unit = cells.get("points_unit", "") or "cm"
    if unit not in UNITS:
        raise WiltfitError(f"points_unit must be one of {', '.join(UNITS)}; got {unit!r}")
    return dict(
        points=str(_resolve(points, base_dir)), points_unit=unit, base_xyz=_xyz(cells, "base_xyz"),
        seed_xyz=_xyz(cells, "seed_xyz"), label=_label(cells), view="",
    )


def _photo_cells(cells: dict, base_dir: Path) -> dict:
    """A photo row's own fields, checked."""
    wrong = [c for c in POINTS_COLUMNS if cells.get(c, "")]
    if wrong:
        raise WiltfitError(f"{wrong[0]} goes with a point cloud (points), not a photo")
    photo = cells.get("photo", "")
    if not photo:
        raise WiltfitError("photo is empty")
    view = cells.get("view", "").lower() or "side"
    if view not in ("side", "top"):
        raise WiltfitError(f"view must be 'side' or 'top'; got {cells['view']!r}")
    return dict(
        photo=str(_resolve(photo, base_dir)), px_per_cm=_number(cells, "px_per_cm", "px/cm"),
        base=_pixel(cells, "base"), view=view,
    )


def _parse_row(i, line, cells, base_dir: Path, extra_cells: bool, n_cells: int, n_cols: int) -> ManifestRow:
    h = _short_hash([[c, cells[c]] for c in _HASHED if c in cells])
    row = ManifestRow(i, line, cells.get("id", ""), cells, h)
    try:
        if extra_cells:
            raise WiltfitError(f"the row has {n_cells} cells but the header {n_cols} columns")
        if cells.get("photo", "") and cells.get("points", ""):
            raise WiltfitError("the row names both a photo and a point cloud (points); give one per row")
        if "points" in cells and not cells.get("photo", ""):
            if not cells["points"]:
                raise WiltfitError("photo and points are empty" if "photo" in cells else "points is empty")
            own = _points_cells(cells, base_dir)
        else:
            own = _photo_cells(cells, base_dir)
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
        return replace(row, error=one_line(e))
    return replace(row, template=spec, **own)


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
    """Group the photo rows of each leaf into a series in time order; rows whose time cannot
    order them become error rows. A point cloud's row is in no series."""
    rows = list(m.rows)
    by_leaf: dict[str, list[int]] = OrderedDict()
    for r in rows:
        if r.in_series:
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


