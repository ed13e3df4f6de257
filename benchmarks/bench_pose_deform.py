"""Pose + deform of the cucumber leaf: JAX (one call, and vmap over 300 frames) beside NumPy
implementations of the same equations, in the same process. Prints times and ratios, and the edge
stretch of nearest vs smooth binding at a strong wilt.

The NumPy baselines are fair ones: the pose vectorised over the frames and over the joints of one
depth of the tree (a level at a time, root to tip, as wiltfit's own traced code does), skinning
vectorised over the frames, every index array built before the timer starts. A frame-by-frame
NumPy loop is timed too, for what it is. wiltfit's totals are given with and without compiling.

Run: .venv/bin/python benchmarks/bench_pose_deform.py
"""

from __future__ import annotations

import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from wiltfit import LeafModel  # noqa: E402
from wiltfit.deform import edge_stretch  # noqa: E402
from wiltfit.kinematics import depth_levels  # noqa: E402

FRAMES = 300
DOWN = np.array([0.0, 0.0, -1.0])


def rotations(v, t, down=DOWN):
    """Eq. (1)'s turn of bones ``v (..., 3)`` toward ``down`` at ``t (...)``, as matrices
    (Rodrigues; bones off vertical, as every bone of this leaf is)."""
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)
    c = np.clip(u @ down, -1.0, 1.0)
    k = np.cross(u, down)
    s = np.linalg.norm(k, axis=-1)
    k = k / np.where(s > 0, s, 1.0)[..., None]
    theta = np.arctan2(t * s, (1.0 - t) + t * c)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    sin, cos = np.sin(theta)[..., None, None], np.cos(theta)[..., None, None]
    return np.eye(3) + sin * K + (1.0 - cos) * (K @ K)


class NumpyLeaf:
    """Pose and skinning in NumPy, for many frames at once; everything fixed is built here."""

    def __init__(self, m):
        self.rest, self.parent = np.asarray(m.rest), np.asarray(m.parent)
        self.levels = [(idx, self.parent[idx], self.rest[idx] - self.rest[self.parent[idx]])
                       for idx in depth_levels(self.parent)[1:]]
        self.J, self.W = np.asarray(m.binding.joints), np.asarray(m.binding.weights)
        self.offset = np.asarray(m.vertices)[:, None, :] - self.rest[self.J]  # (V, k, 3)

    def pose(self, T):
        """Positions (F, n, 3) and rotations (F, n, 3, 3) for per-joint t (F, n)."""
        F, n = T.shape
        P = np.zeros((F, n, 3))
        P[:, 0] = self.rest[0]
        R = np.broadcast_to(np.eye(3), (F, n, 3, 3)).copy()
        for idx, par, bone in self.levels:  # all joints of one depth, all frames
            Rp = R[:, par]
            v = np.einsum("fkij,kj->fki", Rp, bone)
            D = rotations(v, T[:, idx])
            P[:, idx] = P[:, par] + np.einsum("fkij,fkj->fki", D, v)
            R[:, idx] = D @ Rp
        return P, R

    def deform(self, T):
        P, R = self.pose(np.atleast_2d(T))
        moved = P[:, self.J] + np.einsum("fvkij,vkj->fvki", R[:, self.J], self.offset)
        return np.einsum("vk,fvki->fvi", self.W, moved)


def loop_deform(rest, parent, t, verts, joints, weights):
    """One frame, joint by joint: the naive NumPy version, for reference."""
    n = len(rest)
    P = np.zeros_like(rest)
    P[0] = rest[0]
    R = np.repeat(np.eye(3)[None], n, axis=0)
    for i in range(1, n):
        p = parent[i]
        v = R[p] @ (rest[i] - rest[p])
        D = rotations(v, np.asarray(t[i]))
        P[i] = P[p] + D @ v
        R[i] = D @ R[p]
    moved = P[joints] + np.einsum("vkij,vkj->vki", R[joints], verts[:, None, :] - rest[joints])
    return np.einsum("vk,vki->vi", weights, moved)


def best_of(f, repeat=5):
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        out.append(time.perf_counter() - t0)
    return min(out)


def main():
    m = LeafModel.from_preset("cucumber", length_cm=12.0)
    print(m)
    rng = np.random.default_rng(0)
    T = rng.uniform(0.0, 0.5, (FRAMES, m.n_joints))
    npl = NumpyLeaf(m)  # setup, outside every timer
    args = (m.rest, m.parent, m.vertices, m.binding.joints, m.binding.weights)

    one = lambda: m.deform_vertices(T[0]).block_until_ready()  # noqa: E731
    t0 = time.perf_counter()
    one()
    first_one = time.perf_counter() - t0
    vm = jax.jit(jax.vmap(m.deform_vertices))
    Tj = jnp.asarray(T)
    t0 = time.perf_counter()
    vm(Tj).block_until_ready()
    first_vm = time.perf_counter() - t0

    ref = npl.deform(T)
    err = float(np.abs(ref - np.asarray(vm(Tj))).max())
    err_loop = float(np.abs(loop_deform(*args[:2], T[0], *args[2:]) - ref[0]).max())

    t_jax1 = best_of(one, 20)
    t_np1 = best_of(lambda: npl.deform(T[:1]), 10)
    t_jaxv = best_of(lambda: vm(Tj).block_until_ready(), 5)
    t_jaxloop = best_of(lambda: [m.deform_vertices(t).block_until_ready() for t in T], 2)
    t_npv = best_of(lambda: npl.deform(T), 5)
    t_nploop = best_of(lambda: [loop_deform(*args[:2], t, *args[2:]) for t in T], 1)

    print(f"max |JAX - NumPy| = {err:.2e} cm (vectorised), {err_loop:.2e} cm (loop)")
    print(f"one frame : JAX jit {t_jax1 * 1e3:8.3f} ms (first call, compiling: {first_one:.2f} s) | "
          f"NumPy {t_np1 * 1e3:8.3f} ms | NumPy/JAX = {t_np1 / t_jax1:6.1f}x")
    print(f"{FRAMES} frames:")
    print(f"  JAX vmap                      {t_jaxv * 1e3:9.2f} ms  (first call, compiling: {first_vm:.2f} s)")
    print(f"  NumPy, vectorised over frames {t_npv * 1e3:9.2f} ms  -> NumPy/JAX = {t_npv / t_jaxv:5.1f}x, "
          f"with compile {t_npv / first_vm:5.2f}x")
    print(f"  JAX, one call per frame       {t_jaxloop * 1e3:9.2f} ms")
    print(f"  NumPy, frame by frame loop    {t_nploop * 1e3:9.2f} ms  (not a fair baseline: "
          f"{t_nploop / t_jaxv:.0f}x)")

    print("edge stretch |len'/len - 1| (max, mean) at uniform t:")
    for name in ("cucumber", "watermelon"):
        for tv in (0.1, 0.2):
            row = []
            for mode in ("nearest", "smooth"):
                mm = LeafModel.from_preset(name, binding=mode)
                v = np.asarray(mm.deform_vertices(np.full(mm.n_joints, tv)))
                mx, mean = edge_stretch(mm.vertices, v, mm.faces)
                row.append(f"{mode}: max {mx:.3f} mean {mean:.4f}")
            print(f"  {name:10s} t={tv}: " + " | ".join(row))


if __name__ == "__main__":
    main()
