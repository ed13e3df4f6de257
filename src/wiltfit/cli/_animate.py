"""``wiltfit animate``: a wilting leaf or cucumber plant as frames, one animated GLB and a GIF.

The deformation compiles once per machine: it is kept in the JAX compilation cache that
``wiltfit fit`` uses too (``$WILTFIT_CACHE_DIR``, else ``~/.cache/wiltfit/jax``).
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger("wiltfit")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "animate",
        help="animate a wilting leaf or plant (GLB morph animation, frame meshes, GIF preview)",
        description=(
            "Wilt a preset leaf, or a three-leaf cucumber plant (--plant), tips before the base and "
            "lower leaves before upper ones, with the maximal-droop and minimal-angle constraints "
            "and self-intersection avoidance. Writes DIR/wilt.glb (morph-target animation), "
            "DIR/frames/frame_NNNN.ply, DIR/preview.gif and DIR/animation.json. Units: cm, +Z up."
        ),
    )
    p.add_argument("--preset", default="cucumber", help="leaf preset: cucumber or watermelon")
    p.add_argument("--plant", action="store_true", help="a three-leaf cucumber plant (paper Fig. 7)")
    p.add_argument("--frames", type=int, default=60, help="number of frames (default 60)")
    p.add_argument("--length-cm", type=float, default=12.0, help="leaf length, cm (default 12)")
    p.add_argument("--speed", type=float, default=1.0, help="wilting speed (1: done at the last frame)")
    p.add_argument("--t-final", type=float, default=0.6, help="final t of every joint, 0..1")
    p.add_argument("--max-droop-cm", type=float, default=None,
                   help="maximal droop below the leaf base, cm (default: 60%% of the leaf length)")
    p.add_argument("--min-angle-deg", type=float, default=120.0,
                   help="minimal included angle between adjacent bones of a vein (default 120)")
    p.add_argument("--binding", default="nearest",
                   help="vertex binding: nearest (the paper's banding) or smooth")
    p.add_argument("--no-collisions", action="store_true", help="skip self-intersection avoidance")
    p.add_argument("--fps", type=float, default=30.0, help="playback frames per second (default 30)")
    p.add_argument("--out", default="wiltfit-animate", help="output folder (default wiltfit-animate)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import numpy as np
    from tqdm.auto import tqdm

    from .. import _atomic
    from .._errors import WiltfitError

    if args.frames < 2:
        raise WiltfitError(f"--frames must be >= 2; got {args.frames}")
    if not (args.length_cm > 0 and np.isfinite(args.length_cm)):
        raise WiltfitError(f"--length-cm must be > 0; got {args.length_cm}")
    if not (args.fps > 0 and np.isfinite(args.fps)):
        raise WiltfitError(f"--fps must be > 0; got {args.fps}")
    if args.plant and args.preset != "cucumber":
        raise WiltfitError("--plant builds a cucumber plant; leave --preset at cucumber")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise WiltfitError(f"--out {out} exists and is not a folder")

    import jax

    from ._fit import enable_cache

    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # no backend chatter
    jax.config.update("jax_enable_x64", True)
    enable_cache()  # the plant's deformation compiles once per machine, not once per run
    from ..animate import wilt, write_frames, write_glb, write_preview
    from ..model import LeafModel
    from ..plant import LeafInstance, Plant, cucumber_plant
    from ..schedule import plant_schedule

    droop = 0.6 * args.length_cm if args.max_droop_cm is None else args.max_droop_cm
    show = not getattr(args, "quiet", False)
    if args.plant:
        plant = cucumber_plant(length_cm=args.length_cm, binding=args.binding)
    else:
        model = LeafModel.from_preset(args.preset, length_cm=args.length_cm, binding=args.binding)
        plant = Plant((LeafInstance.from_model(model, name=args.preset),))
    T = plant_schedule(plant.leaves, args.frames, speed=args.speed, t_final=args.t_final)
    log.info("wilting %d leaf(s), %d vertices, %d frames", len(plant.leaves), plant.n_vertices,
             args.frames)
    result = wilt(plant, T, max_droop_cm=droop, min_angle_deg=args.min_angle_deg,
                  avoid_collisions=not args.no_collisions, progress=show)

    out.parent.mkdir(parents=True, exist_ok=True)
    with _atomic.folder(out) as tmp:
        with tqdm(total=4, desc="writing", disable=not show) as bar:
            write_frames(tmp / "frames", result)
            bar.update()
            write_glb(tmp / "wilt.glb", result, fps=args.fps)
            bar.update()
            write_preview(tmp / "preview.gif", result)
            bar.update()
            summary = {
                "leaves": [leaf.name for leaf in plant.leaves],
                "frames": result.n_frames, "fps": args.fps,
                "vertices": plant.n_vertices, "faces": plant.n_faces,
                "max_droop_cm": droop, "min_angle_deg": args.min_angle_deg,
                "frames_cut_for_self_intersection": int(result.cuts.any(axis=1).sum()),
                "t": np.round(result.t, 6).tolist(),
            }
            (tmp / "animation.json").write_text(json.dumps(summary))
            bar.update()
    log.info("wrote %s (wilt.glb, preview.gif, frames/, animation.json)", out)
    return 0
