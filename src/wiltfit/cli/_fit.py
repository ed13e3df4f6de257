"""``wiltfit fit``: fit the wilting model to one photo or point cloud and write the 3D leaf and
its traits.

::

    wiltfit fit PHOTO --template SCAN --template-px-per-cm F [--template-base U,V --template-tip U,V]
                      --px-per-cm F [--base U,V] [--view side|top] --out DIR
    wiltfit fit PHOTO --leaf PRESET --length-cm F --px-per-cm F [--base U,V] [--view side|top] --out DIR
    wiltfit fit CLOUD (--template SCAN --template-px-per-cm F ... | --leaf PRESET --length-cm F)
                      [--points-unit mm|cm|m] [--base-xyz X,Y,Z] [--seed-xyz X,Y,Z] [--label N] --out DIR

Writes ``DIR/fit.json`` (traits, IoU, per-joint t, converged flag, pose, standard errors, ...),
``DIR/overlay.png`` and ``DIR/leaf.glb`` (the fitted leaf textured with the scan, in glTF's metres,
+Y up). Everything is written into a temporary folder beside DIR and renamed into place at the
end, so DIR is either complete or untouched. Exit status 0 when the fit converged; 3 when it ran
but did not (every output written, ``"converged": false`` and the reason in fit.json, one warning
line); 2 on bad input (a photo with no leaf, a bad number) with one line on stderr and nothing
written.

A CLOUD is a file whose extension is a point-cloud format (``.ply .xyz .txt .csv .pts .las
.laz``, read by :func:`wiltfit.read_points` in ``--points-unit``, default cm); anything else is a
photo. It is fitted by :func:`wiltfit.fit_points` and DIR gets ``fit.json`` (``"input":
"points"``, ``pose.base_xyz`` where the leaf base is in the cloud's frame, ``quality`` the points'
distances to the leaf), ``points.png`` (the cloud with the fitted leaf over it) and ``leaf.glb``
(base at the origin, as for a photo). ``--seed-xyz`` / ``--label`` pick one leaf out of a
whole-plant cloud (:func:`wiltfit.select_leaf`); without them the whole cloud is the leaf.
``--base-xyz`` is a hint where the leaf base is. Coordinates given are cm in the cloud's frame.

Compiled solvers are kept in JAX's persistent compilation cache (``$WILTFIT_CACHE_DIR``, else
``$XDG_CACHE_HOME/wiltfit/jax`` or ``~/.cache/wiltfit/jax``), so a second run starts faster.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from .._cache import cache_dir as cache_dir  # the cache batch workers share
from .._cache import enable_cache as enable_cache

log = logging.getLogger("wiltfit")

from ..outputs import OUTPUTS as OUTPUTS  # the files ``wiltfit fit`` writes into DIR
from ..outputs import POINTS_OUTPUTS as POINTS_OUTPUTS  # ... for a point cloud
from ..outputs import fit_summary as fit_summary
from ..outputs import points_summary as points_summary
from ..outputs import write_outputs as write_outputs


def one_line_error(parser: argparse.ArgumentParser):
    """argparse's errors as one line on stderr and exit status 2 (no usage block)."""

    def error(message: str):
        msg = " ".join(str(message).split())
        sys.stderr.write(f"{parser.prog}: error: {msg} (see --help)\n")
        raise SystemExit(2)

    return error


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit",
        help="fit the wilting model to a photo or a point cloud: 3D leaf, traits, figure",
        description=(
            "Fit per-joint wilting t and the leaf's pose to the silhouette in PHOTO, or to the 3D "
            "points in CLOUD, given a template of the same leaf: its flat top-view scan "
            "(--template) or a preset with a length (--leaf, --length-cm). A side view looks "
            "along +Y (image right +X, image up +Z); a top view and a scan look along -Z (image "
            "right +X, image up +Y). A CLOUD is a file whose extension is a point-cloud format "
            "(.ply .xyz .txt .csv .pts .las .laz), in cm with +Z up unless --points-unit says "
            "otherwise; anything else is a photo."
        ),
    )
    p.add_argument(
        "photo", metavar="PHOTO|CLOUD", nargs="+",
        help=(
            "photo of the wilted leaf (RGB image file); with several photos (same camera, same leaf "
            "template) DIR gets one folder per photo and traits.csv, one row per photo. Or one point "
            "cloud of the leaf (or of a plant, with --seed-xyz or --label)"
        ),
    )
    tpl = p.add_argument_group("template (a scan, or a preset with a length)")
    tpl.add_argument("--template", metavar="SCAN", help="flat top-view image of the leaf")
    tpl.add_argument("--template-px-per-cm", type=float, metavar="F", help="scale of SCAN, px/cm")
    tpl.add_argument("--template-base", metavar="U,V", help="leaf base pixel in SCAN (found when absent)")
    tpl.add_argument("--template-tip", metavar="U,V", help="leaf tip pixel in SCAN (found when absent)")
    tpl.add_argument("--leaf", metavar="PRESET", help="leaf preset instead of a scan (cucumber, watermelon)")
    tpl.add_argument("--length-cm", type=float, metavar="F", help="leaf length for --leaf, cm")
    p.add_argument("--px-per-cm", type=float, metavar="F", help="scale of PHOTO, px/cm (required for a photo)")
    p.add_argument("--base", metavar="U,V", help="leaf base pixel in PHOTO (found when absent)")
    p.add_argument("--view", choices=("side", "top"), default=None, help="view of PHOTO (default side)")
    pts = p.add_argument_group("point cloud (CLOUD instead of PHOTO; coordinates in cm, in the cloud's frame)")
    pts.add_argument("--points-unit", choices=("mm", "cm", "m"), default=None, help="unit of CLOUD's coordinates (default cm)")
    pts.add_argument("--base-xyz", metavar="X,Y,Z", help="where the leaf base is, cm: a hint (found when absent)")
    pts.add_argument("--seed-xyz", metavar="X,Y,Z", help="a point on the leaf, cm: fit the cluster of CLOUD holding it")
    pts.add_argument("--label", type=int, metavar="N", help="fit the points of CLOUD labelled N (its 'label' column)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--solver", default="levenberg-marquardt",
        choices=("levenberg-marquardt", "dogleg", "gauss-newton", "bfgs"),
        help="optimistix solver (default levenberg-marquardt)",
    )
    p.add_argument("--no-cache", action="store_true", help="do not use the persistent cache (compiled solvers, templates)")
    p.error = one_line_error(p)
    p.set_defaults(func=run)


def _pixel(text: str | None, name: str):
    from .._errors import WiltfitError

    if text is None:
        return None
    try:
        u, v = (float(x) for x in text.split(","))
    except ValueError:
        raise WiltfitError(f"{name} must be a pixel U,V (column,row); got {text!r}") from None
    if not (u == u and v == v) or abs(u) == float("inf") or abs(v) == float("inf"):
        raise WiltfitError(f"{name} must be finite; got {text!r}")
    return (u, v)


def check_out(out, allowed=OUTPUTS) -> None:
    from pathlib import Path

    from .._errors import WiltfitError

    d = Path(out)
    if d.exists():
        if not d.is_dir():
            raise WiltfitError(f"--out {d} exists and is not a folder")
        other = sorted(p.name for p in d.iterdir() if p.name not in allowed)
        if other:
            raise WiltfitError(
                f"--out {d} holds other files ({', '.join(other[:3])}); choose an empty or new folder"
            )
    parent = d.resolve().parent
    if not parent.is_dir():
        raise WiltfitError(f"the folder above --out does not exist: {parent}")
    if not os.access(parent, os.W_OK):
        raise WiltfitError(f"cannot write into {parent} (for --out {d})")


def _template_args(args) -> dict:
    """The template's arguments, checked: ``{"scan": (tpx, base, tip)}`` or ``{"length": L}``."""
    from .._errors import WiltfitError
    from ..images import check_positive

    if (args.template is None) == (args.leaf is None):
        raise WiltfitError("give either --template SCAN (with --template-px-per-cm) or --leaf PRESET (with --length-cm)")
    if args.template is not None:
        tpx = check_positive(args.template_px_per_cm, "--template-px-per-cm")
        tbase = _pixel(args.template_base, "--template-base")
        ttip = _pixel(args.template_tip, "--template-tip")
        if args.length_cm is not None:
            raise WiltfitError("--length-cm goes with --leaf; a scan's length comes from --template-px-per-cm")
        return {"scan": (tpx, tbase, ttip)}
    length = check_positive(args.length_cm, "--length-cm")
    if args.template_px_per_cm is not None or args.template_base or args.template_tip:
        raise WiltfitError("--template-px-per-cm/--template-base/--template-tip go with --template, not --leaf")
    return {"length": length}


def _load_scan(args, targs):
    """The scan image (None for a preset), its base and tip pixels checked against it."""
    from .._errors import WiltfitError
    from ..images import load_image

    if args.template is None:
        return None
    _, tbase, ttip = targs["scan"]
    scan = load_image(args.template)
    for nm, p in (("--template-base", tbase), ("--template-tip", ttip)):
        if p is not None and not (0 <= p[0] < scan.shape[1] and 0 <= p[1] < scan.shape[0]):
            raise WiltfitError(f"{nm} {p[0]:g},{p[1]:g} lies outside the scan ({scan.shape[1]}x{scan.shape[0]} px)")
    return scan


def _start_jax(args) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    logging.getLogger("jax").setLevel(logging.WARNING)
    if not args.no_cache:
        enable_cache()


def _prefetch(template, view: str, solver) -> None:
    """Load the fit's compiled programs in a thread while the photo is segmented (about a
    second saved on a warm cache; the fit waits for the thread where it needs them), then
    import what the overlay is drawn with while the fit runs."""
    import threading

    from ..fit import prefetch

    def run():
        try:
            prefetch(template, view=view, solver=solver)
            import matplotlib.backends.backend_agg  # noqa: F401
            import matplotlib.figure  # noqa: F401
            import mpl_toolkits.mplot3d  # noqa: F401
        except Exception:  # noqa: BLE001 -- only a speed-up: the fit loads what it needs itself
            log.debug("prefetch failed", exc_info=True)

    threading.Thread(target=run, name="wiltfit-prefetch", daemon=True).start()


def _build_template(args, targs, scan):
    """``(template, template_desc)``: the LeafModel and fit.json's description of it."""
    from .._cache import cached_template

    if args.template is not None:
        tpx, tbase, ttip = targs["scan"]
        template = cached_template(scan=scan, px_per_cm=tpx, base=tbase, tip=ttip)
        return template, {"scan": str(args.template), "px_per_cm": tpx}
    length = targs["length"]
    return cached_template(preset=args.leaf, length_cm=length), {"preset": args.leaf, "length_cm": length}


#: Options of a photo only, and of a point cloud only (the attribute and the flag).
_PHOTO_ONLY = (("px_per_cm", "--px-per-cm"), ("base", "--base"), ("view", "--view"))
_POINTS_ONLY = (("points_unit", "--points-unit"), ("base_xyz", "--base-xyz"), ("seed_xyz", "--seed-xyz"), ("label", "--label"))


def _not_an_image_hint(paths) -> str:
    """For a PHOTO whose extension is no image format: the words that say it was taken for a
    photo, and what a point cloud's file is called ("" otherwise)."""
    from pathlib import Path

    from PIL import Image

    from .._points_input import POINTS_EXTS

    known = Image.registered_extensions()
    odd = [p for p in paths if Path(p).suffix.lower() not in known]
    if not odd:
        return ""
    return f"; {odd[0]} is taken for a photo (a point cloud is a {', '.join(POINTS_EXTS)} file)"


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from .._errors import WiltfitError
    from .._points_input import is_points_path
    from ..images import check_positive

    # ---- cheap checks first: a mistake costs no JAX start-up
    clouds = [p for p in args.photo if is_points_path(p)]
    if clouds:
        if len(args.photo) > 1:
            raise WiltfitError(
                f"give one point cloud ({clouds[0]}) at a time, and no photos with it; "
                "`wiltfit batch` fits a manifest of several"
            )
        return _run_points(args)
    for attr, flag in _POINTS_ONLY:
        if getattr(args, attr, None) is not None:
            raise WiltfitError(f"{flag} goes with a point cloud (.ply, .xyz, .txt, .csv, .pts, .las, .laz), not a photo")
    targs = _template_args(args)
    if args.px_per_cm is None:
        raise WiltfitError("--px-per-cm is required for a photo (its scale, px/cm)" + _not_an_image_hint(args.photo))
    px = check_positive(args.px_per_cm, "--px-per-cm")
    base = _pixel(args.base, "--base")
    args.view = args.view or "side"
    paths = [Path(p) for p in args.photo]
    names = _batch_names(paths) if len(paths) > 1 else None
    check_out(args.out, OUTPUTS if names is None else {*names, "traits.csv"})

    from ..images import load_image

    try:
        photos = [load_image(p) for p in paths]
    except WiltfitError as e:
        raise WiltfitError(f"{e}{_not_an_image_hint(args.photo)}") from None
    for pth, im in zip(paths, photos):
        H, W = im.shape[:2]
        if base is not None and not (0 <= base[0] < W and 0 <= base[1] < H):
            raise WiltfitError(f"--base {args.base} lies outside {pth} ({W}x{H} px)")
    photo = photos[0]
    scan = _load_scan(args, targs)

    # ---- JAX from here on
    _start_jax(args)

    from ..fit import fit_photo

    template, template_desc = _build_template(args, targs, scan)
    _prefetch(template, args.view, args.solver)

    if names is not None:
        return _run_batch(args, paths, names, photos, template, template_desc, px, base)

    t0 = time.perf_counter()
    res = fit_photo(photo, template=template, px_per_cm=px, base=base, view=args.view, solver=args.solver)
    seconds = time.perf_counter() - t0
    if res.traits is None:
        raise WiltfitError("the fit produced no finite leaf shape; nothing written")

    summary = fit_summary(res, paths[0], args.view, px, base, template_desc, seconds)
    out = Path(args.out)
    write_outputs(out, res, photo, summary)
    traits = res.traits
    if not res.converged:
        # outputs are written (fit.json says converged: false and why); exit status 3
        log.warning("%s: the fit did not converge: %s", out, res.message or res.result)
        return 3
    log.info(
        "%s: outline within %.1f px (IoU %.3f), tip drop %.2f cm, droop %.1f deg, projected area %.1f cm2 (%.0f s)",
        out, res.boundary_px, res.iou, traits.tip_drop_cm, traits.droop_angle_deg, traits.projected_area_cm2, seconds,
    )
    return 0


def _run_points(args: argparse.Namespace) -> int:
    """``wiltfit fit CLOUD``: fit the point cloud and write fit.json, points.png and leaf.glb."""
    import time
    from pathlib import Path

    from .._errors import WiltfitError
    from .._points_input import check_base_xyz, check_size, load_leaf_cloud, parse_xyz

    given = [flag for attr, flag in _PHOTO_ONLY if getattr(args, attr, None) is not None]
    if given:
        what = {"--px-per-cm": "a cloud is in cm (--points-unit)", "--base": "use --base-xyz X,Y,Z",
                "--view": "a cloud has no view"}[given[0]]
        raise WiltfitError(f"{given[0]} goes with a photo, not a point cloud: {what}")
    targs = _template_args(args)
    unit = args.points_unit or "cm"
    base_xyz = parse_xyz(args.base_xyz, "--base-xyz")
    seed_xyz = parse_xyz(args.seed_xyz, "--seed-xyz")
    path = Path(args.photo[0])
    check_out(args.out, POINTS_OUTPUTS)

    cloud, n_read = load_leaf_cloud(path, unit=unit, seed_xyz=seed_xyz, label=args.label)
    scan = _load_scan(args, targs)

    # ---- JAX from here on
    _start_jax(args)

    from ..fit import fit_points

    template, template_desc = _build_template(args, targs, scan)
    check_size(cloud, float(template.length_cm), unit)
    check_base_xyz(base_xyz, cloud, float(template.length_cm))

    t0 = time.perf_counter()
    res = fit_points(cloud, template, base=base_xyz, solver=args.solver)
    seconds = time.perf_counter() - t0
    if res.traits is None:
        raise WiltfitError("the fit produced no finite leaf shape; nothing written")

    summary = points_summary(
        res, path, unit, len(cloud), template_desc, seconds,
        n_read=n_read, base_xyz=base_xyz, seed_xyz=seed_xyz, label=args.label,
    )
    out = Path(args.out)
    write_outputs(out, res, cloud, summary)
    if not res.converged:
        log.warning("%s: the fit did not converge: %s", out, res.message or res.result)
        return 3
    traits, q = res.traits, res.quality[0]
    log.info(
        "%s: points within %.1f mm of the leaf (median), coverage %.0f%%, tip drop %.2f cm, droop %.1f deg, "
        "projected area %.1f cm2 (%.0f s)",
        out, 10 * q["median_cm"], 100 * q["coverage"], traits.tip_drop_cm, traits.droop_angle_deg,
        traits.projected_area_cm2, seconds,
    )
    return 0


#: Columns of traits.csv (units in the names).
CSV_COLUMNS = (
    "photo", "converged", "iou", "boundary_px", "tip_drop_cm", "droop_angle_deg", "projected_area_cm2",
    "projected_area_ratio", "fit_seconds", "message",
)


def _batch_names(paths) -> list[str]:
    """One output folder name per photo: its stem, made unique with a counter."""
    import re

    names, seen = [], {}
    for p in paths:
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", p.stem) or "photo"
        k = seen.get(stem, 0)
        seen[stem] = k + 1
        names.append(stem if k == 0 else f"{stem}_{k + 1}")
    return names


def _run_batch(args, paths, names, photos, template, template_desc, px, base) -> int:
    """Fit several photos with one template; DIR/<photo>/ per fit and DIR/traits.csv."""
    import csv
    import io
    import time
    from pathlib import Path

    from tqdm.auto import tqdm

    from .. import _atomic
    from ..fit import fit_photo

    out = Path(args.out)
    rows = []
    with _atomic.folder(out) as tmp:
        bar = tqdm(list(zip(paths, names, photos)), desc="wiltfit fit", unit="photo",
                   disable=bool(getattr(args, "quiet", False)))
        for path, name, photo in bar:
            t0 = time.perf_counter()
            res = fit_photo(photo, template=template, px_per_cm=px, base=base, view=args.view, solver=args.solver)
            seconds = time.perf_counter() - t0
            ok = bool(res.converged and res.traits is not None)
            row = {"photo": str(path), "converged": ok, "iou": f"{res.iou:.4f}", "boundary_px": f"{res.boundary_px:.2f}",
                   "fit_seconds": f"{seconds:.2f}",
                   "message": "" if ok else (res.message or str(res.result))}
            if res.traits is not None:
                tr = res.traits
                row.update(tip_drop_cm=f"{tr.tip_drop_cm:.4f}", droop_angle_deg=f"{tr.droop_angle_deg:.3f}",
                           projected_area_cm2=f"{tr.projected_area_cm2:.4f}",
                           projected_area_ratio=f"{tr.projected_area_ratio:.4f}")
                summary = fit_summary(res, path, args.view, px, base, template_desc, seconds)
                write_outputs(tmp / name, res, photo, summary)
            if not ok:
                log.warning("%s: not converged (%s)", path, row["message"])
            rows.append(row)
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, restval="")
        w.writeheader()
        w.writerows(rows)
        (tmp / "traits.csv").write_text(buf.getvalue())
    n_ok = sum(r["converged"] for r in rows)
    log.info("%s: %d of %d photos fitted; traits in %s", out, n_ok, len(rows), out / "traits.csv")
    return 0 if n_ok == len(rows) else 3
