"""Pose + deform of the cucumber leaf: JAX (one call, and vmap over 300 frames) beside a plain
NumPy loop implementation of the same equations, in the same process. Prints times and ratios,
and the edge stretch of nearest vs smooth binding at a strong wilt.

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

FRAMES = 300


def numpy_pose(rest, parent, t, down=np.array([0.0, 0.0, -1.0])):
    """Eq. (1) joint by joint, root to tip, in plain NumPy (off-vertical bones)."""
    n = len(rest)
    P = np.zeros_like(rest)
    P[0] = rest[0]
    R = np.repeat(np.eye(3)[None], n, axis=0)
    for i in range(1, n):
        p = parent[i]
        v = R[p] @ (rest[i] - rest[p])
        u = v / np.linalg.norm(v)
        c = np.clip(u @ down, -1.0, 1.0)
        k = np.cross(u, down)
        s = np.linalg.norm(k)
        theta = np.arctan2(t[i] * s, (1.0 - t[i]) + t[i] * c)
        if s > 0:
            k = k / s
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        D = np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)
        P[i] = P[p] + D @ v
        R[i] = D @ R[p]
    return P, R


def numpy_deform(rest, parent, t, verts, joints, weights):
    P, R = numpy_pose(rest, parent, t)
    off = verts[:, None, :] - rest[joints]
    moved = P[joints] + np.einsum("vkij,vkj->vki", R[joints], off)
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
    args = (m.rest, m.parent, m.vertices, m.binding.joints, m.binding.weights)

    one = lambda: m.deform_vertices(T[0]).block_until_ready()  # noqa: E731
    t0 = time.perf_counter()
    one()
    compile_one = time.perf_counter() - t0
    vm = jax.jit(jax.vmap(m.deform_vertices))
    Tj = jnp.asarray(T)
    t0 = time.perf_counter()
    vm(Tj).block_until_ready()
    compile_vm = time.perf_counter() - t0

    ref = numpy_deform(m.rest, m.parent, T[0], m.vertices, m.binding.joints, m.binding.weights)
    err = float(np.abs(ref - np.asarray(m.deform_vertices(T[0]))).max())

    t_jax1 = best_of(one, 20)
    t_np1 = best_of(lambda: numpy_deform(m.rest, m.parent, T[0], *args[2:]), 5)
    t_jaxv = best_of(lambda: vm(Tj).block_until_ready(), 5)
    t_jaxloop = best_of(lambda: [m.deform_vertices(t).block_until_ready() for t in T], 2)
    t_npv = best_of(lambda: [numpy_deform(m.rest, m.parent, t, *args[2:]) for t in T], 2)

    print(f"max |JAX - NumPy| = {err:.2e} cm")
    print(f"compile: one call {compile_one:.2f} s, vmap {compile_vm:.2f} s")
    print(f"one frame : JAX jit {t_jax1 * 1e3:8.3f} ms | NumPy loop {t_np1 * 1e3:8.3f} ms | NumPy/JAX = {t_np1 / t_jax1:6.1f}x")
    print(f"{FRAMES} frames: JAX vmap {t_jaxv * 1e3:8.3f} ms | JAX per-frame calls {t_jaxloop * 1e3:8.1f} ms | "
          f"NumPy loop {t_npv * 1e3:8.1f} ms")
    print(f"  ratios: NumPy/vmap = {t_npv / t_jaxv:6.1f}x, per-frame calls/vmap = {t_jaxloop / t_jaxv:6.1f}x, "
          f"vmap per frame = {t_jaxv / FRAMES * 1e6:.1f} us")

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
