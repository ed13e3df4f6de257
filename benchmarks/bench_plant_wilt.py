"""Benchmark: the paper's 300-frame cucumber-plant wilt (deformation and constraints, no rendering).

Times, in one process on this machine:

* wiltfit: ``Plant.deformer`` (hard droop and included-angle constraints, eq. (1) pose, skinning)
  ``vmap``-ed over all 300 frames and jitted — first call (with compilation) and steady state;
* the same job as a plain NumPy loop: frame by frame, joint by joint, the same bisection on t;

and prints their ratio, next to the paper's figure (about 2 minutes for 300 frames on a 2.8 GHz
Pentium D, rendering included — a different machine and a job that includes drawing, so only an
order of magnitude). Goal: >= 50x the NumPy loop and well under a second.

Run: ``.venv/bin/python benchmarks/bench_plant_wilt.py [--numpy-frames N]`` (the NumPy loop is
timed on N evenly spaced frames, default all 300, and scaled to 300).
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from wiltfit.constraints import angle_triples  # noqa: E402
from wiltfit.kinematics import depth_levels  # noqa: E402
from wiltfit.plant import cucumber_plant  # noqa: E402
from wiltfit.schedule import plant_schedule  # noqa: E402

FRAMES = 300
DROOP_CM = 5.0
MIN_ANGLE_DEG = 120.0
PAPER_S = 120.0
STEPS = 16  # bisection steps, as in wiltfit.constraints


def rodrigues(axis, angle):
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def bone_rotation(v, t, d):
    """Eq. (1)'s rotation for one bone (general case; no bone of this plant is near vertical)."""
    u = v / np.linalg.norm(v)
    c = float(np.clip(u @ d, -1, 1))
    cr = np.cross(u, d)
    s = float(np.linalg.norm(cr))
    theta = math.atan2(t * s, (1 - t) + t * c)
    return rodrigues(cr / s, theta) if s > 0 else np.eye(3)


def numpy_leaf(leaf, t, d, cos_min):
    """Constrained pose and skinning of one leaf for one frame, joint by joint."""
    rest, parent = leaf.rest, leaf.parent
    n = len(parent)
    grand = np.full(n, -1)
    tri = angle_triples(parent, leaf.vein)
    grand[tri[:, 2]] = tri[:, 0]
    desc = [[j] for j in range(n)]
    for j in range(n - 1, 0, -1):
        desc[parent[j]].extend(desc[j])
    P = np.zeros((n, 3))
    P[0] = rest[0]
    R = np.zeros((n, 3, 3))
    R[0] = np.eye(3)
    t_out = t.copy()
    for idx in depth_levels(parent)[1:]:
        for i in idx:
            p = parent[i]
            v = R[p] @ (rest[i] - rest[p])
            off = rest[desc[i]] - rest[i]

            def safe(tc):
                D = bone_rotation(v, tc, d)
                b = D @ v
                drop = (P[p] + b - P[0]) @ d + np.max(off @ ((D @ R[p]).T @ d))
                ok = drop <= DROOP_CM - 1e-9
                if grand[i] >= 0:
                    a = P[grand[i]] - P[p]
                    ok &= a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) <= cos_min - 1e-9
                return ok

            ti = t[i]
            if not safe(ti):
                lo, hi = 0.0, ti
                for _ in range(STEPS):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if safe(mid) else (lo, mid)
                ti = lo
            t_out[i] = ti
            D = bone_rotation(v, ti, d)
            P[i] = P[p] + D @ v
            R[i] = D @ R[p]
    J, W = leaf.joints, leaf.weights
    moved = P[J] + np.einsum("vkij,vkj->vki", R[J], leaf.vertices[:, None, :] - rest[J])
    return t_out, np.einsum("vk,vki->vi", W, moved)


def numpy_plant(plant, T):
    cos_min = math.cos(math.radians(MIN_ANGLE_DEG))
    out_t, out_v = [], []
    for t in T:
        ts, vs = [], []
        for leaf, sl in zip(plant.leaves, plant.joint_slices):
            tu, v = numpy_leaf(leaf, t[sl], leaf.down, cos_min)
            ts.append(tu)
            vs.append(leaf.position + v @ leaf.rotation.T)
        out_t.append(np.concatenate(ts))
        out_v.append(np.concatenate(vs))
    return np.stack(out_t), np.stack(out_v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--numpy-frames", type=int, default=FRAMES)
    args = ap.parse_args()

    plant = cucumber_plant()
    T = plant_schedule(plant.leaves, FRAMES, t_final=0.8)
    print(f"cucumber plant: {len(plant.leaves)} leaves, {plant.n_vertices} vertices, "
          f"{plant.n_faces} faces, {plant.n_joints} joints; {FRAMES} frames")

    f = jax.jit(jax.vmap(plant.deformer(max_droop_cm=DROOP_CM, min_angle_deg=MIN_ANGLE_DEG)))
    t0 = time.perf_counter()
    t_jax, V_jax = jax.block_until_ready(f(T))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(f(T))
        runs.append(time.perf_counter() - t0)
    steady = min(runs)

    k = max(1, min(args.numpy_frames, FRAMES))
    pick = np.unique(np.round(np.linspace(0, FRAMES - 1, k)).astype(int))
    t0 = time.perf_counter()
    t_np, V_np = numpy_plant(plant, T[pick])
    numpy_s = (time.perf_counter() - t0) * FRAMES / len(pick)

    dv = float(np.abs(V_np - np.asarray(V_jax)[pick]).max())
    dt = float(np.abs(t_np - np.asarray(t_jax)[pick]).max())
    print(f"agreement with the NumPy loop: max |Δvertex| = {dv:.2e} cm, max |Δt| = {dt:.2e}")
    print(f"wiltfit, jit+vmap, steady state : {steady * 1e3:9.1f} ms for {FRAMES} frames")
    print(f"wiltfit, first call (compiling) : {first * 1e3:9.1f} ms")
    print(f"plain NumPy loop               : {numpy_s * 1e3:9.1f} ms"
          + ("" if len(pick) == FRAMES else f" (timed on {len(pick)} frames, scaled)"))
    print(f"paper (2.8 GHz Pentium D, incl. rendering): {PAPER_S * 1e3:9.1f} ms")
    print(f"ratio NumPy loop / wiltfit      : {numpy_s / steady:8.1f}x   (goal >= 50x)")
    print(f"ratio paper / wiltfit           : {PAPER_S / steady:8.1f}x")
    print(f"ratio paper / wiltfit incl. compile: {PAPER_S / (first):8.1f}x")

    # Not part of the job above: what one self-intersection check of the whole plant costs.
    from wiltfit.collision import self_intersections

    V = np.asarray(V_jax)
    sample = range(0, FRAMES, 30)
    t0 = time.perf_counter()
    hits = 0
    for k in sample:
        for leaf, sl in zip(plant.leaves, plant.vertex_slices):
            hits += len(self_intersections(V[k, sl], leaf.faces))
    check = (time.perf_counter() - t0) / len(sample)
    print(f"self-intersection check (grid) : {check * 1e3:9.1f} ms per plant frame "
          f"({hits} piercing pairs over {len(sample)} sampled frames, before avoidance)")


if __name__ == "__main__":
    main()
