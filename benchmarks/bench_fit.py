"""Benchmark of the fit on one synthetic leaf (side view), everything measured in one run.

1. ``fit_photo`` after compilation (the second call on the same template).
2. ``wiltfit fit`` from a cold process: first run, then a second run that finds JAX's
   persistent compilation cache filled (a fresh cache folder, so the first run really is cold).
3. The same residual and the same parameterisation on a NumPy port, minimised with
   ``scipy.optimize.least_squares`` and finite-difference Jacobians (what one would otherwise
   write), from the same starts: its time, the ratio, and both accuracies (IoU, midvein bone
   error, tip drop).

Run from the repository root:
``.venv/bin/python benchmarks/bench_fit.py [--seeds 0,1,2] [--no-cli] [--scipy-nfev K] [--image-size WxH]`` (K = 0, the
default, lets SciPy run to its own convergence).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402
from scipy.ndimage import map_coordinates  # noqa: E402

from wiltfit import synth  # noqa: E402
from wiltfit.fit import (  # noqa: E402
    _N_POSE,
    _OFF,
    _REFINE_SHARPNESS,
    _STAGE1,
    _STAGE2,
    _refine_priors,
    _restart_veins,
    View,
    _compiled,
    _finish,
    _start_poses,
    fit_photo,
)
from wiltfit.residual import ViewTarget  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------ NumPy port of the residual
def _rot(axis, angle):
    K = np.zeros((len(axis), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def np_pose(rest, parent, levels, t, down):
    n = rest.shape[0]
    P = np.zeros_like(rest)
    P[0] = rest[0]
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    for idx in levels[1:]:
        par = parent[idx]
        v = np.einsum("kij,kj->ki", R[par], rest[idx] - rest[par])
        u = v / np.linalg.norm(v, axis=1, keepdims=True)
        cos_a = np.clip(u @ down, -1, 1)
        cr = np.cross(u, down)
        sin_a = np.linalg.norm(cr, axis=1)
        th = np.arctan2(t[idx] * sin_a, (1 - t[idx]) + t[idx] * cos_a)
        axis = np.where(sin_a[:, None] > 1e-12, cr / np.maximum(sin_a, 1e-12)[:, None], [0.0, 1.0, 0.0])
        D = _rot(axis, th)
        P[idx] = P[par] + np.einsum("kij,kj->ki", D, v)
        R[idx] = D @ R[par]
    return P, R


def leaf_rot(az, inc, roll):
    cz, sz, cy, sy, cx, sx = math.cos(az), math.sin(az), math.cos(-inc), math.sin(-inc), math.cos(roll), math.sin(roll)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return Rz @ Ry @ Rx


def _tri_dist(S, tri):
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    area = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])
    sgn = np.where(area >= 0, 1.0, -1.0)

    def edge(p, q):
        e = q - p
        ln = np.sqrt(np.sum(e * e, -1) + 1e-12)
        return -sgn * (e[..., 0] * (S[..., 1] - p[..., 1]) - e[..., 1] * (S[..., 0] - p[..., 0])) / ln

    return np.maximum(np.maximum(edge(a, b), edge(b, c)), edge(c, a))


def _softplus(x):
    return np.logaddexp(0.0, x)


class NumpyResidual:
    """The residual of :mod:`wiltfit.fit` for one side view, in NumPy."""

    def __init__(self, model, comp, target: ViewTarget, weights, robust_px, sharpness=1.0):
        from wiltfit.kinematics import depth_levels

        lay = comp.layout
        self.lay = lay
        self.rest = np.asarray(model.rest, float)
        self.parent = np.asarray(model.parent)
        self.levels = depth_levels(self.parent)
        b = model.binding
        self.vj, self.vw = np.asarray(b.joints), np.asarray(b.weights, float)
        self.X = np.asarray(model.vertices, float)
        self.faces = np.asarray(model.mesh.faces)
        self.tg = {k: np.asarray(getattr(target, k)) for k in ("sdf", "origin", "cell", "samples", "weights")}
        self.cam_s = float(target.camera.px_per_cm)
        self.anchor = np.asarray(target.camera.anchor, float)
        self.w = {k: float(v) for k, v in weights.items()}
        self.robust = robust_px
        self.sharp = float(sharpness)
        self.B = lay.B
        self.D2 = lay.D2

    def __call__(self, y):
        lay = self.lay
        p = y[:_N_POSE]
        off = y[_N_POSE : _N_POSE + 2].reshape(1, 2) * _OFF
        c0 = _N_POSE + 2
        coef, delta = y[c0 : c0 + lay.n_coef], y[c0 + lay.n_coef :]
        z = self.B @ coef + delta
        t = 1 / (1 + np.exp(-z))
        R = leaf_rot(p[0], p[1], p[2])
        down = -R[2, :]
        P, Rj = np_pose(self.rest, self.parent, self.levels, t, down)
        # linear blend skinning
        moved = P[self.vj] + np.einsum("vkij,vkj->vki", Rj[self.vj], self.X[:, None, :] - self.rest[self.vj])
        verts = np.sum(self.vw[..., None] * moved, axis=1)
        world = math.exp(p[3]) * verts @ R.T
        px = np.stack([self.anchor[0] + self.cam_s * world[:, 0], self.anchor[1] - self.cam_s * world[:, 2]], 1) + off[0]
        pts = np.concatenate([px[lay.points], px[lay.faces].mean(1)])
        tg = self.tg
        G = tg["sdf"].shape[0]
        g = (pts - tg["origin"]) / tg["cell"]
        gc = np.clip(g, 0, G - 1)
        sd = map_coordinates(tg["sdf"], [gc[:, 1], gc[:, 0]], order=1, mode="nearest")
        sd = sd + tg["cell"] * (np.linalg.norm(g - gc, axis=1))
        k = self.sharp
        r_in = _softplus(k * sd) / k / math.sqrt(pts.shape[0])
        S = tg["samples"]
        tri = px[self.faces]
        d = _tri_dist(S[:, None, :], tri[None]).min(axis=1)
        d = _softplus(k * d) / k + 1e-3
        c = self.robust
        r_cov = np.sqrt(0.5 * tg["weights"]) * c * np.sqrt(np.log1p((d / c) ** 2))
        n = lay.n_joints
        w = self.w
        zz = z[1:]
        prior = [
            math.sqrt(w["delta"] / n) * delta[1:],
            math.sqrt(w["smooth"] / max(self.D2.shape[0], 1)) * (self.D2 @ delta),
            math.sqrt(w["z"] / n) * (zz - w["z_center"]),
            math.sqrt(w["shape"]) * coef[[1, 2]],
            np.array([w["roll"] * p[2], w["scale"] * p[3]]),
            math.sqrt(w["offset"]) * off.ravel(),  # the base pixel is given
        ]
        return np.concatenate([r_in, r_cov, *prior])


def scipy_fit(model, comp, view: View, robust, max_nfev=60):
    lay = comp.layout
    target = ViewTarget.from_mask(view.mask, view.camera)
    best = None
    nfev = 0
    # the same four stages as wiltfit.fit: starts, mirror image, everything, sharp refinement,
    # the sharp refinement again with the side veins restarted (the lower cost wins)
    f1 = NumpyResidual(model, comp, target, _STAGE1, robust)
    for az, inc in _start_poses([view], model, lay.symmetric):
        y0 = lay.start(az, inc)
        s = scipy.optimize.least_squares(f1, y0, jac="2-point", method="trf", max_nfev=max_nfev)
        nfev += s.nfev
        if best is None or s.cost < best.cost:
            best = s
    y = best.x.copy()
    ym = y.copy()
    ym[0], ym[2] = -y[0], -y[2]
    if np.sum(f1(ym) ** 2) < np.sum(f1(y) ** 2):
        y = ym
    f2 = NumpyResidual(model, comp, target, _STAGE2, robust)
    s = scipy.optimize.least_squares(f2, y, jac="2-point", method="trf", max_nfev=max_nfev)
    nfev += s.nfev
    w3 = dict(_STAGE2, **_refine_priors(_STAGE2))
    f3 = NumpyResidual(model, comp, target, w3, robust, sharpness=_REFINE_SHARPNESS)
    s = scipy.optimize.least_squares(f3, s.x, jac="2-point", method="trf", max_nfev=max_nfev)
    nfev += s.nfev
    if len(lay.veins) > 1:
        s4 = scipy.optimize.least_squares(f3, _restart_veins(lay, s.x), jac="2-point", method="trf", max_nfev=max_nfev)
        nfev += s4.nfev
        if s4.cost < s.cost:
            s = s4
    return s.x, nfev, target


# ------------------------------------------------------------------ accuracy
def accuracy(fit, case):
    m = case.model
    tj = np.asarray(case.truth["joints_world"])
    idx = m.skeleton.vein_joints(0)[1:]
    parent = np.asarray(m.parent)
    a = tj[idx] - tj[parent[idx]]
    Q = fit.joints / fit.pose["scale"]
    errs = []
    for M in (np.eye(3), np.diag([1.0, -1, 1])):  # a side view cannot tell a leaf from its mirror
        b = (Q[idx] - Q[parent[idx]]) @ M
        c = np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        errs.append(float(np.median(np.degrees(np.arccos(np.clip(c, -1, 1))))))
    drop = abs(fit.traits.tip_drop_cm - case.truth["traits"]["tip_drop_cm"]) / m.length_cm
    return dict(iou=round(fit.iou, 3), midvein_bone_err_deg=round(min(errs), 2), tip_drop_err_frac=round(drop, 4))


def bench_cli(case, workdir: Path):
    import cv2

    photo = workdir / "photo.png"
    cv2.imwrite(str(photo), case.photo[:, :, ::-1])
    env = dict(os.environ, XDG_CACHE_HOME=str(workdir / "cache"))
    times = []
    for k in range(2):
        out = workdir / f"out{k}"
        cmd = [
            str(ROOT / ".venv" / "bin" / "wiltfit"), "-q", "fit", str(photo), "--leaf", "cucumber",
            "--length-cm", str(case.model.length_cm), "--px-per-cm", str(case.px_per_cm),
            "--base", f"{case.base_px[0]},{case.base_px[1]}", "--view", "side", "--out", str(out),
        ]
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        times.append(time.perf_counter() - t0)
        if rc.returncode != 0:
            print("wiltfit fit failed:", rc.stderr.strip().splitlines()[-1:] if rc.stderr else rc.returncode)
    return times


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1,2", help="synthetic side-view cases, comma-separated")
    ap.add_argument("--no-cli", action="store_true")
    ap.add_argument("--scipy-nfev", type=int, default=0, help="SciPy's max_nfev per stage and start (0: its own default)")
    ap.add_argument("--image-size", default="400x320", help="side photo W x H, px (400x320 gives >= 20 px/cm)")
    a = ap.parse_args()
    size = tuple(int(x) for x in a.image_size.lower().split("x"))
    seeds = [int(x) for x in a.seeds.split(",")]
    from wiltfit.fit import _args

    rows = []
    for k, seed in enumerate(seeds):
        case = synth.make_case(seed, view="side", image_size=size)
        m = case.model
        kw = dict(template=m, px_per_cm=case.px_per_cm, base=tuple(case.base_px), view="side")
        if k == 0:
            print(f"side view {size[0]}x{size[1]} px at {case.px_per_cm} px/cm")
            t0 = time.perf_counter()
            fit_photo(case.mask, **kw)
            print(f"fit_photo, first call (compiles): {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        fit = fit_photo(case.mask, **kw)
        warm = time.perf_counter() - t0
        acc_jax = accuracy(fit, case)

        comp = _compiled(m, 1, "levenberg-marquardt", 60)
        view = View.orthographic(case.mask, px_per_cm=case.px_per_cm, view="side", base=tuple(case.base_px))
        robust = 0.2 * m.length_cm * case.px_per_cm
        t0 = time.perf_counter()
        y, nfev, target = scipy_fit(m, comp, view, robust, a.scipy_nfev or None)
        t_sp = time.perf_counter() - t0
        args = _args([target], dict(_STAGE2, **_refine_priors(_STAGE2)), np.zeros(comp.layout.n_params), [robust], [1.0],
                     sharpness=_REFINE_SHARPNESS, base_known=[True])
        acc_sp = accuracy(_finish(comp, m, [view], [target], y, 0, nfev, args), case)
        print(f"seed {seed}: optimistix {warm:.2f} s ({fit.steps} steps) {json.dumps(acc_jax)}")
        print(f"        scipy      {t_sp:.2f} s ({nfev} residual evaluations) {json.dumps(acc_sp)}  ratio {t_sp / warm:.1f}x")
        rows.append((warm, t_sp, acc_jax, acc_sp))
    tj, ts = sum(r[0] for r in rows), sum(r[1] for r in rows)
    med = lambda key, i: float(np.median([r[i][key] for r in rows]))  # noqa: E731
    print(f"over {len(rows)} cases: optimistix {tj / len(rows):.2f} s per leaf, scipy {ts / len(rows):.2f} s per leaf, "
          f"ratio {ts / tj:.1f}x")
    for key in ("iou", "midvein_bone_err_deg", "tip_drop_err_frac"):
        print(f"  median {key}: optimistix {med(key, 2)}, scipy {med(key, 3)}")

    if not a.no_cli:
        with tempfile.TemporaryDirectory() as d:
            t_cold, t_cached = bench_cli(case, Path(d))
        print(f"wiltfit fit (new process): first run {t_cold:.1f} s, second run with the persistent cache {t_cached:.1f} s "
              f"(ratio {t_cold / t_cached:.1f}x)")


if __name__ == "__main__":
    sys.exit(main())
