"""``wiltfit demo``: the whole job on the shipped synthetic case, no arguments needed.

Photo → silhouette → template from the flat scan of the same leaf → fit → deformed mesh →
traits. Writes ``DIR/overlay.png``, ``DIR/leaf.glb`` and ``DIR/fit.json`` (default DIR
``wiltfit-demo``) and prints the fitted traits beside the case's ground truth.

The case is ``data_synthetic/demo/`` of a source checkout; where wiltfit is installed without
its source tree, the same case is rendered afresh from its seed with :mod:`wiltfit.synth`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger("wiltfit")

#: Files of a demo case (as written by ``wiltfit synth --single``).
_CASE_FILES = ("photo.png", "scan.png", "truth.json")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="fit the shipped synthetic wilted-leaf photo end to end (no arguments needed)",
        description=(
            "Run the whole job on the shipped synthetic case (data_synthetic/demo): segment the "
            "photo, build the leaf template from its flat scan, fit per-joint wilting t and the "
            "leaf's pose, and write overlay.png, leaf.glb (metres, +Y up, as glTF has it) and "
            "fit.json. Prints the fitted traits (tip drop cm, droop angle deg, projected area cm²) beside the truth."
        ),
    )
    p.add_argument(
        "--out", default="wiltfit-demo", metavar="DIR",
        help="output folder (default: wiltfit-demo); replaced if it holds an earlier demo",
    )
    p.add_argument("--case", metavar="DIR", help="another case folder written by `wiltfit synth --single`")
    p.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
    p.set_defaults(func=run)


def _source_case() -> Path | None:
    """``data_synthetic/demo`` of the source tree this package runs from, if any."""
    here = Path(__file__).resolve()
    for up in here.parents:
        cand = up / "data_synthetic" / "demo"
        if all((cand / f).is_file() for f in _CASE_FILES):
            return cand
    return None


def _load_case(case: Path | None):
    """(photo, scan, truth) of the demo case."""
    import json

    from .._errors import WiltfitError
    from ..images import load_image

    if case is not None:
        missing = [f for f in _CASE_FILES if not (case / f).is_file()]
        if missing:
            raise WiltfitError(f"--case {case} lacks {', '.join(missing)}")
    else:
        case = _source_case()
    if case is not None:
        truth = json.loads((case / "truth.json").read_text())
        return load_image(case / "photo.png"), load_image(case / "scan.png"), truth, str(case)
    # Installed without the source tree: render the same case from its seed.
    from ..synth import make_case

    c = make_case(7, view="side", image_size=(480, 360))
    return c.photo, c.scan, dict(c.truth), "rendered (seed 7)"


def _table(rows: list[tuple[str, str, str]]) -> str:
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [f"  {a:<{w[0]}}  {b:>{w[1]}}  {c:>{w[2]}}" for a, b, c in rows]
    lines.insert(1, "  " + "-" * (sum(w) + 4))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import time

    from tqdm.auto import tqdm

    from .._errors import WiltfitError

    from ._fit import check_out

    out = Path(args.out)
    check_out(out)
    quiet = bool(getattr(args, "quiet", False))
    steps = ["loading the case", "template from the scan", "compiling and fitting", "writing outputs"]
    bar = tqdm(total=len(steps), desc="wiltfit demo", unit="step", disable=quiet, file=sys.stderr,
               bar_format="{desc} {bar} {n_fmt}/{total_fmt} [{elapsed}]")

    def stage(i):
        bar.set_description(f"wiltfit demo: {steps[i]}")
        bar.n = i
        bar.refresh()

    t_start = time.perf_counter()
    stage(0)
    photo, scan, truth, source = _load_case(Path(args.case) if args.case else None)
    px = float(truth["px_per_cm"])
    view = truth.get("view", "side")

    import jax

    jax.config.update("jax_enable_x64", True)
    logging.getLogger("jax").setLevel(logging.WARNING)
    from ._fit import enable_cache, write_outputs

    if not args.no_cache:
        enable_cache()
    from ..fit import fit_photo
    from ..model import LeafModel
    from ..segmentation import segment_leaf

    stage(1)
    template = LeafModel.from_scan(scan, px_per_cm=float(truth["scan_px_per_cm"]))
    stage(2)
    t0 = time.perf_counter()
    res = fit_photo(photo, template=template, px_per_cm=px, view=view)
    fit_seconds = time.perf_counter() - t0
    if res.traits is None or not res.converged:
        bar.close()
        raise WiltfitError(f"the demo fit did not converge ({res.message or res.result}); nothing written")

    stage(3)
    from .. import __version__

    summary = res.as_dict()
    summary.update(
        {
            "photo": source,
            "view": view,
            "px_per_cm": px,
            "template": {"scan": source, "px_per_cm": float(truth["scan_px_per_cm"])},
            "fit_seconds": fit_seconds,
            "truth": {"traits": truth.get("traits"), "t": truth.get("t"), "pose": truth.get("pose")},
            "wiltfit_version": __version__,
            "units": "cm, degrees; world +Z up, leaf base at the origin",
        }
    )
    target = segment_leaf(photo)
    write_outputs(out, res, photo, summary, target_mask=target)
    bar.n = len(steps)
    bar.set_description("wiltfit demo: done")
    bar.close()

    if not quiet:
        tr = truth.get("traits") or {}
        ft = res.traits

        def f(x, nd=2):
            return "-" if x is None else f"{x:.{nd}f}"

        rows = [
            ("trait", "fitted", "truth"),
            ("tip drop (cm)", f(ft.tip_drop_cm), f(tr.get("tip_drop_cm"))),
            ("droop angle (deg)", f(ft.droop_angle_deg, 1), f(tr.get("droop_angle_deg"), 1)),
            ("projected area (cm²)", f(ft.projected_area_cm2, 1), f(tr.get("projected_area_cm2"), 1)),
            ("area / flat area", f(ft.projected_area_ratio), f(tr.get("projected_area_ratio"))),
        ]
        print(f"wiltfit demo: fitted the {view}-view photo of {source}")
        print(_table(rows))
        print(
            f"  silhouette IoU {res.iou:.3f}, converged {res.converged}, {res.steps} solver steps, "
            f"fit {fit_seconds:.1f} s, total {time.perf_counter() - t_start:.1f} s"
        )
        print(f"  wrote {out / 'overlay.png'}, {out / 'leaf.glb'}, {out / 'fit.json'}")
    return 0
