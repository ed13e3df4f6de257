"""Benchmark: `wiltfit animate --plant --frames 300` with self-intersection avoidance, per stage and
end to end, against the main branch's code in the same run.

The job is the command's: the three-leaf cucumber plant (about 4000 vertices), 300 frames,
``t_final`` 0.6, maximal droop 60 % of the 12 cm leaf, minimal included angle 120°, avoidance on,
then 300 PLY frames, the morph-target GLB and the GIF preview. Stages:

* schedule — :func:`wiltfit.schedule.plant_schedule` (the same code on both sides);
* pose/deform — every leaf of every frame posed with the hard constraints and skinned: the first
  call (compiling) and again (steady state);
* avoidance — frame by frame, every leaf checked for self-intersection and its move cut back;
* export/render — the PLY frames, the GLB, the GIF.

"old" is today's main: its ``collision.py`` is read with ``git show main:src/wiltfit/collision.py``
and imported from a copy made now; its deformation (the three leaves inlined in one program,
vmapped over all 300 frames), its avoidance loop (``animate.wilt``: per leaf and frame
``self_intersections``, then ``avoid_self_intersection`` with per-leaf jitted deformers) and its
painter's-algorithm GIF render are the baseline functions below, copied from main. "new" is this
checkout. Both answers are compared (the per-joint ``t`` of every frame, and where moves were cut)
and both run in this process, so the ratios hold whatever else the machine is doing; the
absolute times do not (the machine is shared: the timings are CPU seconds of this process, and
the line ``calibration`` says how fast NumPy ran meanwhile).

End to end, the command itself is run as a subprocess (``python -m wiltfit``), for this checkout
and, with ``--old-command``, for main's ``src`` exported with ``git archive`` (two minutes or so).

Internal API used, and why: :func:`wiltfit.animate.wilt` runs every stage in one call, so to time
them apart this benchmark calls the pieces ``wilt`` calls, in the same order:
``animate._Poses`` (posing and skinning in chunks of one compiled shape),
``animate._avoid_self_intersection`` (the avoidance loop), ``animate._keyframes`` and
``animate._render`` (the GIF's frames and their renderer). The end-to-end figures come from the
command itself.

Run: ``.venv/bin/python benchmarks/bench_plant_avoid.py [--old-command] [--skip-old] [--runs N]``
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import wiltfit  # noqa: E402
from wiltfit import animate  # noqa: E402
from wiltfit.plant import cucumber_plant  # noqa: E402
from wiltfit.schedule import plant_schedule  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
FRAMES = 300
LENGTH_CM = 12.0
DROOP_CM = 0.6 * LENGTH_CM  # the command's default
MIN_ANGLE_DEG = 120.0
T_FINAL = 0.6
PAPER_S = 120.0  # the paper: 300 frames of this plant, rendering included, 2.8 GHz Pentium D


def cpu() -> float:
    return time.process_time()


def calibration() -> float:
    """Microseconds for one NumPy add of 100 000 floats (how loaded the machine is)."""
    x = np.random.default_rng(0).random(100_000)
    t0 = cpu()
    for _ in range(200):
        x + x
    return (cpu() - t0) / 200 * 1e6


def main_collision():
    """main's collision.py, imported from a copy made now (``git show``)."""
    src = subprocess.run(["git", "-C", str(REPO), "show", "main:src/wiltfit/collision.py"],
                         capture_output=True, text=True, check=True).stdout
    tmp = Path(tempfile.mkdtemp(prefix="wiltfit-main-"))
    path = tmp / "collision_main.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("wiltfit._collision_main", path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "wiltfit"  # for its `from ._errors import WiltfitError`
    spec.loader.exec_module(mod)
    return mod


# ----------------------------------------------------------------------------- main's code


def old_deformer(plant):
    """main's ``Plant.deformer``: the leaves' programs inlined in one."""
    import jax.numpy as jnp

    parts = [(x.leaf_deformer(max_droop_cm=DROOP_CM, min_angle_deg=MIN_ANGLE_DEG),
              np.asarray(x.rotation), np.asarray(x.position)) for x in plant.leaves]
    slices = plant.joint_slices

    def f(t):
        ts, vs = [], []
        for (g, R, p), sl in zip(parts, slices):
            tu, v = g(t[sl])
            ts.append(tu)
            vs.append(p + v @ R.T)
        return jnp.concatenate(ts), jnp.concatenate(vs)

    return jax.jit(jax.vmap(jax.jit(f)))


def old_avoid(coll, plant, T, t_used, V):
    """main's ``animate.wilt`` loop after the deformation (per-leaf jits compiled inside)."""
    t_used, V = t_used.copy(), V.copy()
    cuts = np.zeros((T.shape[0], len(plant.leaves)), dtype=bool)
    jsl, vsl = plant.joint_slices, plant.vertex_slices
    leaf_fns = []
    for leaf in plant.leaves:
        g = jax.jit(leaf.leaf_deformer(max_droop_cm=DROOP_CM, min_angle_deg=MIN_ANGLE_DEG))
        R, p = leaf.rotation, leaf.position
        leaf_fns.append(lambda t, g=g, R=R, p=p: (np.asarray(g(t)[0]), p + np.asarray(g(t)[1]) @ R.T))
    t_prev = [np.zeros(leaf.n_joints) for leaf in plant.leaves]
    for k in range(T.shape[0]):
        for i, leaf in enumerate(plant.leaves):
            if coll.self_intersections(V[k, vsl[i]], leaf.faces).shape[0]:
                tu, v, _ = coll.avoid_self_intersection(
                    leaf_fns[i], leaf.faces, t_prev[i], T[k, jsl[i]], parent=leaf.parent,
                    vertex_joint=leaf.vertex_joint, steps=6)
                t_used[k, jsl[i]] = tu
                V[k, vsl[i]] = v
                cuts[k, i] = True
            t_prev[i] = t_used[k, jsl[i]]
    return t_used, V, cuts


def old_render(V, F, view, box, size):
    """main's GIF frame: a flat-shaded painter's algorithm, one PIL polygon per triangle."""
    from PIL import Image, ImageDraw

    W = H = size
    img = Image.new("RGB", (W, H), (245, 245, 240))
    draw = ImageDraw.Draw(img)
    X = V @ view.T
    lo, hi = box
    s = 0.9 * size / max(float(np.max(hi - lo)), 1e-9)
    c = 0.5 * (lo + hi)
    u = (X[:, 0] - c[0]) * s + W / 2
    v = H / 2 - (X[:, 1] - c[1]) * s
    tri = X[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    shade = 0.35 + 0.65 * np.abs(n @ np.array([0.3, 0.5, 0.81]))
    order = np.argsort(tri[:, :, 2].mean(axis=1))
    uv = np.stack([u, v], axis=1)
    for fi in order:
        col = (int(70 * shade[fi]), int(150 * shade[fi]), int(50 * shade[fi]))
        draw.polygon([tuple(p) for p in uv[F[fi]]], fill=col)
    return img


def old_write_frames(directory: Path, result) -> None:
    """main's ``animate.write_frames``: every frame's mesh built and exported by trimesh."""
    directory.mkdir(parents=True, exist_ok=True)
    for k in range(result.n_frames):
        (directory / f"frame_{k:04d}.ply").write_bytes(result.mesh(k).export(file_type="ply"))


def write_preview(result, render, path):
    """``animate.write_preview``'s job (30 frames, 320 px) with a given frame renderer."""
    az, el = np.radians(-60.0), np.radians(20.0)
    toward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    right = np.cross([0.0, 0.0, 1.0], toward)
    right /= np.linalg.norm(right)
    view = np.stack([right, np.cross(toward, right), toward])
    keys = animate._keyframes(result.n_frames, 30)
    mesh0 = result.mesh(0)
    F = np.asarray(mesh0.faces)
    nleaf = result.vertices.shape[1]
    frames = [np.concatenate([result.vertices[k], np.asarray(mesh0.vertices)[nleaf:]]) for k in keys]
    allX = np.concatenate(frames) @ view.T
    box = (allX.min(axis=0)[:2], allX.max(axis=0)[:2])
    images = [render(Vk, F, view, box, 320) for Vk in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=66, loop=0)
    Path(path).write_bytes(buf.getvalue())


# ----------------------------------------------------------------------------- the two runs


def export(result, render, out: Path, frames=None) -> dict:
    times = {}
    t0 = cpu()
    (frames or animate.write_frames)(out / "frames", result)
    times["frames (300 PLY)"] = cpu() - t0
    t0 = cpu()
    animate.write_glb(out / "wilt.glb", result)
    times["GLB"] = cpu() - t0
    t0 = cpu()
    write_preview(result, render, out / "preview.gif")
    times["GIF preview"] = cpu() - t0
    return times


def run_new(plant, out: Path) -> tuple[dict, animate.Wilt]:
    s = {}
    t0 = cpu()
    T = plant_schedule(plant.leaves, FRAMES, t_final=T_FINAL)
    s["schedule"] = cpu() - t0
    deform = animate._Poses(plant, plant.leaf_poses(max_droop_cm=DROOP_CM, min_angle_deg=MIN_ANGLE_DEG))
    t0 = cpu()
    t_used, V = deform.frames(T)
    s["pose/deform, first call (compiling)"] = cpu() - t0
    t0 = cpu()
    deform.frames(T)
    s["pose/deform, steady"] = cpu() - t0
    t0 = cpu()
    t_out, V_out, cuts = animate._avoid_self_intersection(plant, T, t_used, V, deform, progress=False)
    s["avoidance"] = cpu() - t0
    result = animate.Wilt(plant=plant, t=t_out, vertices=V_out, cuts=cuts)
    for key, val in export(result, animate._render, out).items():
        s["export/render: " + key] = val
    return s, result


def run_old(coll, plant, out: Path) -> tuple[dict, animate.Wilt]:
    s = {}
    t0 = cpu()
    T = plant_schedule(plant.leaves, FRAMES, t_final=T_FINAL)
    s["schedule"] = cpu() - t0
    f = old_deformer(plant)
    t0 = cpu()
    t_used, V = (np.array(a) for a in f(T))
    s["pose/deform, first call (compiling)"] = cpu() - t0
    t0 = cpu()
    jax.block_until_ready(f(T))
    s["pose/deform, steady"] = cpu() - t0
    t0 = cpu()
    t_out, V_out, cuts = old_avoid(coll, plant, T, t_used, V)
    s["avoidance"] = cpu() - t0
    result = animate.Wilt(plant=plant, t=t_out, vertices=V_out, cuts=cuts)
    for key, val in export(result, old_render, out, frames=old_write_frames).items():
        s["export/render: " + key] = val
    return s, result


def command(src: Path, out: Path) -> tuple[float, float]:
    """Wall and CPU seconds of ``python -m wiltfit animate --plant --frames 300`` on ``src``."""
    env = dict(os.environ, PYTHONPATH=str(src), WILTFIT_CACHE_DIR=str(out / "jax-cache"))
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", "import os, sys, resource, runpy; "
                        "sys.argv = ['wiltfit', '-q', 'animate', '--plant', '--frames', "
                        f"'{FRAMES}', '--out', {str(out / 'anim')!r}]; "
                        "code = 0\n"
                        "try:\n    runpy.run_module('wiltfit', run_name='__main__')\n"
                        "except SystemExit as e:\n    code = e.code or 0\n"
                        "u = resource.getrusage(resource.RUSAGE_SELF)\n"
                        "print('CPU', u.ru_utime + u.ru_stime)\n"
                        "sys.exit(code)"],
                       env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"the command failed: {r.stderr[-2000:]}")
    cpu_s = float(r.stdout.strip().splitlines()[-1].split()[1])
    return wall, cpu_s


def _runs(xs) -> str:
    return ", ".join(f"{x:6.1f}" for x in xs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-command", action="store_true",
                    help="also run main's command end to end (about two minutes)")
    ap.add_argument("--skip-old", action="store_true", help="time only this checkout")
    ap.add_argument("--runs", type=int, default=2, help="runs of each command (default 2)")
    args = ap.parse_args()

    print(f"calibration: a 100k-float NumPy add takes {calibration():.0f} us")
    plant = cucumber_plant(length_cm=LENGTH_CM)
    print(f"cucumber plant: {len(plant.leaves)} leaves, {plant.n_vertices} vertices, "
          f"{plant.n_faces} faces; {FRAMES} frames; wiltfit {wiltfit.__version__} from "
          f"{Path(wiltfit.__file__).parent}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "new").mkdir()
        new, res_new = run_new(plant, tmp / "new")
        old = res_old = None
        if not args.skip_old:
            (tmp / "old").mkdir()
            old, res_old = run_old(main_collision(), plant, tmp / "old")
        print(f"calibration: {calibration():.0f} us")

        print(f"\n{'stage (CPU s)':42s} {'main':>9s} {'this':>9s} {'ratio':>8s}")
        for key in new:
            o = old[key] if old else float("nan")
            print(f"{key:42s} {o:9.3f} {new[key]:9.3f} {o / max(new[key], 1e-9):7.1f}x")
        for label, skip in (("total, with compile", ()), ("total, without compile", ("compiling",))):
            def total(s):
                return sum(v for k, v in s.items() if "steady" not in k and not any(x in k for x in skip))
            tn = total(new) + (new["pose/deform, steady"] if skip else 0.0)
            to = (total(old) + (old["pose/deform, steady"] if skip else 0.0)) if old else float("nan")
            print(f"{label:42s} {to:9.3f} {tn:9.3f} {to / tn:7.1f}x")
        print("(the per-leaf deformers main compiles inside its avoidance count there)")

        if res_old is not None:
            dt = np.abs(res_old.t - res_new.t)
            print(f"\nsame answer: cuts in {int(res_old.cuts.sum())} (main) and "
                  f"{int(res_new.cuts.sum())} (this) leaf frames, at the same places: "
                  f"{bool(np.array_equal(res_old.cuts, res_new.cuts))}; max |Δt| = {dt.max():.1e}, "
                  f"leaf frames whose t differ by > 1e-9: {int((dt > 1e-9).any(axis=1).sum())}")

        print("\nthe command end to end, `python -m wiltfit -q animate --plant --frames 300`:")
        runs = [("this checkout, cold (empty JAX cache)", REPO / "src", tmp / "cmd-new")]
        if args.old_command:
            main_src = tmp / "main-src"
            main_src.mkdir()
            archive = subprocess.run(["git", "-C", str(REPO), "archive", "main", "src"],
                                     capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", str(main_src)], input=archive, check=True)
            runs.append(("main", main_src / "src", tmp / "cmd-old"))
        results = {}
        for label, src, out in runs:
            walls, cpus = [], []
            for r in range(1 if label == "main" else args.runs):
                out_r = out.parent / f"{out.name}-{r}"
                out_r.mkdir()
                w, c = command(src, out_r)  # a fresh, empty JAX cache: a first run on a machine
                walls.append(w)
                cpus.append(c)
            results[label] = (min(walls), min(cpus))
            print(f"  {label:40s} wall {_runs(walls)} s, CPU {_runs(cpus)} s")
            if label == runs[0][0]:
                filled = out_r  # this checkout's cache, filled by its run
        walls, cpus = [], []
        for _ in range(args.runs):  # again with that cache: the compiled program is loaded
            w, c = command(REPO / "src", filled)
            walls.append(w)
            cpus.append(c)
        print(f"  {'this checkout, warm (JAX cache filled)':40s} wall {_runs(walls)} s, CPU {_runs(cpus)} s")
        cold = results[runs[0][0]]
        print(f"  paper (2.8 GHz Pentium D, incl. rendering): {PAPER_S:.0f} s -> "
              f"{PAPER_S / cold[0]:.1f}x the paper (cold, best wall)")
        if args.old_command:
            print(f"  main / this checkout (cold, best wall): {results['main'][0] / cold[0]:.1f}x")
        print(f"calibration: {calibration():.0f} us")


if __name__ == "__main__":
    main()
