"""Mesh export keeps vertices, faces and UVs in PLY, OBJ and GLB, writes atomically, and rejects
bad paths; GLBs are in glTF's frame (metres, +Y up), textured, double-sided and valid for the
Khronos validator; the 3D figure shows the mesh and its skeleton."""

import os

import numpy as np
import pytest
import trimesh

from conftest import REPO, gltf_frame, gltf_problems
from wiltfit import LeafModel, WiltfitError
from wiltfit.export import save_mesh

LENGTH_CM = 10.0


@pytest.fixture(scope="module")
def wilted():
    m = LeafModel.from_preset("watermelon", length_cm=LENGTH_CM)
    t = np.linspace(0.0, 0.3, m.n_joints)
    return m, m.deform(t)


@pytest.fixture(scope="module")
def scanned():
    """A template built from the shipped synthetic scan: its texture is the scan."""
    import json

    from wiltfit import load_image

    case = REPO / "data_synthetic" / "demo"
    truth = json.loads((case / "truth.json").read_text())
    return LeafModel.from_scan(load_image(case / "scan.png"), px_per_cm=float(truth["scan_px_per_cm"]))


@pytest.fixture(scope="module")
def glbs(wilted, scanned, tmp_path_factory):
    """GLBs of a flat template, a wilted leaf and a scanned template, written once."""
    m, mesh = wilted
    d = tmp_path_factory.mktemp("glb")
    return {
        "flat": save_mesh(m, d / "flat.glb"),
        "wilted": save_mesh(mesh, d / "wilted.glb"),
        "scanned": save_mesh(scanned, d / "scanned.glb"),
    }


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_round_trip_keeps_vertices_faces_and_uvs(wilted, tmp_path, suffix):
    m, mesh = wilted
    p = save_mesh(mesh, tmp_path / f"leaf{suffix}")
    assert p.exists()
    back = trimesh.load(p, process=False, force="mesh")
    # PLY and OBJ hold wiltfit's frame (cm, +Z up), a GLB glTF's (m, +Y up)
    expected = gltf_frame(mesh.vertices) if suffix == ".glb" else mesh.vertices
    np.testing.assert_allclose(back.vertices, expected, atol=1e-6)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.visual.uv, m.uv, atol=1e-6)
    # nothing temporary left behind
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


def test_a_glb_from_arrays_is_the_meshs_byte_for_byte(wilted, scanned, tmp_path):
    # a fit's leaf.glb is written from its vertices and its template's faces, UVs and texture
    # (no trimesh); it must be the file save_mesh writes from the trimesh
    from wiltfit.export import save_glb

    for k, (m, mesh) in enumerate([wilted, (scanned, scanned.deform(np.full(scanned.n_joints, 0.2)))]):
        (tmp_path / f"a{k}").mkdir()
        (tmp_path / f"b{k}").mkdir()
        a = save_mesh(mesh, tmp_path / f"a{k}" / "leaf.glb")
        b = save_glb(tmp_path / f"b{k}" / "leaf.glb", mesh.vertices, m.faces, uv=m.uv, texture=m.texture)
        assert a.read_bytes() == b.read_bytes()
    m, mesh = wilted
    with pytest.raises(WiltfitError, match="folder does not exist"):
        save_glb(tmp_path / "nowhere" / "leaf.glb", mesh.vertices, m.faces)
    bad = np.array(mesh.vertices)
    bad[0, 0] = np.nan
    with pytest.raises(WiltfitError, match="NaN"):
        save_glb(tmp_path / "leaf.glb", bad, m.faces)
    with pytest.raises(WiltfitError, match="faces"):
        save_glb(tmp_path / "leaf.glb", mesh.vertices, m.faces[:, :2])
    assert not list(tmp_path.glob("leaf*"))  # nothing half-written


def test_glb_embeds_the_texture_pixel_for_pixel(wilted, scanned, glbs):
    for model, name in [(wilted[0], "wilted"), (scanned, "scanned")]:
        back = trimesh.load(glbs[name], process=False, force="mesh")
        img = back.visual.material.baseColorTexture
        assert img is not None and img.size == model.texture.size, name
        np.testing.assert_array_equal(np.asarray(img.convert("RGB")), np.asarray(model.texture.convert("RGB")))
        np.testing.assert_allclose(back.visual.uv, model.uv, atol=1e-6)


def test_glb_is_in_metres_with_plus_y_up(wilted, glbs):
    m, mesh = wilted
    flat = trimesh.load(glbs["flat"], process=False, force="mesh").vertices
    # the flat leaf (base at the origin, tip at (L, 0, 0) cm) lies in glTF's ground plane, its
    # tip at L / 100 m along +X
    assert np.abs(flat[:, 1]).max() < 1e-9
    tip = flat[np.argmax(flat[:, 0])]
    np.testing.assert_allclose(tip, [LENGTH_CM / 100, 0.0, 0.0], atol=1e-3)
    # the model's +Z (up) is glTF's +Y, the model's +Y (the leaf's left) glTF's -Z
    back = trimesh.load(glbs["wilted"], process=False, force="mesh").vertices
    np.testing.assert_allclose(back, gltf_frame(mesh.vertices), atol=1e-6)
    v = np.asarray(mesh.vertices)
    assert v[:, 2].min() < -1.0  # the wilted leaf hangs down: so does the GLB's
    assert back[:, 1].min() == pytest.approx(v[:, 2].min() / 100, abs=1e-6)


def test_glb_materials_are_double_sided(glbs):
    import pygltflib

    for name, path in glbs.items():
        materials = pygltflib.GLTF2().load(str(path)).materials
        assert materials and all(mat.doubleSided for mat in materials), name


def test_glbs_pass_the_khronos_validator(glbs, validate_gltf):
    reports = validate_gltf(*glbs.values())
    assert gltf_problems(reports) == []


def test_objs_in_one_folder_keep_their_own_textures(wilted, tmp_path):
    from PIL import Image

    m, mesh = wilted
    other = LeafModel.from_preset("cucumber", length_cm=10.0)
    assert np.asarray(other.texture).tobytes() != np.asarray(m.texture).tobytes()
    save_mesh(mesh, tmp_path / "melon.obj")
    save_mesh(other, tmp_path / "cucumber leaf.obj")
    names = set(os.listdir(tmp_path))
    assert {"melon.mtl", "melon_texture.png", "cucumber leaf.mtl", "cucumber_leaf_texture.png"} <= names
    assert not [n for n in names if n.startswith("material")]
    assert "map_Kd melon_texture.png" in (tmp_path / "melon.mtl").read_text()
    for stem, model in [("melon", m), ("cucumber_leaf", other)]:
        img = np.asarray(Image.open(tmp_path / f"{stem}_texture.png").convert("RGB"))
        np.testing.assert_array_equal(img, np.asarray(model.texture.convert("RGB")))
    back = trimesh.load(tmp_path / "melon.obj", process=False, force="mesh")
    np.testing.assert_allclose(back.visual.uv, m.uv, atol=1e-6)
    assert back.visual.material.image.size == m.texture.size
    # the mesh that was saved is left as it was
    assert mesh.visual.material.name != "melon_texture"


def test_a_model_saves_its_rest_mesh(wilted, tmp_path):
    m, _ = wilted
    back = trimesh.load(save_mesh(m, tmp_path / "flat.ply"), process=False, force="mesh")
    np.testing.assert_allclose(back.vertices, m.vertices, atol=1e-6)


def test_failed_write_leaves_no_file(wilted, tmp_path, monkeypatch):
    import wiltfit.export as ex

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(ex.os, "replace", boom)
    with pytest.raises(RuntimeError):
        save_mesh(wilted[1], tmp_path / "leaf.glb")
    assert os.listdir(tmp_path) == []


def test_saved_files_get_the_usual_mode(wilted, tmp_path):
    """Written under a temporary name (created private) and renamed: the file still ends up
    with the mode any new file gets (0666 less the umask), not owner-only."""
    umask = os.umask(0)
    os.umask(umask)
    for suffix in (".ply", ".obj", ".glb"):
        p = save_mesh(wilted[1], tmp_path / f"leaf{suffix}")
        assert os.stat(p).st_mode & 0o777 == 0o666 & ~umask, suffix


@pytest.mark.parametrize(
    "args, match",
    [
        (lambda tmp, mesh: (mesh, tmp / "leaf.stl"), "path must end"),
        (lambda tmp, mesh: (mesh, tmp / "missing" / "leaf.ply"), "folder does not exist"),
        (lambda tmp, mesh: (np.zeros((3, 3)), tmp / "leaf.ply"), "mesh must be"),
    ],
)
def test_save_mesh_rejects_bad_input(wilted, tmp_path, args, match):
    with pytest.raises(WiltfitError, match=match):
        save_mesh(*args(tmp_path, wilted[1]))


def test_plot_leaf_draws_mesh_and_skeleton(wilted):
    import matplotlib.pyplot as plt

    from wiltfit.plotting import plot_leaf

    m, mesh = wilted
    ax = plot_leaf(m, t=np.full(m.n_joints, 0.2))
    assert ax.name == "3d"
    ax.figure.canvas.draw()
    polys = [c for c in ax.collections if c.__class__.__name__ == "Poly3DCollection"]
    lines = [c for c in ax.collections if c.__class__.__name__ == "Line3DCollection"]
    assert len(polys) == 1 and len(polys[0].get_paths()) == len(m.faces)
    assert len(lines) == 1 and len(lines[0].get_segments()) == m.n_joints - 1
    ax2 = plot_leaf(mesh, skeleton=False)
    assert not [c for c in ax2.collections if c.__class__.__name__ == "Line3DCollection"]
    with pytest.raises(WiltfitError, match="mesh_or_model"):
        plot_leaf("leaf")
    plt.close("all")
