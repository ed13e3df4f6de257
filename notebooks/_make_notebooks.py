"""Writes the notebooks in this folder from the cell sources below (outputs are never committed).

Run ``python notebooks/_make_notebooks.py`` after editing a cell here; the .ipynb files are what
users open and what the test suite executes.
"""

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent
NOTEBOOKS = {}

SETUP = """\
import os
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
import wiltfit
import wiltfit.export
import wiltfit.plotting

# Files go to a scratch folder (the test suite sets WILTFIT_NOTEBOOK_OUT).
OUT = Path(os.environ.get("WILTFIT_NOTEBOOK_OUT", "notebook-out"))
OUT.mkdir(parents=True, exist_ok=True)
"""

NOTEBOOKS["01_model_tour"] = [
    new_markdown_cell(
        "# 01 · A tour of the leaf model\n\n"
        "wiltfit's forward model is the venation-skeleton wilting model of Lu, Zhao & Guo (2009): a "
        "leaf outline is triangulated, a venation skeleton is built inside it, every mesh vertex is "
        "bound to a joint, and each joint turns toward straight down by the paper's eq. (1).\n\n"
        "Conventions: centimetres, +Z up, the leaf base at the origin and the midvein along +X."
    ),
    new_code_cell(SETUP),
    new_markdown_cell("## Build a preset leaf\nThe defaults reproduce the paper's cucumber leaf (§7)."),
    new_code_cell(
        "cucumber = wiltfit.LeafModel.from_preset('cucumber', length_cm=12.0)\n"
        "watermelon = wiltfit.LeafModel.from_preset('watermelon', length_cm=15.0)\n"
        "for m in (cucumber, watermelon):\n"
        "    print(m)\n"
        "    print('  vertices', len(m.mesh.vertices), 'triangles', len(m.mesh.faces),\n"
        "          'joints', m.n_joints, 'veins', m.skeleton.vein_names)"
    ),
    new_code_cell(
        "fig = plt.figure(figsize=(10, 4))\n"
        "for k, m in enumerate((cucumber, watermelon)):\n"
        "    ax = fig.add_subplot(1, 2, k + 1, projection='3d')\n"
        "    wiltfit.plotting.plot_leaf(m, ax=ax, title=m.outline.name)\n"
        "    ax.view_init(elev=90, azim=-90)\n"
        "plt.show()"
    ),
    new_markdown_cell(
        "## Wilt it\n`t` is one number per joint: 0 leaves a joint as it is, 1 turns its bone straight "
        "down. Children follow their parent, so a moderate `t` everywhere already droops the tip a lot."
    ),
    new_code_cell(
        "fig = plt.figure(figsize=(12, 4))\n"
        "for k, level in enumerate((0.0, 0.15, 0.4)):\n"
        "    t = np.full(cucumber.n_joints, level)\n"
        "    ax = fig.add_subplot(1, 3, k + 1, projection='3d')\n"
        "    wiltfit.plotting.plot_leaf(cucumber, t=t, ax=ax, title=f't = {level}')\n"
        "    ax.view_init(elev=20, azim=-60)\n"
        "plt.show()"
    ),
    new_markdown_cell(
        "## The kinematics are a JAX function\n`wiltfit.pose(rest, parent, t)` is differentiable "
        "and keeps every bone length exactly."
    ),
    new_code_cell(
        "import jax\n"
        "t = np.full(cucumber.n_joints, 0.3)\n"
        "P, R = wiltfit.pose(cucumber.rest, cucumber.parent, t)\n"
        "P = np.asarray(P)\n"
        "rest_len = np.linalg.norm(cucumber.rest[1:] - cucumber.rest[cucumber.parent[1:]], axis=1)\n"
        "posed_len = np.linalg.norm(P[1:] - P[cucumber.parent[1:]], axis=1)\n"
        "print('largest change of a bone length (cm):', np.abs(posed_len - rest_len).max())\n"
        "tip = cucumber.tip_joint\n"
        "dz_dt = jax.grad(lambda t: wiltfit.pose(cucumber.rest, cucumber.parent, t)[0][tip, 2])(t)\n"
        "print('d(tip height)/dt per joint of the midvein:', np.round(np.asarray(dz_dt)[:8], 3))"
    ),
    new_markdown_cell("## Export\nMeshes keep their UV coordinates; GLB opens in any glTF viewer."),
    new_code_cell(
        "wilted = cucumber.deform(np.full(cucumber.n_joints, 0.3))\n"
        "for suffix in ('ply', 'obj', 'glb'):\n"
        "    path = wiltfit.export.save_mesh(wilted, OUT / f'cucumber_wilted.{suffix}')\n"
        "    print(path.name, path.stat().st_size, 'bytes')\n"
        "import trimesh\n"
        "back = trimesh.load(OUT / 'cucumber_wilted.glb', force='mesh')\n"
        "print('reloaded:', len(back.vertices), 'vertices', len(back.faces), 'faces')"
    ),
]

NOTEBOOKS["02_fit_synthetic"] = [
    new_markdown_cell(
        "# 02 · Fitting synthetic photos with known truth\n\n"
        "`wiltfit.synth` renders photo-like side views of a cucumber leaf wilted with a known per-joint "
        "`t` and pose. We fit each photo's silhouette and compare the fitted midvein and traits with the "
        "truth.\n\n"
        "**What the fit is given here, besides the silhouette:** the true template (`cases[0].model`, the "
        "very leaf model that rendered the photos, wilted by the same eq. (1) the fit uses), the true base "
        "pixel (`base=c.base_px`, which the fit treats as a hint it stays near), the true scale "
        "(`px_per_cm`), and noise-free masks (`c.mask`, the renderer's own silhouette). The "
        "per-joint `t` and the pose are not given: they start from guesses made from the silhouette. So "
        "this notebook shows what the fit does when the model is right; it does not measure its accuracy "
        "on leaves it did not draw. For that, with the template rebuilt from a scan and the base "
        "estimated, see the README (\"What to expect from a fit\") and `benchmarks/fit_independent.py`."
    ),
    new_code_cell(SETUP + "import jax\njax.config.update('jax_enable_x64', True)\nfrom wiltfit import synth\n"),
    new_code_cell(
        "cases = [synth.make_case(seed, view='side') for seed in (0, 1)]\n"
        "template = cases[0].model  # the flat leaf (same for every case)\n"
        "fits = [wiltfit.fit_photo(c.mask, template=template, px_per_cm=c.px_per_cm, base=c.base_px, view='side')\n"
        "        for c in cases]\n"
        "for c, f in zip(cases, fits):\n"
        "    print(f'seed {c.truth[\"seed\"]}: converged {f.converged}, IoU {f.iou:.3f}, '\n"
        "          f'tip drop {f.traits.tip_drop_cm:.2f} cm (true {c.truth[\"traits\"][\"tip_drop_cm\"]:.2f})')"
    ),
    new_markdown_cell("## Fitted vs true midvein\nHeight of each midvein joint along the leaf."),
    new_code_cell(
        "mid = template.skeleton.vein_joints(0)\n"
        "fig, axes = plt.subplots(1, len(cases), figsize=(12, 3.2), sharey=True)\n"
        "for ax, c, f in zip(axes, cases, fits):\n"
        "    true = np.asarray(c.truth['joints_world'])[mid]\n"
        "    ax.plot(true[:, 0], true[:, 2], 'k-o', ms=3, label='truth')\n"
        "    ax.plot(f.joints[mid, 0], f.joints[mid, 2], 'r--o', ms=3, label='fit')\n"
        "    ax.set_title(f'seed {c.truth[\"seed\"]}, IoU {f.iou:.2f}'); ax.set_xlabel('x (cm)')\n"
        "    ax.set_aspect('equal')\n"
        "axes[0].set_ylabel('z (cm)'); axes[0].legend()\n"
        "plt.show()"
    ),
    new_code_cell(
        "keys = ['tip_drop_cm', 'droop_angle_deg', 'projected_area_cm2']\n"
        "fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))\n"
        "for ax, k in zip(axes, keys):\n"
        "    tv = [c.truth['traits'][k] for c in cases]\n"
        "    fv = [getattr(f.traits, k) for f in fits]\n"
        "    ax.scatter(tv, fv)\n"
        "    lo, hi = min(tv + fv), max(tv + fv)\n"
        "    ax.plot([lo, hi], [lo, hi], 'k:')\n"
        "    ax.set_xlabel('true ' + k); ax.set_ylabel('fitted')\n"
        "plt.tight_layout(); plt.show()"
    ),
]

NOTEBOOKS["03_photo_end_to_end"] = [
    new_markdown_cell(
        "# 03 · A photo, end to end\n\n"
        "From image files to traits: load the photo and the flat scan of the same leaf, segment, "
        "build the template from the scan, fit, and look at the overlays. The shipped demo case "
        "(`data_synthetic/demo`) stands in for your own photo; the scale (px/cm) of each image is "
        "what you would measure with a ruler or an ArUco marker (`wiltfit.detect_aruco_scale`)."
    ),
    new_code_cell(SETUP + "import json\nimport jax\njax.config.update('jax_enable_x64', True)\n"
                  "from wiltfit.overlay import plot_fit_overlay\n"),
    new_code_cell(
        "case = Path(wiltfit.__file__).resolve().parents[2] / 'data_synthetic' / 'demo'\n"
        "truth = json.loads((case / 'truth.json').read_text())\n"
        "photo = wiltfit.load_image(case / 'photo.png')\n"
        "scan = wiltfit.load_image(case / 'scan.png')\n"
        "mask = wiltfit.segment_leaf(photo)\n"
        "fig, ax = plt.subplots(1, 3, figsize=(12, 3.5))\n"
        "ax[0].imshow(photo); ax[0].set_title('photo')\n"
        "ax[1].imshow(mask, cmap='gray'); ax[1].set_title('silhouette')\n"
        "ax[2].imshow(scan); ax[2].set_title('flat scan (template)')\n"
        "plt.show()"
    ),
    new_code_cell(
        "template = wiltfit.LeafModel.from_scan(scan, px_per_cm=truth['scan_px_per_cm'])\n"
        "print(template)\n"
        "fit = wiltfit.fit_photo(photo, template=template, px_per_cm=truth['px_per_cm'], view=truth['view'])\n"
        "print('converged', fit.converged, '| IoU', round(fit.iou, 3))\n"
        "for k, v in fit.traits.as_dict().items():\n"
        "    print(f'{k:22s}', v if isinstance(v, dict) else round(v, 3), '| truth', truth['traits'][k] if not isinstance(v, dict) else '')"
    ),
    new_code_cell(
        "plot_fit_overlay(photo, mask, fit.masks[0], mesh3d=fit.mesh, path=OUT / 'overlay.png')\n"
        "from IPython.display import Image\n"
        "Image(filename=str(OUT / 'overlay.png'))"
    ),
    new_markdown_cell(
        "## Real photos\nSegmentation on a real phenotyping-cabinet side view: the plant is kept, "
        "the pot, carrier and cabinet frame are left out."
    ),
    new_code_cell(
        "photos = Path(wiltfit.__file__).resolve().parents[2] / 'tests' / 'data' / 'photos'\n"
        "real = sorted(photos.glob('*side_view*'))[:1]\n"
        "for p in real:\n"
        "    img = wiltfit.load_image(p)\n"
        "    m = wiltfit.segment_leaf(img)\n"
        "    fig, ax = plt.subplots(1, 2, figsize=(10, 4))\n"
        "    ax[0].imshow(img); ax[0].set_title(p.name)\n"
        "    ax[1].imshow(m, cmap='gray'); ax[1].set_title('plant mask')\n"
        "    plt.show()"
    ),
]

NOTEBOOKS["04_time_series"] = [
    new_markdown_cell(
        "# 04 · A wilting leaf over time\n\n"
        "A time series of one leaf, photographed from the side as it wilts. Each frame is fitted "
        "starting from the previous frame's fit (warm start) with a pull toward it (temporal "
        "smoothness); the traits are then plotted against time.\n\n"
        "As in notebook 02, the fit is given the true template (`frames[0].model`, the model that "
        "rendered the frames), the true base pixel of each frame (`base=c.base_px`), the true scale and "
        "the renderer's noise-free masks; only the wilting and the pose are fitted."
    ),
    new_code_cell(SETUP + "import jax\njax.config.update('jax_enable_x64', True)\nfrom wiltfit import synth\n"),
    new_code_cell(
        "frames = synth.make_series(3, frames=3, view='side')\n"
        "template = frames[0].model\n"
        "views = [[wiltfit.View.orthographic(c.mask, px_per_cm=c.px_per_cm, view='side', base=c.base_px)]\n"
        "         for c in frames]\n"
        "fits = wiltfit.fit_series(views, template)\n"
        "print([round(f.iou, 3) for f in fits])"
    ),
    new_code_cell(
        "hours = np.arange(len(frames)) * 2.0  # one photo every two hours\n"
        "fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))\n"
        "for ax, k, unit in zip(axes, ['tip_drop_cm', 'droop_angle_deg', 'projected_area_ratio'], ['cm', 'deg', '']):\n"
        "    ax.plot(hours, [c.truth['traits'][k] for c in frames], 'k-o', label='truth')\n"
        "    ax.plot(hours, [getattr(f.traits, k) for f in fits], 'r--s', label='fit')\n"
        "    ax.set_xlabel('time (h)'); ax.set_ylabel(f'{k} {unit}')\n"
        "axes[0].legend(); plt.tight_layout(); plt.show()"
    ),
    new_code_cell(
        "import csv\n"
        "with open(OUT / 'traits.csv', 'w', newline='') as fh:\n"
        "    w = csv.writer(fh)\n"
        "    w.writerow(['time_h', 'tip_drop_cm', 'droop_angle_deg', 'projected_area_cm2', 'iou'])\n"
        "    for h, f in zip(hours, fits):\n"
        "        w.writerow([h, f.traits.tip_drop_cm, f.traits.droop_angle_deg, f.traits.projected_area_cm2, f.iou])\n"
        "print((OUT / 'traits.csv').read_text())"
    ),
]

NOTEBOOKS["05_plant_animation"] = [
    new_markdown_cell(
        "# 05 · Animating a wilting plant\n\n"
        "The paper's §7: several leaf instances on a stem, wilting from the leaf margins toward the "
        "base, lower leaves before upper ones. Constraints keep the wilt physical (a maximal droop, a "
        "minimal angle between bones) and self-intersection avoidance cuts back moves that would make "
        "a leaf pierce itself."
    ),
    new_code_cell(SETUP),
    new_code_cell(
        "from wiltfit import animate, plant, schedule\n"
        "p = plant.cucumber_plant(length_cm=12.0, target_vertices=1500)\n"
        "print(len(p.leaves), 'leaves,', p.n_vertices, 'leaf vertices,', p.n_joints, 'joints')"
    ),
    new_markdown_cell("## A schedule: t of every joint over time"),
    new_code_cell(
        "n_frames = 40\n"
        "T = schedule.plant_schedule(p.leaves, n_frames, t_final=0.3)\n"
        "fig, ax = plt.subplots(figsize=(7, 3.5))\n"
        "for k, sl in enumerate(p.joint_slices):\n"
        "    leaf = p.leaves[k]\n"
        "    tip = sl.start + int(np.argmax(np.linalg.norm(leaf.rest, axis=1)))\n"
        "    base_child = sl.start + 1\n"
        "    ax.plot(T[:, tip], label=f'leaf {k}: tip joint')\n"
        "    ax.plot(T[:, base_child], '--', label=f'leaf {k}: first joint')\n"
        "ax.set_xlabel('frame'); ax.set_ylabel('t'); ax.legend(fontsize=7, ncol=2)\n"
        "plt.show()"
    ),
    new_markdown_cell(
        "## Wilt the plant\nWith a maximal droop of 8 cm and at least 120° between adjacent bones."
    ),
    new_code_cell(
        "result = animate.wilt(p, T, max_droop_cm=8.0, min_angle_deg=120.0, avoid_collisions=False)\n"
        "print('frames', result.n_frames, 'vertices per frame', result.vertices.shape[1])\n"
        "fig = plt.figure(figsize=(12, 4))\n"
        "for k, frame in enumerate((0, n_frames // 2, n_frames - 1)):\n"
        "    ax = fig.add_subplot(1, 3, k + 1, projection='3d')\n"
        "    wiltfit.plotting.plot_leaf(result.mesh(frame), ax=ax, title=f'frame {frame}')\n"
        "    ax.view_init(elev=15, azim=-60)\n"
        "plt.show()"
    ),
    new_markdown_cell(
        "## Export the animation\nOne GLB whose wilting plays in any glTF viewer (morph targets), and a "
        "GIF preview."
    ),
    new_code_cell(
        "glb = animate.write_glb(OUT / 'plant_wilt.glb', result)\n"
        "gif = animate.write_preview(OUT / 'plant_wilt.gif', result, n_images=12, size=240)\n"
        "print(glb.name, glb.stat().st_size // 1024, 'KiB;', gif.name, gif.stat().st_size // 1024, 'KiB')\n"
        "from IPython.display import Image\n"
        "Image(filename=str(gif))"
    ),
]


def main():
    for name, cells in NOTEBOOKS.items():
        nb = new_notebook(cells=cells)
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        nbformat.write(nb, HERE / f"{name}.ipynb")
        print("wrote", name)


if __name__ == "__main__":
    main()
