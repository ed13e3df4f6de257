"""The report of a batch folder: one HTML page with every row of its ``traits.csv``.

What it reads (what ``wiltfit batch`` writes into DIR)::

    DIR/traits.csv        one row per photo: id, status (fitted | not_converged | error), message,
                          photo, tip_drop_cm, droop_angle_deg, projected_area_cm2,
                          projected_area_ratio, iou, boundary_px, fit_seconds, optionally leaf, time
    DIR/<id>/fit.json     for fitted and not converged rows; its "quality" holds boundary_px and
                          tolerance_px, the comparison that decides convergence
    DIR/<id>/overlay.png  the fit's overlay figure (points.png for a point cloud's row)
    DIR/<id>/leaf.glb     the fitted leaf

What it writes::

    DIR/report.html                 the page (inline CSS and JS, rows as JSON, images by relative
                                    path: it opens from disk and still works when DIR is copied)
    DIR/report_files/histograms.png tip drop, droop angle and projected-area ratio
    DIR/report_files/series.png     traits of each leaf against time (with leaf and time columns)
    DIR/report_files/thumbs/*.jpg   overlay thumbnails, made once and remade only when the overlay
                                    is newer

Everything in the report comes from DIR alone, so ``wiltfit report DIR`` rebuilds it at any time.
Optional columns, overlays and fit.json files may be missing; empty and NaN cells show as empty.
Units: cm, cm², degrees, as in the column names.
"""

from __future__ import annotations

import csv
import datetime as _dt
import hashlib
import io
import json
import logging
import math
import os
import re
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

from . import _atomic
from ._errors import WiltfitError

__all__ = ["write_report", "STATUSES"]

log = logging.getLogger("wiltfit")

#: The values of traits.csv's ``status`` column, flagged ones last.
#: ``pending``: a row of a batch that is still running (or was stopped); rerun the batch.
STATUSES = ("fitted", "not_converged", "error", "pending")
#: Numeric columns of traits.csv that the report reads (units in the names).
NUMERIC_COLUMNS = (
    "tip_drop_cm", "droop_angle_deg", "projected_area_cm2", "projected_area_ratio", "iou",
    "boundary_px", "fit_seconds",
)
#: Text columns of traits.csv that the report reads; only id and status are required.
TEXT_COLUMNS = ("id", "status", "message", "photo", "leaf", "time")
REQUIRED_COLUMNS = ("id", "status")
#: Histograms drawn at the top of the page: column, label.
HISTOGRAMS = (
    ("tip_drop_cm", "tip drop (cm)"),
    ("droop_angle_deg", "droop angle (°)"),
    ("projected_area_ratio", "projected area / flat area"),
)
#: At most this many leaves are drawn as lines in the series figure; more are sampled evenly.
MAX_SERIES_LEAVES = 40

_FILES = "report_files"
_THUMBS = "thumbs"
_WIDTH_STAMP = "WIDTH"
_MISSING = {"", "nan", "na", "n/a", "none", "null"}
_STATUS_COLOURS = {"fitted": "#2e7d32", "not_converged": "#e69500", "error": "#c62828", "pending": "#757575"}


@dataclass
class _Row:
    """One row of traits.csv and what the batch folder holds for it."""

    index: int  # 0-based position in traits.csv
    id: str
    status: str
    text: dict[str, str]  # message, photo, leaf, time (present columns only)
    values: dict[str, float | None]  # NUMERIC_COLUMNS, None when empty, NaN or infinite
    folder: Path | None = None
    overlay: Path | None = None
    tolerance_px: float | None = None
    thumb: str | None = None  # file name in report_files/thumbs
    thumb_size: tuple[int, int] | None = None
    links: dict[str, str] = field(default_factory=dict)


# ----------------------------------------------------------------------------- reading
def _number(text: str, column: str, line: int) -> float | None:
    s = text.strip()
    if s.lower() in _MISSING:
        return None
    try:
        x = float(s)
    except ValueError:
        raise WiltfitError(f"traits.csv line {line}: {column} = {text!r} is not a number") from None
    return x if math.isfinite(x) else None


def read_traits(path: str | os.PathLike) -> tuple[list[str], list[_Row]]:
    """The header and rows of a batch's ``traits.csv``.

    Raises
    ------
    WiltfitError
        If the file cannot be read, is not UTF-8 CSV, lacks an ``id`` or ``status`` column, names
        a column twice, has a row with a different number of cells than the header, a status
        other than fitted / not_converged / error, or a trait cell that is not a number.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise WiltfitError(f"{path} is not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise WiltfitError(f"cannot read {path}: {e.strerror or e}") from None
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        header = next(reader, None)
        while header is not None and not any(c.strip() for c in header):
            header = next(reader, None)
        if header is None:
            raise WiltfitError(f"{path} is empty (no header row)")
        header = [c.strip() for c in header]
        twice = sorted({c for c in header if c and header.count(c) > 1})
        if twice:
            raise WiltfitError(f"{path} names column {twice[0]!r} twice")
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise WiltfitError(
                f"{path} has no {missing[0]!r} column (its columns: {', '.join(header) or 'none'}); "
                "is it a traits.csv from wiltfit batch?"
            )
        col = {c: i for i, c in enumerate(header)}
        rows = []
        for cells in reader:
            line = reader.line_num
            if not any(c.strip() for c in cells):
                continue
            if len(cells) != len(header):
                raise WiltfitError(
                    f"{path} line {line}: {len(cells)} cells where the header has {len(header)}"
                )
            status = cells[col["status"]].strip()
            if status not in STATUSES:
                raise WiltfitError(
                    f"{path} line {line}: status {status!r} is not one of {', '.join(STATUSES)}"
                )
            values = {
                c: (_number(cells[col[c]], c, line) if c in col else None) for c in NUMERIC_COLUMNS
            }
            textcells = {c: cells[col[c]].strip() for c in TEXT_COLUMNS[2:] if c in col}
            rows.append(_Row(len(rows), cells[col["id"]].strip(), status, textcells, values))
    except csv.Error as e:
        raise WiltfitError(f"{path} line {reader.line_num}: not valid CSV ({e})") from None
    return header, rows


def _row_folder(folder: Path, row_id: str) -> Path | None:
    """The row's own folder, if its id names one directly inside ``folder``."""
    if not row_id or row_id in (".", "..") or any(s in row_id for s in ("/", "\\", "\0", os.sep)):
        return None
    d = folder / row_id
    return d if d.is_dir() else None


def _quality(fit_json: Path) -> dict:
    """fit.json's "quality" (boundary_px, tolerance_px, iou, ...) as finite floats; {} when the
    file is missing or unreadable (the report still shows what traits.csv says)."""
    try:
        q = json.loads(fit_json.read_text(encoding="utf-8")).get("quality")
    except (OSError, ValueError, AttributeError) as e:
        if not isinstance(e, FileNotFoundError):
            log.warning("%s: cannot read its quality (%s)", fit_json, e)
        return {}
    out = {}
    for k, v in (q.items() if isinstance(q, dict) else ()):
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out[k] = float(v)
    return out


def _link(row_id: str, name: str) -> str:
    return f"{urllib.parse.quote(row_id, safe='')}/{name}"


# ----------------------------------------------------------------------------- thumbnails
def _thumb_names(rows: list[_Row]) -> None:
    """A file name per id with an overlay: the id itself where it is a safe, case-unique file
    name, else a cleaned name with a hash of the id."""
    ids = {r.id for r in rows if r.overlay is not None}
    safe = {i: re.sub(r"[^A-Za-z0-9._-]", "_", i) for i in ids}
    folded: dict[str, int] = {}
    for s in safe.values():
        folded[s.lower()] = folded.get(s.lower(), 0) + 1
    names = {}
    for i, s in safe.items():
        if s != i or s.startswith(".") or folded[s.lower()] > 1 or s.upper() == _WIDTH_STAMP:
            s = f"{s.lstrip('.')}-{hashlib.sha1(i.encode()).hexdigest()[:10]}"
        names[i] = s + ".jpg"
    for r in rows:
        if r.overlay is not None:
            r.thumb = names[r.id]


def _make_thumb(src: Path, dst: Path, width: int) -> tuple[int, int]:
    """A ``width`` px wide JPEG of the image ``src`` (transparency on white), atomically."""
    from PIL import Image

    with Image.open(src) as im:
        im.load()
        if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
            im = im.convert("RGBA")
            flat = Image.new("RGB", im.size, (255, 255, 255))
            flat.paste(im, mask=im.getchannel("A"))
            im = flat
        else:
            im = im.convert("RGB")
        w = min(width, im.width)
        h = max(1, round(im.height * w / im.width))
        im = im.resize((w, h), Image.Resampling.LANCZOS, reducing_gap=2.0)
        buf = io.BytesIO()
        im.save(buf, "JPEG", quality=82, optimize=True)
    _atomic.write_bytes(dst, buf.getvalue())
    return w, h


def _thumb_size(path: Path) -> tuple[int, int] | None:
    from PIL import Image

    try:
        with Image.open(path) as im:  # reads the header only
            return im.size
    except (OSError, ValueError):
        return None


def _thumbnails(rows: list[_Row], thumbs: Path, width: int) -> tuple[int, int]:
    """Make the missing and outdated thumbnails; returns (made, kept). A thumbnail is kept when
    it is at least as new as its overlay and was made at this width."""
    from concurrent.futures import ThreadPoolExecutor

    from tqdm.auto import tqdm

    thumbs.mkdir(parents=True, exist_ok=True)
    stamp = thumbs / _WIDTH_STAMP
    try:
        same_width = stamp.read_text().strip() == str(width)
    except OSError:
        same_width = False
    todo, kept = [], 0
    for r in rows:
        if r.thumb is None:
            continue
        dst = thumbs / r.thumb
        if same_width:
            try:
                fresh = dst.stat().st_mtime_ns >= r.overlay.stat().st_mtime_ns
            except OSError:
                fresh = False
            if fresh and (size := _thumb_size(dst)) is not None:
                r.thumb_size = size
                kept += 1
                continue
        todo.append(r)
    # Dropping the stamp first: an interrupted run leaves thumbnails that the next run remakes.
    stamp.unlink(missing_ok=True)

    def make(r: _Row):
        try:
            return r, _make_thumb(r.overlay, thumbs / r.thumb, width)
        except (OSError, ValueError) as e:  # a truncated or foreign file: no thumbnail, a warning
            log.warning("%s: no thumbnail (%s)", r.overlay, e)
            return r, None

    if todo:
        workers = max(1, min(8, os.cpu_count() or 1))
        with ThreadPoolExecutor(workers) as pool:  # Pillow decodes and encodes without the GIL
            done = pool.map(make, todo)
            for r, size in tqdm(done, total=len(todo), desc="thumbnails", unit="img", disable=None):
                r.thumb_size = size
                if size is None:
                    r.thumb = None
    _atomic.write_bytes(stamp, f"{width}\n".encode())
    wanted = {r.thumb for r in rows if r.thumb} | {_WIDTH_STAMP}
    for p in thumbs.iterdir():  # thumbnails of rows no longer in traits.csv
        if p.name not in wanted and p.suffix == ".jpg" and p.is_file():
            p.unlink(missing_ok=True)
    return sum(r.thumb is not None for r in todo), kept


# ----------------------------------------------------------------------------- figures
def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    _atomic.write_bytes(path, buf.getvalue())


def _histograms(rows: list[_Row], path: Path) -> None:
    """Histograms of tip drop, droop angle and projected-area ratio, stacked by status."""
    import numpy as np
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 3.0), layout="constrained")
    for k, (col, label) in enumerate(HISTOGRAMS):
        ax = fig.add_subplot(1, len(HISTOGRAMS), k + 1)
        groups = [
            (s, np.array([r.values[col] for r in rows if r.status == s and r.values[col] is not None]))
            for s in STATUSES[:2]
        ]
        groups = [(s, v) for s, v in groups if v.size]
        if not groups:
            ax.text(0.5, 0.5, "no values", ha="center", va="center", transform=ax.transAxes)
            ax.set_yticks([])
        else:
            allv = np.concatenate([v for _, v in groups])
            lo, hi = float(allv.min()), float(allv.max())
            if hi - lo < 1e-9:
                lo, hi = lo - 0.5, hi + 0.5
            bins = np.linspace(lo, hi, int(np.clip(np.sqrt(allv.size), 5, 40)) + 1)
            ax.hist([v for _, v in groups], bins=bins, stacked=True,
                    color=[_STATUS_COLOURS[s] for s, _ in groups],
                    label=[f"{s.replace('_', ' ')} ({v.size})" for s, v in groups])
            ax.legend(fontsize=7, frameon=False)
            med = float(np.median(allv))
            ax.axvline(med, color="k", lw=0.8, ls="--")
            ax.set_title(f"median {med:.3g}", fontsize=8, loc="right")
        ax.set_xlabel(label)
        ax.set_ylabel("rows")
    _save(fig, path)


def _times(rows: list[_Row]) -> list | None:
    """The time column as numbers, or as datetimes when every cell is ISO 8601; None otherwise."""
    cells = [r.text.get("time", "") for r in rows]
    try:
        return [float(c) for c in cells]
    except ValueError:
        pass
    try:
        return [_dt.datetime.fromisoformat(c) for c in cells]
    except ValueError:
        return None


def _series(rows: list[_Row], path: Path) -> str | None:
    """Traits of each leaf against time, one line per leaf (at most MAX_SERIES_LEAVES, sampled
    evenly by leaf name, with the median over every leaf); None when written, else why not."""
    import numpy as np
    from matplotlib.figure import Figure

    use = [r for r in rows if r.status != "error" and r.text.get("leaf") and r.text.get("time")]
    if not use:
        return "no fitted rows with a leaf and a time"
    times = _times(use)
    if times is None:
        return "the time column is neither numbers nor ISO 8601 dates"
    by_leaf: dict[str, list[tuple]] = {}
    for r, t in zip(use, times):
        by_leaf.setdefault(r.text["leaf"], []).append((t, r))
    leaves = sorted(by_leaf, key=_natural)
    drawn = leaves
    if len(leaves) > MAX_SERIES_LEAVES:
        pick = np.linspace(0, len(leaves) - 1, MAX_SERIES_LEAVES).round().astype(int)
        drawn = [leaves[i] for i in sorted(set(pick.tolist()))]
    fig = Figure(figsize=(12, 3.2), layout="constrained")
    cols = [c for c, _ in HISTOGRAMS]
    for k, (col, label) in enumerate(HISTOGRAMS):
        ax = fig.add_subplot(1, len(cols), k + 1)
        many = len(drawn) > 10
        for leaf in drawn:
            pts = sorted(((t, r.values[col]) for t, r in by_leaf[leaf] if r.values[col] is not None),
                         key=lambda p: p[0])
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="." if not many else None,
                        lw=0.8 if many else 1.4, alpha=0.45 if many else 1.0,
                        color="0.45" if many else None, label="_nolegend_" if many else leaf)
        if many:
            med: dict = {}
            for leaf in leaves:
                for t, r in by_leaf[leaf]:
                    if r.values[col] is not None:
                        med.setdefault(t, []).append(r.values[col])
            if len(med) <= 500:
                ts = sorted(med)
                ax.plot(ts, [float(np.median(med[t])) for t in ts], color="k", lw=2, label="median")
                ax.legend(fontsize=7, frameon=False)
        elif k == len(cols) - 1:
            ax.legend(fontsize=7, frameon=False, title="leaf", title_fontsize=7)
        ax.set_xlabel("time")
        ax.set_ylabel(label)
        ax.tick_params(axis="x", labelsize=7, labelrotation=20 if isinstance(times[0], _dt.datetime) else 0)
    note = f"{len(drawn)} of {len(leaves)} leaves drawn, median over all" if len(drawn) < len(leaves) else f"{len(leaves)} leaves"
    fig.suptitle(f"traits against time ({note})", fontsize=9)
    _save(fig, path)
    return None


def _natural(s: str):
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", s)]


# ----------------------------------------------------------------------------- the page
#: Fields of each row in the page's JSON, in order (rows are arrays to keep 10,000 rows small).
_FIELDS = (
    "index", "id", "status", "message", "photo", "leaf", "time", *NUMERIC_COLUMNS, "tolerance_px",
    "thumb", "thumb_w", "thumb_h", "overlay", "fit_json", "glb",
)


def _row_json(r: _Row) -> list:
    d = {
        "index": r.index + 1, "id": r.id, "status": r.status, **r.text, **r.values,
        "tolerance_px": r.tolerance_px,
        "thumb": f"{_FILES}/{_THUMBS}/{urllib.parse.quote(r.thumb)}" if r.thumb else None,
        "thumb_w": r.thumb_size[0] if r.thumb and r.thumb_size else None,
        "thumb_h": r.thumb_size[1] if r.thumb and r.thumb_size else None,
        **r.links,
    }
    return [d.get(k) for k in _FIELDS]


def _script_json(obj) -> str:
    """JSON that is safe inside a <script> element."""
    s = json.dumps(obj, ensure_ascii=False, allow_nan=False, separators=(",", ":"))
    return s.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _page(folder: Path, header: list[str], rows: list[_Row], figures: list[tuple[str, str]],
          notes: list[str]) -> str:
    import html

    from ._report_page import PAGE
    from . import __version__

    counts = {s: sum(r.status == s for r in rows) for s in STATUSES}
    chips = "".join(
        f'<button type="button" class="chip st-{s}" data-filter="{s}">'
        f'<b>{counts[s]}</b> {s.replace("_", " ")}</button>'
        for s in STATUSES
        if s != "pending" or counts[s]
    )
    figs = "".join(
        f'<figure><a href="{html.escape(src)}" target="_blank"><img src="{html.escape(src)}" '
        f'alt="{html.escape(alt)}"></a><figcaption>{html.escape(alt)}</figcaption></figure>'
        for src, alt in figures
    )
    data = {
        "fields": list(_FIELDS),
        "optional": [c for c in ("leaf", "time", "photo") if c in header],
        "rows": [_row_json(r) for r in rows],
    }
    title = f"wiltfit report: {folder.resolve().name}"
    generated = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    subs = {
        "__TITLE__": html.escape(title),
        "__SUMMARY__": html.escape(
            f"{len(rows)} rows from traits.csv · made {generated} by wiltfit {__version__} · "
            "rebuild with: wiltfit report DIR"
        ),
        "__CHIPS__": chips + f'<button type="button" class="chip" data-filter="all"><b>{len(rows)}</b> all</button>',
        "__FIGURES__": figs,
        "__NOTES__": "".join(f'<p class="note">{html.escape(n)}</p>' for n in notes),
        "__DATA__": _script_json(data),
    }
    # One pass, so that text put in (a folder named __DATA__, say) is never substituted again.
    return re.sub("|".join(subs), lambda m: subs[m.group(0)], PAGE)


def write_report(folder: str | os.PathLike, *, thumbnail_width: int = 320) -> Path:
    """Build ``folder/report.html`` for a batch folder, from the folder alone.

    One row per row of ``traits.csv`` (in a table the page renders from embedded JSON, sortable
    by any column, filterable by status, flagged rows first), each with a thumbnail of its overlay
    linking to the full figure, its traits with units and the outline distance against the
    tolerance that decides convergence; above the table the counts by status, histograms of tip
    drop, droop angle and projected-area ratio, and for series (``leaf`` and ``time`` columns)
    each leaf's traits against time. The page needs no server and no network.

    Parameters
    ----------
    folder : str or path-like
        A batch output folder holding ``traits.csv`` (and ``<id>/`` per fitted row).
    thumbnail_width : int
        Width of the overlay thumbnails, px. Thumbnails already made at this width and at least as
        new as their overlay are kept.

    Returns
    -------
    pathlib.Path
        The page, ``folder/report.html`` (written atomically, as is every figure and thumbnail).

    Raises
    ------
    WiltfitError
        If ``folder`` is not a folder, holds no ``traits.csv``, or its traits.csv is malformed
        (see :func:`read_traits`), or ``thumbnail_width`` is not a positive integer.
    """
    if isinstance(thumbnail_width, bool) or not isinstance(thumbnail_width, int):
        raise WiltfitError(f"thumbnail_width must be an integer number of pixels; got {thumbnail_width!r}")
    if not 16 <= thumbnail_width <= 4096:
        raise WiltfitError(f"thumbnail_width must be between 16 and 4096 px; got {thumbnail_width}")
    folder = Path(folder)
    if not folder.is_dir():
        raise WiltfitError(f"{folder} is not a folder" if folder.exists() else f"{folder} does not exist")
    traits = folder / "traits.csv"
    if not traits.is_file():
        raise WiltfitError(f"{folder} holds no traits.csv; is it a wiltfit batch folder?")
    header, rows = read_traits(traits)

    for r in rows:
        if r.status == "error":  # an error row has no outputs (a folder there is left from before)
            continue
        r.folder = _row_folder(folder, r.id)
        if r.folder is None:
            continue
        q = _quality(r.folder / "fit.json")
        for k in ("boundary_px", "iou"):
            if r.values.get(k) is None and k in q:
                r.values[k] = q[k]
        r.tolerance_px = q.get("tolerance_px")
        # the fit's figure: a photo's overlay, or a point cloud's points.png
        figure = next((n for n in ("overlay.png", "points.png") if (r.folder / n).is_file()), "overlay.png")
        for key, name in (("overlay", figure), ("fit_json", "fit.json"), ("glb", "leaf.glb")):
            if (r.folder / name).is_file():
                r.links[key] = _link(r.id, name)
        if "overlay" in r.links:
            r.overlay = r.folder / figure

    files = folder / _FILES
    files.mkdir(exist_ok=True)
    _thumb_names(rows)
    made, kept = _thumbnails(rows, files / _THUMBS, thumbnail_width)
    log.debug("%s: %d thumbnails made, %d up to date", folder, made, kept)

    figures, notes = [], []
    _histograms(rows, files / "histograms.png")
    figures.append((f"{_FILES}/histograms.png", "tip drop, droop angle and projected-area ratio of fitted and not converged rows"))
    series = files / "series.png"
    if "leaf" in header and "time" in header:
        why = _series(rows, series)
        if why is None:
            figures.append((f"{_FILES}/series.png", "traits of each leaf against time"))
        else:
            notes.append(f"No series figure: {why}.")
            series.unlink(missing_ok=True)
    else:
        series.unlink(missing_ok=True)

    out = folder / "report.html"
    _atomic.write_bytes(out, _page(folder, header, rows, figures, notes).encode("utf-8"))
    return out
