"""Benchmark: the paper's 300-frame cucumber-plant wilt (deformation and constraints, no rendering).

Times, in one process on this machine:

* wiltfit: all leaves of all 300 frames posed with the hard droop and included-angle constraints
  (eq. (1) pose, skinning) through the plant's one compiled leaf program — the first call (with
  compilation) and steady state;
* the same job in NumPy, vectorised the way wiltfit's traced code is: all frames at once, a depth
  level of each leaf's tree at a time (its joints together), the same 16-step bisection on t for
  the joints that need it; every index array built before the timer starts;

and prints their ratios, with and without wiltfit's compile time, next to the paper's figure
(about 2 minutes for 300 frames on a 2.8 GHz Pentium D, rendering and self-intersection included
— a different machine and a larger job; see bench_plant_avoid.py for the whole of it).

Internal API used, and why: ``wiltfit.animate._Poses``, the posing-and-skinning stage of
:func:`wiltfit.animate.wilt` alone (``wilt`` itself would add self-intersection avoidance, which
the NumPy side does not do).

Run: ``.venv/bin/python benchmarks/bench_plant_wilt.py``
"""

from __future__ import annotations

import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from wiltfit.animate import _Poses  # noqa: E402
from wiltfit.constraints import angle_triples  # noqa: E402
from wiltfit.kinematics import depth_levels  # noqa: E402
from wiltfit.plant import cucumber_plant  # noqa: E402
from wiltfit.schedule import plant_schedule  # noqa: E402

from bench_pose_deform import rotations  # noqa: E402  (eq. (1) in NumPy, shared)

FRAMES = 300
DROOP_CM = 5.0
MIN_ANGLE_DEG = 120.0
PAPER_S = 120.0
STEPS = 16  # bisection steps, as in wiltfit.constraints
MARGIN = 1e-9


class NumpyLeaf:
    """One leaf's constrained pose and skinning in NumPy, for all frames at once."""

    def __init__(self, leaf):
        rest, parent = leaf.rest, leaf.parent
        n = len(parent)
        grand = np.full(n, -1)
        tri = angle_triples(parent, leaf.vein)
        grand[tri[:, 2]] = tri[:, 0]
        desc = [[j] for j in range(n)]
        for j in range(n - 1, 0, -1):
            desc[parent[j]].extend(desc[j])
        self.levels = []
        for idx in depth_levels(parent)[1:]:
            S = max(len(desc[i]) for i in idx)
            off = np.zeros((len(idx), S, 3))
            mask = np.zeros((len(idx), S), dtype=bool)
            for r, i in enumerate(idx):
                off[r, : len(desc[i])] = rest[desc[i]] - rest[i]
                mask[r, : len(desc[i])] = True
            self.levels.append((idx, parent[idx], grand[idx], rest[idx] - rest[parent[idx]], off, mask))
        self.rest, self.d = rest, leaf.down / np.linalg.norm(leaf.down)
        self.J, self.W = leaf.joints, leaf.weights
        self.offset = leaf.vertices[:, None, :] - rest[self.J]
        self.R_leaf, self.p_leaf = leaf.rotation, leaf.position
        self.cos_min = np.cos(np.radians(MIN_ANGLE_DEG))

    def __call__(self, T):
        F, n = T.shape
        d = self.d
        P = np.zeros((F, n, 3))
        P[:, 0] = self.rest[0]
        R = np.broadcast_to(np.eye(3), (F, n, 3, 3)).copy()
        t_out = T.copy()
        base = self.rest[0] @ d
        for idx, par, grand, bone, off, mask in self.levels:
            Rp, Pp = R[:, par], P[:, par]
            v = np.einsum("fkij,kj->fki", Rp, bone)
            has = grand >= 0
            a = P[:, np.maximum(grand, 0)] - Pp
            a_n = np.linalg.norm(a, axis=-1)

            def safe(tc):
                D = rotations(v, tc, d)
                b = np.einsum("fkij,fkj->fki", D, v)
                w = np.einsum("fkji,j->fki", D @ Rp, d)  # R_i^T down
                reach = np.where(mask, np.einsum("ksj,fkj->fks", off, w), -np.inf).max(axis=-1)
                ok = (Pp + b) @ d - base + reach <= DROOP_CM - MARGIN
                cos = np.sum(a * b, axis=-1) / np.maximum(a_n * np.linalg.norm(b, axis=-1), 1e-300)
                return ok & (~has | (cos <= self.cos_min - MARGIN))

            t_req = T[:, idx]
            need = ~safe(t_req)
            t_i = t_req
            if need.any():
                lo, hi = np.zeros_like(t_req), t_req.copy()
                for _ in range(STEPS):
                    mid = 0.5 * (lo + hi)
                    s = safe(mid)
                    lo, hi = np.where(s, mid, lo), np.where(s, hi, mid)
                t_i = np.where(need, lo, t_req)
            D = rotations(v, t_i, d)
            P[:, idx] = Pp + np.einsum("fkij,fkj->fki", D, v)
            R[:, idx] = D @ Rp
            t_out[:, idx] = t_i
        moved = P[:, self.J] + np.einsum("fvkij,vkj->fvki", R[:, self.J], self.offset)
        V = np.einsum("vk,fvki->fvi", self.W, moved)
        return t_out, self.p_leaf + V @ self.R_leaf.T


def numpy_plant(leaves, plant, T):
    out_t, out_v = [], []
    for f, sl in zip(leaves, plant.joint_slices):
        t, v = f(T[:, sl])
        out_t.append(t)
        out_v.append(v)
    return np.concatenate(out_t, axis=1), np.concatenate(out_v, axis=1)


def main() -> None:
    plant = cucumber_plant()
    T = plant_schedule(plant.leaves, FRAMES, t_final=0.8)
    print(f"cucumber plant: {len(plant.leaves)} leaves, {plant.n_vertices} vertices, "
          f"{plant.n_faces} faces, {plant.n_joints} joints; {FRAMES} frames")

    poses = _Poses(plant, plant.leaf_poses(max_droop_cm=DROOP_CM, min_angle_deg=MIN_ANGLE_DEG))
    t0 = time.perf_counter()
    t_jax, V_jax = poses.frames(T)
    first = time.perf_counter() - t0
    steady = min(_timed(lambda: poses.frames(T)) for _ in range(5))

    leaves = [NumpyLeaf(x) for x in plant.leaves]  # setup, outside the timer
    t_np, V_np = numpy_plant(leaves, plant, T)
    numpy_s = min(_timed(lambda: numpy_plant(leaves, plant, T)) for _ in range(3))

    dv = float(np.abs(V_np - V_jax).max())
    dt = float(np.abs(t_np - t_jax).max())
    print(f"agreement with NumPy: max |Δvertex| = {dv:.2e} cm, max |Δt| = {dt:.2e}")
    print(f"wiltfit, steady state           : {steady * 1e3:9.1f} ms for {FRAMES} frames")
    print(f"wiltfit, first call (compiling) : {first * 1e3:9.1f} ms")
    print(f"NumPy, vectorised over frames   : {numpy_s * 1e3:9.1f} ms")
    print(f"paper (2.8 GHz Pentium D, incl. rendering and more): {PAPER_S * 1e3:9.1f} ms")
    print(f"ratio NumPy / wiltfit           : {numpy_s / steady:8.1f}x without compile, "
          f"{numpy_s / first:6.2f}x with")
    print(f"ratio paper / wiltfit           : {PAPER_S / steady:8.1f}x without compile, "
          f"{PAPER_S / first:6.1f}x with")


def _timed(f) -> float:
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
