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
