"""``wiltfit synth``: render synthetic photos of wilted leaves with ground truth.

Each case is a folder with ``photo.png`` (RGB), ``mask.png`` (true silhouette), ``scan.png`` (the
flat top-view scan of the same leaf) and ``truth.json`` (per-joint t, pose, traits, scales and
pixels). With ``--view both`` a seed gives two folders, ``case_SSS_side`` and ``case_SSS_top``,
photos of the same wilted leaf. ``--single`` writes one case straight into ``--out``.
Every folder is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger("wiltfit")

_FILES = {"photo.png", "mask.png", "scan.png", "truth.json"}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="render synthetic photos of wilted leaves with ground truth",
        description=(
            "Render photo-like images (leaf colour and shading, noisy background, a stem, "
            "optionally an ArUco marker) of leaves deformed with known per-joint t and pose, "
            "with the ground truth in truth.json and the flat scan of the same leaf."
        ),
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--n", type=int, default=3, help="number of leaves (seeds SEED..SEED+N-1)")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--preset", default="cucumber", help="leaf preset (cucumber, watermelon)")
    p.add_argument("--length-cm", type=float, default=10.0, help="leaf length, cm")
    p.add_argument(
        "--view", choices=("side", "top", "both"), default="side",
        help="photo view: side (along +Y), top (along -Z) or both (two photos of one leaf)",
    )
    p.add_argument("--noise", type=float, default=0.0, help="segmentation noise of mask, px")
    p.add_argument("--size", default="200,160", metavar="W,H", help="photo size, px")
    p.add_argument("--px-per-cm", type=float, default=None, help="photo scale, px/cm (default: the leaf fills the photo)")
    p.add_argument("--scan-px-per-cm", type=float, default=20.0, help="scan scale, px/cm")
    p.add_argument("--marker", action="store_true", help="paste an ArUco DICT_4X4_50 marker")
    p.add_argument(
        "--single", action="store_true", help="write one case (one view) straight into DIR"
    )
    p.set_defaults(func=run)


def _size(text: str) -> tuple[int, int]:
    from .._errors import WiltfitError

    try:
        w, h = (int(x) for x in text.split(","))
    except ValueError:
        raise WiltfitError(f"--size must be W,H in pixels; got {text!r}") from None
    return w, h


def _write_case(case, final, *, noisy: bool) -> None:
    """Write one case into a temporary sibling of ``final``, then rename it into place."""
    from pathlib import Path

    import cv2
    import numpy as np

    from .. import _atomic
    from .._errors import WiltfitError
    from ..synth import save_case

    final = Path(final)
    if final.exists() and (not final.is_dir() or not {p.name for p in final.iterdir()} <= _FILES | {"noisy_mask.png"}):
        raise WiltfitError(f"--out {final} exists and holds other files; choose a new folder")
    final.parent.mkdir(parents=True, exist_ok=True)
    with _atomic.folder(final) as tmp:
        save_case(case, tmp)
        if noisy:
            cv2.imwrite(str(tmp / "noisy_mask.png"), case.noisy_mask.astype(np.uint8) * 255)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import jax

    from .._errors import WiltfitError

    # The same arithmetic as the library's tests, so regenerated data match them bit for bit.
    jax.config.update("jax_enable_x64", True)
    logging.getLogger("jax").setLevel(logging.WARNING)
    size = _size(args.size)
    if args.n < 1:
        raise WiltfitError(f"--n must be at least 1; got {args.n}")
    views = ("side", "top") if args.view == "both" else (args.view,)
    if args.single and (args.n != 1 or len(views) != 1):
        raise WiltfitError("--single writes one case of one view: use --n 1 and --view side|top")

    from ..model import LeafModel
    from ..synth import make_case

    model = LeafModel.from_preset(args.preset, length_cm=args.length_cm)
    out = Path(args.out)
    for seed in range(args.seed, args.seed + args.n):
        for view in views:
            case = make_case(
                seed, model=model, view=view, noise=args.noise, image_size=size,
                px_per_cm=args.px_per_cm, scan_px_per_cm=args.scan_px_per_cm, marker=args.marker,
            )
            case.truth["preset"] = args.preset
            if args.single:
                target = out
            else:
                target = out / (f"case_{seed:03d}" + (f"_{view}" if len(views) > 1 else ""))
            _write_case(case, target, noisy=args.noise > 0)
            log.info(
                "%s: %s view, tip drop %.2f cm, droop %.1f deg",
                target, view, case.truth["traits"]["tip_drop_cm"], case.truth["traits"]["droop_angle_deg"],
            )
    return 0
