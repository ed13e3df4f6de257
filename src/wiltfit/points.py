"""Leaf point clouds: reading scans (PLY, XYZ/CSV text, LAS/LAZ), depth images, picking one leaf.

Point clouds
------------
A :class:`PointCloud` holds ``N`` points in wiltfit's frame and unit (cm, right-handed, +Z up)
with optional per-point normals, uint8 RGB colours, weights, integer labels and any other
columns a scanner writes (``extra``, e.g. PlantEye's ``nir``). It is frozen: its arrays are
read-only copies, and :meth:`PointCloud.subset` makes a new cloud.

The ways in:

- :func:`read_points` reads a file: ``.ply`` (binary little- or big-endian or ASCII, point clouds
  and meshes alike, with trimesh's PLY parser), ``.xyz`` / ``.txt`` / ``.csv`` / ``.pts`` (text,
  whitespace or comma separated, with or without a header line of column names) and ``.las`` /
  ``.laz`` (with the optional ``laspy``: ``pip install 'wiltfit[las]'``). ``unit`` says what the
  file's coordinates are in (``"mm"``, ``"cm"``, ``"m"``); they are converted to cm.
- :func:`points_from_depth` back-projects a depth image through pinhole intrinsics, into the
  world frame of a camera looking horizontally (or through a given camera-to-world transform).

Every entry point checks its coordinates with :func:`check_cloud`: at least one point, all
finite, and no more than :data:`MAX_EXTENT_CM` (2 m) across, since a longer cloud almost always
means the wrong unit. :func:`select_leaf` picks one leaf out of a whole-plant cloud (by label, by
a seed point, or the largest connected cluster) and :func:`write_points_ply` writes a cloud as a
binary PLY that :func:`read_points` reads back exactly. :func:`wiltfit.plotting.plot_points_fit`
draws a cloud against a fitted leaf mesh.
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import warnings
from pathlib import Path

import numpy as np

from ._errors import WiltfitError
from .images import check_mask, check_positive, finite_vector

__all__ = [
    "PointCloud",
    "check_cloud",
    "read_points",
    "points_from_depth",
    "select_leaf",
    "write_points_ply",
    "MAX_EXTENT_CM",
    "UNITS",
]

#: Largest bounding-box diagonal of a cloud that the checks accept, cm. A leaf is at most 2 m
#: long; a cloud longer than that was nearly always read with the wrong unit.
MAX_EXTENT_CM = 200.0

#: Length units a cloud or a depth image may be given in, and their size in cm.
UNITS = {"mm": 0.1, "cm": 1.0, "m": 100.0}

_TEXT_EXTS = (".xyz", ".txt", ".csv", ".pts")
_LAS_EXTS = (".las", ".laz")
_EXTS = (".ply", *_TEXT_EXTS, *_LAS_EXTS)

# Column names that mean something to a PointCloud (compared lower-case).
_XYZ = ("x", "y", "z")
_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"), ("normalx", "normaly", "normalz"))
_COLOUR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_WEIGHT_NAMES = ("weight", "weights")
_LABEL_NAME = "label"
#: Property names :func:`write_points_ply` uses itself; ``extra`` columns may not take them.
_RESERVED = frozenset(("x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "label", "weight"))
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")


# ----------------------------------------------------------------------------- checks
def _unit_factor(unit, name: str = "unit") -> float:
    if not isinstance(unit, str) or unit not in UNITS:
        raise WiltfitError(f"{name} must be one of {', '.join(map(repr, UNITS))}; got {unit!r}")
    return UNITS[unit]


def check_cloud(
    xyz, name: str = "points", *, unit: str | None = None, max_extent_cm: float | None = MAX_EXTENT_CM
) -> np.ndarray:
    """Validate the coordinates of a point cloud, in cm.

    Parameters
    ----------
    xyz : (N, 3) array_like
        Point coordinates, cm.
    name : str, optional
        What to call the points in an error message (a file name, a parameter).
    unit : str, optional
        The unit the coordinates were converted from (``"mm"``, ``"cm"``, ``"m"``), named by the
        message when the cloud is too large, with the sizes the other units would give.
    max_extent_cm : float or None, optional
        Largest bounding-box diagonal accepted, cm (default :data:`MAX_EXTENT_CM`, 2 m);
        ``None`` skips the check.

    Returns
    -------
    (N, 3) float64
        The coordinates, a new array.

    Raises
    ------
    WiltfitError
        Naming ``name``: not an ``(N, 3)`` array of numbers, no points, NaN or infinite
        coordinates, or more than ``max_extent_cm`` across. Checked in that order.

    Examples
    --------
    >>> check_cloud([[0, 0, 0], [10, 0, 1]]).dtype
    dtype('float64')
    """
    a = np.asarray(xyz)
    if a.ndim != 2:
        raise WiltfitError(f"{name} must be an (N, 3) array of points in cm; got ndim {a.ndim}")
    if a.shape[1] != 3:
        raise WiltfitError(f"{name} must be an (N, 3) array of points in cm; got shape {a.shape}")
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise WiltfitError(f"{name} must hold real numbers; got dtype {a.dtype}")
    if a.shape[0] == 0:
        raise WiltfitError(f"{name} has no points")
    a = np.array(a, dtype=np.float64)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise WiltfitError(
            f"{name} has {int(bad.sum())} of {len(a)} points with NaN or infinite coordinates "
            f"(the first is point {first}: {a[first].tolist()})"
        )
    if max_extent_cm is not None:
        d = float(np.linalg.norm(a.max(axis=0) - a.min(axis=0)))
        if d > max_extent_cm:
            if unit is None:
                how = ""
                hint = ""
            else:
                how = f" read with unit {unit!r}"
                f = UNITS.get(unit, 1.0)
                others = [
                    f"with {u!r} it would be {d / f * s:.3g} cm" for u, s in UNITS.items() if s < f
                ]
                hint = f" ({', '.join(others)})" if others else ""
            raise WiltfitError(
                f"{name} is {d:.0f} cm across{how}, but a leaf is at most "
                f"{max_extent_cm / 100:g} m across: is the unit right?{hint}"
            )
    return a


def _check_column(a, name: str, n: int, *, width: int | None, kind: str):
    """A per-point column: ``(n,)`` (``width`` None) or ``(n, width)``, of ``kind``."""
    a = np.asarray(a)
    shape = (n,) if width is None else (n, width)
    if a.shape != shape:
        raise WiltfitError(f"{name} must have shape {shape} (one per point); got {a.shape}")
    if kind == "uint8":
        if a.dtype != np.uint8:
            raise WiltfitError(f"{name} must be uint8 RGB; got dtype {a.dtype}")
        return np.array(a)
    if kind == "int":
        if a.dtype.kind not in "iu":
            if a.dtype.kind == "f" and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
                return a.astype(np.int64)
            raise WiltfitError(f"{name} must hold integers; got dtype {a.dtype}")
        return a.astype(np.int64)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number):
        raise WiltfitError(f"{name} must hold numbers; got dtype {a.dtype}")
    a = np.array(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise WiltfitError(f"{name} must be finite")
    if kind == "weights" and np.any(a < 0):
        raise WiltfitError(f"{name} must be >= 0")
    return a


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# ----------------------------------------------------------------------------- the container
@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class PointCloud:
    """Points in cm (right-handed, +Z up) with optional per-point columns.

    Parameters
    ----------
    xyz : (N, 3) float
        Coordinates, cm; at least one point, finite, at most :data:`MAX_EXTENT_CM` across
        (checked by :func:`check_cloud`).
    normals : (N, 3) float, optional
        Surface normals (not normalised here).
    colors : (N, 3) uint8, optional
        RGB colours.
    weights : (N,) float, optional
        Non-negative per-point weights (e.g. a scanner's confidence).
    labels : (N,) int, optional
        Integer labels (a segmentation, a LAS classification).
    extra : dict of str to (N,) array, optional
        Other per-point columns, by name (e.g. ``"nir"``, ``"intensity"``; the pixel ``"u"``
        and ``"v"`` of points from a depth image). Names are PLY-safe identifiers and none of
        ``x y z nx ny nz red green blue label weight``.

    Attributes are read-only copies of what was given (a frozen dataclass whose arrays cannot be
    written). ``len(cloud)`` is ``N``.

    Raises
    ------
    WiltfitError
        A column of the wrong shape or dtype, non-finite values, negative weights, or an
        ``extra`` name that cannot be written to a PLY file.

    Examples
    --------
    >>> import numpy as np
    >>> c = PointCloud(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), labels=np.array([0, 1, 1]))
    >>> len(c.subset(c.labels == 1))
    2
    """

    xyz: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    weights: np.ndarray | None = None
    labels: np.ndarray | None = None
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        xyz = check_cloud(self.xyz, "PointCloud xyz")
        n = len(xyz)
        put = lambda k, v: object.__setattr__(self, k, None if v is None else _readonly(v))  # noqa: E731
        put("xyz", xyz)
        if self.normals is not None:
            put("normals", _check_column(self.normals, "PointCloud normals", n, width=3, kind="float"))
        if self.colors is not None:
            put("colors", _check_column(self.colors, "PointCloud colors", n, width=3, kind="uint8"))
        if self.weights is not None:
            put("weights", _check_column(self.weights, "PointCloud weights", n, width=None, kind="weights"))
        if self.labels is not None:
            put("labels", _check_column(self.labels, "PointCloud labels", n, width=None, kind="int"))
        if not isinstance(self.extra, dict):
            raise WiltfitError(f"PointCloud extra must be a dict of name -> (N,) array; got {type(self.extra).__name__}")
        extra = {}
        for k, v in self.extra.items():
            if not isinstance(k, str) or not _NAME_RE.match(k):
                raise WiltfitError(
                    f"PointCloud extra column name {k!r} must be an identifier (letters, digits, _ . -)"
                )
            if k.lower() in _RESERVED:
                raise WiltfitError(
                    f"PointCloud extra column {k!r} clashes with a column of its own; "
                    "pass it as normals, colors, weights or labels"
                )
            a = np.asarray(v)
            if a.shape != (n,):
                raise WiltfitError(f"PointCloud extra column {k!r} must have shape ({n},); got {a.shape}")
            if a.dtype != bool and not np.issubdtype(a.dtype, np.number):
                raise WiltfitError(f"PointCloud extra column {k!r} must hold numbers; got dtype {a.dtype}")
            extra[k] = _readonly(np.array(a, dtype=a.dtype.newbyteorder("=")))
        object.__setattr__(self, "extra", extra)

    def __len__(self) -> int:
        return len(self.xyz)

    def __repr__(self) -> str:
        cols = [c for c in ("normals", "colors", "weights", "labels") if getattr(self, c) is not None]
        if self.extra:
            cols.append("extra: " + ", ".join(self.extra))
        lo, hi = self.xyz.min(axis=0), self.xyz.max(axis=0)
        size = " x ".join(f"{s:.3g}" for s in hi - lo)
        return f"PointCloud({len(self)} points, {size} cm" + "".join(f"; {c}" for c in cols) + ")"

    def subset(self, mask_or_index) -> "PointCloud":
        """The points a bool mask ``(N,)`` or an array of indices selects, with their columns.

        Raises
        ------
        WiltfitError
            A mask of the wrong length, indices out of range or not integers, or a selection
            of no points.
        """
        n = len(self)
        sel = np.asarray(mask_or_index)
        if sel.dtype == bool:
            if sel.shape != (n,):
                raise WiltfitError(f"a mask selecting points must have shape ({n},); got {sel.shape}")
            idx = np.flatnonzero(sel)
        elif sel.dtype.kind in "iu" or sel.size == 0:
            idx = sel.astype(np.int64).reshape(-1)
            if idx.size and (idx.min() < -n or idx.max() >= n):
                raise WiltfitError(f"point indices must lie in [0, {n}); got {idx.min()}..{idx.max()}")
        else:
            raise WiltfitError(f"subset takes a bool mask or integer indices; got dtype {sel.dtype}")
        if idx.size == 0:
            raise WiltfitError("the selection holds no points")
        take = lambda a: None if a is None else a[idx]  # noqa: E731
        return PointCloud(
            self.xyz[idx], normals=take(self.normals), colors=take(self.colors),
            weights=take(self.weights), labels=take(self.labels),
            extra={k: v[idx] for k, v in self.extra.items()},
        )


# ----------------------------------------------------------------------------- reading
def read_points(path, *, unit: str = "cm", label_column: str | None = None) -> PointCloud:
    """Read a point cloud from a file.

    Parameters
    ----------
    path : str or os.PathLike
        The file; its extension picks the reader:

        ``.ply``
            Binary (little- or big-endian) or ASCII, parsed by trimesh's PLY reader. The vertex
            element gives the points (a mesh's faces are ignored): ``x y z``; normals ``nx ny nz``;
            colours ``red green blue`` (or ``r g b``), uint8, 16-bit or float in [0, 1]; ``weight``;
            labels from the property ``label_column`` names, else from one called ``label``.
            Every other scalar vertex property (``alpha``, ``nir``, ``scalar_*`` ...) goes into
            ``extra`` under its own name.
        ``.xyz``, ``.txt``, ``.csv``, ``.pts``
            Text, comma or whitespace separated; lines starting with ``#`` or ``//`` are comments.
            A first line of column names (case-insensitive, optionally after ``#`` or ``//``)
            names the columns: ``x y z`` (required), ``nx ny nz``, ``r g b`` / ``red green blue``,
            ``weight``, ``label`` (or ``label_column``); others go into ``extra``. **A header is
            the reliable way.** Without one: 3 columns are ``x y z``; 6 are ``x y z nx ny nz``
            when every row of the last three has unit length (within 1 %), else ``x y z r g b``
            when they are integers in 0..255; 7 are ``x y z r g b label`` when columns 4-6 are
            integers in 0..255 and column 7 integers. A ``.pts`` file may start with a line holding
            the point count, and its 4 or 7 columns are ``x y z intensity [r g b]``. Columns that
            cannot be named so go into ``extra`` as ``column4``, ``column5``, ... (1-based).
            Text colours in [0, 1] are fractions, else integers in 0..255.
        ``.las``, ``.laz``
            With ``laspy`` (``pip install 'wiltfit[las]'``; a ``.laz`` needs a LAZ backend too,
            ``pip install 'laspy[lazrs]'``): the scaled coordinates, RGB (16-bit scaled to 8-bit),
            ``classification`` as labels (or the dimension ``label_column`` names), and
            ``intensity``, ``nir`` and any extra-bytes dimensions in ``extra``. LAS files are
            usually in metres: pass ``unit="m"``.
    unit : {"cm", "mm", "m"}, optional
        The unit of the file's coordinates; they are converted to cm. Normals are not scaled.
    label_column : str, optional
        The column (property, dimension) that holds per-point integer labels, e.g. ``"class"``
        or ``"scalar_label"``; case-insensitive. Default ``label`` (``classification`` for LAS).

    Returns
    -------
    PointCloud
        In cm.

    Raises
    ------
    WiltfitError
        Naming the file: it does not exist, has an unknown extension, cannot be parsed, has no
        points, has NaN or infinite coordinates, is more than 2 m across in the given unit, or
        lacks ``label_column``; or ``unit`` is not one of the above; or laspy is needed and not
        installed.

    Examples
    --------
    >>> cloud = read_points("leaf.ply", unit="mm")  # doctest: +SKIP
    """
    factor = _unit_factor(unit)
    if label_column is not None and (not isinstance(label_column, str) or not label_column.strip()):
        raise WiltfitError(f"label_column must be a column name; got {label_column!r}")
    if not isinstance(path, (str, os.PathLike)):
        raise WiltfitError(f"a point file must be given as a path; got {type(path).__name__}")
    p = Path(path)
    what = f"point file {str(p)!r}"
    ext = p.suffix.lower()
    if ext not in _EXTS:
        raise WiltfitError(
            f"{what} has an unknown extension {p.suffix or '(none)'!r}; point clouds are read from "
            + ", ".join(_EXTS)
        )
    if not p.exists():
        raise WiltfitError(f"{what} does not exist")
    if p.is_dir():
        raise WiltfitError(f"{what} is a directory, not a file")
    if ext == ".ply":
        cols = _read_ply(p, what, label_column)
    elif ext in _LAS_EXTS:
        cols = _read_las(p, what, label_column)
    else:
        cols = _read_text(p, what, ext, label_column)
    xyz = cols.pop("xyz")
    if xyz.shape[0] == 0:
        raise WiltfitError(f"{what} has no points")
    xyz = check_cloud(np.asarray(xyz, dtype=np.float64) * factor, what, unit=unit)
    try:
        return PointCloud(xyz, **cols)
    except WiltfitError as e:
        raise WiltfitError(f"{what}: {e}") from None


def _lower_map(names) -> dict[str, str]:
    """lower-case name -> name as given (the first one of each)."""
    out: dict[str, str] = {}
    for n in names:
        out.setdefault(n.lower(), n)
    return out


def _colours(a: np.ndarray, what: str) -> np.ndarray:
    """(N, 3) colours as uint8: uint8 as is; floats in [0, 1] as fractions; integers in 0..255
    as 8-bit; other non-negative integers up to 65535 as 16-bit (scaled by 1/257)."""
    if a.dtype == np.uint8:
        return np.array(a)
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)) or (a.size and a.min() < 0):
        raise WiltfitError(f"{what}: colours must be finite and non-negative")
    if a.size == 0:
        return a.astype(np.uint8)
    integral = bool(np.all(a == np.round(a)))
    hi = float(a.max())
    if hi <= 1.0:
        return np.round(a * 255.0).astype(np.uint8)
    if integral and hi <= 255:
        return a.astype(np.uint8)
    if integral and hi <= 65535:
        return np.round(a / 257.0).astype(np.uint8)
    raise WiltfitError(
        f"{what}: colours must be fractions in [0, 1] or integers in 0..255 (or 16-bit); "
        f"got values up to {hi:g}"
    )


def _labels(a: np.ndarray, what: str, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind in "iu":
        return a.astype(np.int64)
    if a.dtype.kind == "b":
        return a.astype(np.int64)
    if a.dtype.kind == "f" and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
        return a.astype(np.int64)
    raise WiltfitError(f"{what}: the label column {name!r} must hold integers")


def _columns(get, names: list[str], what: str, label_column: str | None, *, default_label: str = _LABEL_NAME) -> dict:
    """Sort named per-point columns into PointCloud fields. ``get(name)`` returns a column."""
    low = _lower_map(names)
    used: set[str] = set()

    def take(group):
        if all(g in low for g in group):
            used.update(low[g] for g in group)
            return np.column_stack([np.asarray(get(low[g])).reshape(-1) for g in group])
        return None

    xyz = take(_XYZ)
    if xyz is None:
        missing = [c for c in _XYZ if c not in low]
        raise WiltfitError(
            f"{what} has no {', '.join(missing)} column{'s' if len(missing) > 1 else ''} "
            f"(its columns: {', '.join(names) or 'none'})"
        )
    out: dict = {"xyz": xyz}
    for group in _NORMAL_NAMES:
        nrm = take(group)
        if nrm is not None:
            out["normals"] = nrm.astype(np.float64)
            break
    for group in _COLOUR_NAMES:
        if all(g in low for g in group):
            cols = [np.asarray(get(low[g])).reshape(-1) for g in group]
            used.update(low[g] for g in group)
            stacked = np.column_stack(cols)
            out["colors"] = _colours(stacked, what)
            break
    for w in _WEIGHT_NAMES:
        if w in low:
            used.add(low[w])
            out["weights"] = np.asarray(get(low[w])).reshape(-1)
            break
    lab = (label_column or default_label).lower()
    if lab in low:
        used.add(low[lab])
        out["labels"] = _labels(np.asarray(get(low[lab])).reshape(-1), what, low[lab])
    elif label_column is not None:
        raise WiltfitError(
            f"{what} has no column {label_column!r} for the labels (its columns: {', '.join(names)})"
        )
    out["extra"] = {n: np.asarray(get(n)).reshape(-1) for n in names if n not in used}
    return out


# .... PLY
def _read_ply(p: Path, what: str, label_column: str | None) -> dict:
    from trimesh.exchange.ply import load_ply

    with open(p, "rb") as fh:
        head = fh.read(4)
        if head[:3].lower() != b"ply":
            raise WiltfitError(f"{what} is not a PLY file (it does not start with 'ply')")
        fh.seek(0)
        with warnings.catch_warnings():
            # numpy's text parser only warns on a malformed ASCII row
            warnings.filterwarnings("error", message=".*could not be read to its end")
            try:
                kw = load_ply(fh, fix_texture=False, skip_materials=True)
            except Exception as e:  # trimesh raises many kinds on a broken file
                raise WiltfitError(f"{what} is not a readable PLY file ({type(e).__name__}: {e})") from None
    raw = kw.get("metadata", {}).get("_ply_raw")
    if raw is None:  # pragma: no cover - a trimesh without the raw elements
        v = kw.get("vertices")
        if v is None or len(v) == 0:
            return {"xyz": np.zeros((0, 3))}
        out = {"xyz": np.asarray(v, dtype=np.float64)}
        if kw.get("vertex_normals") is not None:
            out["normals"] = np.asarray(kw["vertex_normals"], dtype=np.float64)
        if kw.get("vertex_colors") is not None:
            out["colors"] = _colours(np.asarray(kw["vertex_colors"])[:, :3], what)
        return out
    vert = raw.get("vertex")
    if vert is None or vert.get("length", 0) == 0:
        return {"xyz": np.zeros((0, 3))}
    n = int(vert["length"])
    data = vert.get("data")
    if data is None:
        raise WiltfitError(f"{what} is not a readable PLY file (its vertex data could not be read)")
    props = [k for k, dt in vert["properties"].items() if "$LIST" not in dt and "(" not in dt]

    def get(name):
        a = np.asarray(data[name])
        if a.ndim == 2 and a.shape[1] == 1:
            a = a[:, 0]
        if a.shape != (n,):
            raise WiltfitError(
                f"{what} is truncated or corrupt: its vertex property {name!r} holds "
                f"{a.shape[0]} of {n} values"
            )
        return a.astype(a.dtype.newbyteorder("="))

    try:
        for name in props:  # every column whole before anything else
            get(name)
    except (KeyError, IndexError, ValueError) as e:
        if isinstance(e, WiltfitError):
            raise
        raise WiltfitError(f"{what} is truncated or corrupt ({type(e).__name__}: {e})") from None
    return _columns(get, props, what, label_column)


# .... text
def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _split(line: str, delim: str | None) -> list[str]:
    return [t.strip().strip('"').strip("'") for t in (line.split(delim) if delim else line.split())]


def _read_text(p: Path, what: str, ext: str, label_column: str | None) -> dict:
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise WiltfitError(f"{what} is not a text file of points (it is not UTF-8 text)") from None
    except OSError as e:
        raise WiltfitError(f"{what} cannot be read ({e.strerror or e})") from None
    lines = text.splitlines()
    i = 0
    while i < len(lines) and not lines[i].strip():
        i += 1
    header = None
    if i < len(lines):
        first = lines[i].strip()
        body = first.lstrip("#").lstrip("/").strip() if first.startswith(("#", "//")) else first
        delim = "," if "," in body else (";" if ";" in body else None)
        toks = _split(body, delim)
        if toks and not any(_is_number(t) for t in toks) and {"x", "y", "z"} <= {t.lower() for t in toks}:
            header = toks
            i += 1
        elif not first.startswith(("#", "//")) and any(not _is_number(t) for t in toks):
            raise WiltfitError(
                f"{what}: its first line {first[:80]!r} is neither numbers nor a header naming "
                "x, y and z"
            )
    data_lines = [ln for ln in lines[i:] if ln.strip() and not ln.lstrip().startswith(("#", "//"))]
    if ext == ".pts" and header is None and data_lines and len(data_lines[0].split()) == 1 and len(data_lines) > 1:
        data_lines = data_lines[1:]  # the point count
    if not data_lines:
        return {"xyz": np.zeros((0, 3))}
    delim = "," if "," in data_lines[0] else (";" if ";" in data_lines[0] else None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # loadtxt's "empty input"
            arr = np.loadtxt(io.StringIO("\n".join(data_lines)), delimiter=delim, ndmin=2, dtype=np.float64)
    except ValueError as e:
        raise WiltfitError(f"{what} is not a table of numbers ({e})") from None
    ncol = arr.shape[1]
    if header is not None:
        if len(header) != ncol:
            raise WiltfitError(f"{what}: its header names {len(header)} columns but its rows have {ncol}")
        if len({h.lower() for h in header}) != len(header):
            raise WiltfitError(f"{what}: its header names a column twice ({', '.join(header)})")
        names = header
    else:
        names = _guess_names(arr, ext)
    index = {n: k for k, n in enumerate(names)}
    return _columns(lambda n: arr[:, index[n]], names, what, label_column)


def _guess_names(arr: np.ndarray, ext: str) -> list[str]:
    """Column names for a headerless table (see :func:`read_points`)."""
    ncol = arr.shape[1]
    if ncol < 3:
        raise WiltfitError(f"a table of points needs at least 3 columns (x y z); this one has {ncol}")
    rest = [f"column{k + 1}" for k in range(ncol)]
    names = ["x", "y", "z", *rest[3:]]

    def rgb_like(cols):
        c = arr[:, cols]
        return bool(np.all(c == np.round(c)) and c.min() >= 0 and c.max() <= 255)

    if ext == ".pts":
        if ncol == 4:
            return ["x", "y", "z", "intensity"]
        if ncol == 7 and rgb_like([4, 5, 6]):
            return ["x", "y", "z", "intensity", "r", "g", "b"]
        return names
    if ncol == 6:
        norms = np.linalg.norm(arr[:, 3:6], axis=1)
        if np.all(np.abs(norms - 1.0) <= 0.01):
            return ["x", "y", "z", "nx", "ny", "nz"]
        if rgb_like([3, 4, 5]):
            return ["x", "y", "z", "r", "g", "b"]
    if ncol == 7 and rgb_like([3, 4, 5]) and np.all(arr[:, 6] == np.round(arr[:, 6])):
        return ["x", "y", "z", "r", "g", "b", "label"]
    return names


# .... LAS
def _read_las(p: Path, what: str, label_column: str | None) -> dict:
    try:
        import laspy
    except ImportError:
        raise WiltfitError(
            f"reading {what} needs laspy, which is not installed: pip install 'wiltfit[las]'"
        ) from None
    try:
        las = laspy.read(p)
    except laspy.errors.LaspyException as e:
        hint = ""
        if "LazBackend" in str(e) or "laz" in str(e).lower():
            hint = "; a .laz file needs a LAZ backend: pip install 'laspy[lazrs]'"
        raise WiltfitError(f"{what} is not a readable LAS file ({e}){hint}") from None
    except Exception as e:
        raise WiltfitError(f"{what} is not a readable LAS file ({type(e).__name__}: {e})") from None
    n = len(las.points)
    if n == 0:
        return {"xyz": np.zeros((0, 3))}
    dims = list(las.point_format.dimension_names)
    low = _lower_map(dims)
    out: dict = {"xyz": np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)}
    if all(c in low for c in ("red", "green", "blue")):
        out["colors"] = _colours(np.column_stack([np.asarray(las[c]) for c in ("red", "green", "blue")]), what)
    lab = (label_column or "classification").lower()
    if lab in low:
        out["labels"] = _labels(np.asarray(las[low[lab]]), what, low[lab])
    elif label_column is not None:
        raise WiltfitError(f"{what} has no dimension {label_column!r} for the labels (its dimensions: {', '.join(dims)})")
    extra_dims = list(las.point_format.extra_dimension_names)
    el = _lower_map(extra_dims)
    for group in _NORMAL_NAMES:
        if all(g in el for g in group):
            out["normals"] = np.column_stack([np.asarray(las[el[g]], dtype=np.float64) for g in group])
            extra_dims = [d for d in extra_dims if d.lower() not in group]
            break
    extra = {}
    for d in ("intensity", "nir", *extra_dims):
        if d in dims and d.lower() != lab:
            a = np.asarray(las[d])
            if a.ndim == 1:
                extra[d] = a
    out["extra"] = extra
    return out


# ----------------------------------------------------------------------------- depth images
def _check_intrinsics(K) -> np.ndarray:
    a = np.asarray(K)
    form = "a 3x3 pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in px"
    if a.shape != (3, 3):
        raise WiltfitError(f"K must be {form}; got shape {a.shape}")
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise WiltfitError(f"K must be {form} of finite numbers")
    a = a.astype(np.float64)
    if not np.allclose(a[2], (0.0, 0.0, 1.0), atol=1e-9) or a[1, 0] != 0.0:
        raise WiltfitError(f"K must be {form}; got {a.tolist()}")
    if a[0, 0] <= 0 or a[1, 1] <= 0:
        raise WiltfitError(f"K's focal lengths fx, fy must be positive (px); got {a[0, 0]:g}, {a[1, 1]:g}")
    return a


def _check_rigid(T, name: str) -> np.ndarray:
    a = np.asarray(T)
    if a.shape != (4, 4):
        raise WiltfitError(f"{name} must be a 4x4 rigid transform (cm); got shape {a.shape}")
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise WiltfitError(f"{name} must be a 4x4 rigid transform of finite numbers")
    a = a.astype(np.float64)
    if not np.allclose(a[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise WiltfitError(f"{name}'s last row must be (0, 0, 0, 1); got {a[3].tolist()}")
    R = a[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise WiltfitError(f"{name}'s upper-left 3x3 must be a rotation (orthonormal, determinant +1)")
    return a


#: OpenCV camera axes (x right, y down, z forward) -> wiltfit world of a camera looking
#: horizontally along +Y: X = x, Y = z, Z = -y.
_CV_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def points_from_depth(
    depth,
    K,
    *,
    mask=None,
    depth_unit: str = "mm",
    rgb=None,
    camera_to_world=None,
) -> PointCloud:
    """Back-project a depth image into points, cm.

    Parameters
    ----------
    depth : (H, W) array
        Depth along the camera's optical axis (its z, not the distance along the ray), in
        ``depth_unit``; integer (e.g. a uint16 sensor image) or float. Pixels of depth 0, NaN or
        infinity are skipped (no reading).
    K : (3, 3) array
        Pinhole intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in px; pixel centres at
        integer ``(u, v) = (column, row)``, so pixel ``(u, v)`` at depth ``d`` is the camera point
        ``d * K^-1 (u, v, 1)``.
    mask : (H, W) bool, optional
        Only these pixels (e.g. a leaf's silhouette); 0/1 integers are accepted.
    depth_unit : {"mm", "cm", "m"}, optional
        The unit of ``depth``; the points are in cm. Default mm (most depth sensors).
    rgb : (H, W, 3) array, optional
        The registered colour image (uint8, or float in [0, 1]): each point takes its pixel's
        colour.
    camera_to_world : (4, 4) array, optional
        A rigid transform (translation in cm) from OpenCV camera coordinates (x right, y down,
        z forward) to the world. Without it the points are in the world of a camera that looks
        horizontally along +Y from the origin: ``X = x``, ``Y = z``, ``Z = -y`` (so +Z is up
        and image right is +X, as in a side view).

    Returns
    -------
    PointCloud
        One point per valid pixel, in row-major pixel order, with ``colors`` when ``rgb`` is
        given and the pixel of each point in ``extra["u"]`` and ``extra["v"]`` (int32).

    Raises
    ------
    WiltfitError
        A depth image that is not ``(H, W)`` numbers or has negative depths; ``K`` not a
        pinhole matrix with positive focal lengths; a mask or colour image of another size;
        a unit not listed; ``camera_to_world`` not rigid; no valid pixel; or points more than
        2 m across (a wrong ``depth_unit``, or a scene without a ``mask``).

    Examples
    --------
    >>> import numpy as np
    >>> K = np.array([[100.0, 0, 2], [0, 100, 2], [0, 0, 1]])
    >>> c = points_from_depth(np.full((5, 5), 500, np.uint16), K)  # a wall 50 cm away
    >>> c.xyz[12].tolist()  # the centre pixel: straight ahead
    [0.0, 50.0, 0.0]
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise WiltfitError(f"depth must be an (H, W) image; got ndim {d.ndim}")
    if d.shape[0] < 1 or d.shape[1] < 1:
        raise WiltfitError(f"depth must be an (H, W) image; got shape {d.shape}")
    if d.dtype == bool or not np.issubdtype(d.dtype, np.number) or np.iscomplexobj(d):
        raise WiltfitError(f"depth must hold numbers; got dtype {d.dtype}")
    factor = _unit_factor(depth_unit, "depth_unit")
    Kc = _check_intrinsics(K)
    d = d.astype(np.float64)
    finite = np.isfinite(d)
    neg = finite & (d < 0)
    if neg.any():
        raise WiltfitError(
            f"depth has {int(neg.sum())} negative values (down to {d[neg].min():g}); "
            "depth must be >= 0 (0 means no reading)"
        )
    valid = finite & (d > 0)
    if mask is not None:
        m = check_mask(mask, "mask", integers=True)
        if m.shape != d.shape:
            raise WiltfitError(f"mask must have the depth image's shape {d.shape}; got {m.shape}")
        valid &= m
    colours = None
    if rgb is not None:
        from .images import _as_rgb_array

        img = _as_rgb_array(np.asarray(rgb), "rgb")
        if img.shape[:2] != d.shape:
            raise WiltfitError(f"rgb must have the depth image's size {d.shape}; got {img.shape[:2]}")
    T = None if camera_to_world is None else _check_rigid(camera_to_world, "camera_to_world")
    v, u = np.nonzero(valid)
    if v.size == 0:
        where = " inside the mask" if mask is not None else ""
        raise WiltfitError(f"depth has no valid pixel{where} (all are 0, NaN or infinite)")
    z = d[v, u] * factor
    fx, s, cx = Kc[0]
    fy, cy = Kc[1, 1], Kc[1, 2]
    yn = (v - cy) / fy
    xn = (u - cx - s * yn) / fx
    cam = np.column_stack([xn * z, yn * z, z])
    if T is None:
        xyz = cam @ _CV_TO_WORLD.T
    else:
        xyz = cam @ T[:3, :3].T + T[:3, 3]
    if rgb is not None:
        colours = img[v, u]
    try:
        xyz = check_cloud(xyz, "the points of the depth image", unit=depth_unit)
    except WiltfitError as e:
        if mask is None and "across" in str(e):
            raise WiltfitError(f"{e}; or pass mask= to keep the leaf alone") from None
        raise
    return PointCloud(
        xyz, colors=colours, extra={"u": u.astype(np.int32), "v": v.astype(np.int32)}
    )


# ----------------------------------------------------------------------------- one leaf
#: Edges of the neighbour graph :func:`select_leaf` builds at most (about 16 bytes each).
_MAX_PAIRS = 40_000_000


def _default_radius(tree, xyz: np.ndarray) -> float:
    """Twice the median distance of a point to its 6th nearest neighbour (from up to 20 000
    points): about 3 spacings on a regular scan, and wide enough that the edges of a randomly
    sampled surface stay linked. 0 when every point coincides."""
    n = len(xyz)
    if n < 2:
        return 0.0
    k = min(6, n - 1)
    idx = np.arange(n) if n <= 20_000 else np.random.default_rng(0).choice(n, 20_000, replace=False)
    dist, _ = tree.query(xyz[idx], k=k + 1)
    dk = dist[:, k]
    dk = dk[dk > 0]
    return 2.0 * float(np.median(dk)) if dk.size else 0.0


def _clusters(tree, xyz: np.ndarray, radius: float) -> np.ndarray:
    """Connected-component label of each point, points linked within ``radius``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(xyz)
    sample = xyz if n <= 2000 else xyz[np.random.default_rng(1).choice(n, 2000, replace=False)]
    per_point = tree.query_ball_point(sample, radius, return_length=True).mean()
    if per_point * n / 2 > _MAX_PAIRS:
        raise WiltfitError(
            f"radius_cm {radius:g} links each point to about {per_point:.0f} others "
            f"({per_point * n / 2:.2g} links for {n} points): use a smaller radius"
        )
    pairs = tree.query_pairs(radius, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    return lab


def select_leaf(cloud, *, seed_xyz=None, label=None, radius_cm: float | None = None) -> PointCloud:
    """Pick one leaf's points out of a cloud of a whole plant.

    Parameters
    ----------
    cloud : PointCloud or (N, 3) array
        The cloud, cm.
    seed_xyz : (3,) float, optional
        A point on the leaf, cm: the leaf is the connected cluster holding the cloud's point
        nearest to it.
    label : int, optional
        The leaf is the points labelled so (``cloud.labels == label``). With ``seed_xyz`` too,
        it is the cluster holding the seed among those points.
    radius_cm : float, optional
        Points closer than this are linked into one cluster. Default twice the median distance
        of a point to its 6th nearest neighbour: about three point spacings on a regular scan,
        and enough to keep the sparser edges of an irregularly sampled leaf linked to it.

    Returns
    -------
    PointCloud
        The chosen points with their columns. With neither ``seed_xyz`` nor ``label``: the
        largest cluster.

    Raises
    ------
    WiltfitError
        The cloud has no labels or not ``label``; ``seed_xyz`` is not a finite point or lies
        more than three radii from every point; ``radius_cm`` is not positive or so large that
        the graph of neighbours would not fit in memory.

    Notes
    -----
    The clusters are the connected components (``scipy.sparse.csgraph``) of the graph that
    links the pairs of points closer than the radius (``scipy.spatial.cKDTree``); a cloud of
    200 000 points takes well under a second.
    """
    from scipy.spatial import cKDTree

    if not isinstance(cloud, PointCloud):
        cloud = PointCloud(check_cloud(cloud, "cloud"))
    seed = None if seed_xyz is None else finite_vector(seed_xyz, "seed_xyz", 3, "a point (x, y, z) in cm")
    keep = np.arange(len(cloud))
    if label is not None:
        if isinstance(label, bool) or not isinstance(label, (int, np.integer)):
            raise WiltfitError(f"label must be an integer; got {label!r}")
        if cloud.labels is None:
            raise WiltfitError("the cloud has no labels to select by (read it with label_column=...)")
        keep = np.flatnonzero(cloud.labels == label)
        if keep.size == 0:
            present = np.unique(cloud.labels)
            shown = ", ".join(map(str, present[:20])) + (", ..." if present.size > 20 else "")
            raise WiltfitError(f"label {label} is not in the cloud (its labels: {shown})")
        if seed is None:
            return cloud.subset(keep)
    xyz = cloud.xyz[keep]
    tree = cKDTree(xyz)
    if radius_cm is None:
        radius = _default_radius(tree, xyz) or 1e-9
    else:
        radius = check_positive(radius_cm, "radius_cm", "cm")
    nearest = None
    if seed is not None:
        dist, nearest = tree.query(seed)
        if dist > 3.0 * radius:
            within = f" labelled {label}" if label is not None else ""
            raise WiltfitError(
                f"seed_xyz {seed.tolist()} is {dist:.3g} cm from the nearest point{within}, more than "
                f"three linking radii ({3 * radius:.3g} cm): is it in the cloud's frame, in cm?"
            )
    lab = _clusters(tree, xyz, radius)
    if seed is not None:
        chosen = lab == lab[int(nearest)]
    else:
        chosen = lab == np.argmax(np.bincount(lab))
    return cloud.subset(keep[chosen])


# ----------------------------------------------------------------------------- writing
_PLY_TYPES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int",
              "u4": "uint", "f4": "float", "f8": "double"}


def _ply_column(a: np.ndarray) -> np.ndarray:
    """A column in a dtype PLY has (64-bit integers narrowed when they fit, else double)."""
    if a.dtype == bool:
        return a.astype(np.uint8)
    if a.dtype.kind == "f" and a.dtype.itemsize < 4:
        return a.astype(np.float32)
    if a.dtype.kind in "iu" and a.dtype.itemsize == 8:
        for t in (np.int32, np.uint32):
            info = np.iinfo(t)
            if a.size == 0 or (a.min() >= info.min and a.max() <= info.max):
                return a.astype(t)
        return a.astype(np.float64)
    return a


def write_points_ply(path, cloud: PointCloud) -> None:
    """Write a cloud as a binary little-endian PLY file, atomically.

    The vertex element holds ``x y z`` (double, cm), ``nx ny nz`` (double), ``red green blue``
    (uchar), ``weight`` (double), ``label`` (int) and the ``extra`` columns in their own types
    (64-bit integers as ``int``/``uint`` when they fit, else ``double``), each only when the
    cloud has it; :func:`read_points` reads the file back to the same cloud.

    Parameters
    ----------
    path : str or os.PathLike
        The file to write (replaced if it exists); its folder must exist.
    cloud : PointCloud

    Raises
    ------
    WiltfitError
        ``cloud`` is not a PointCloud, or the folder does not exist.
    """
    from . import _atomic

    if not isinstance(cloud, PointCloud):
        raise WiltfitError(f"cloud must be a PointCloud; got {type(cloud).__name__}")
    p = Path(path)
    if not p.parent.is_dir():
        raise WiltfitError(f"cannot write {str(p)!r}: its folder does not exist")
    cols: list[tuple[str, np.ndarray]] = [(c, cloud.xyz[:, k]) for k, c in enumerate(_XYZ)]
    if cloud.normals is not None:
        cols += [(c, cloud.normals[:, k]) for k, c in enumerate(("nx", "ny", "nz"))]
    if cloud.colors is not None:
        cols += [(c, cloud.colors[:, k]) for k, c in enumerate(("red", "green", "blue"))]
    if cloud.weights is not None:
        cols.append(("weight", cloud.weights))
    if cloud.labels is not None:
        cols.append(("label", _ply_column(cloud.labels)))
    cols += [(k, _ply_column(v)) for k, v in cloud.extra.items()]
    dtype = np.dtype([(name, a.dtype.newbyteorder("<")) for name, a in cols])
    rec = np.empty(len(cloud), dtype=dtype)
    for name, a in cols:
        rec[name] = a
    header = ["ply", "format binary_little_endian 1.0", "comment wiltfit point cloud, cm",
              f"element vertex {len(cloud)}"]
    header += [f"property {_PLY_TYPES[a.dtype.str[1:]]} {name}" for name, a in cols]
    header.append("end_header")
    data = ("\n".join(header) + "\n").encode("ascii") + rec.tobytes()
    _atomic.write_bytes(p, data)
