"""Animation output: morph-target GLB (glTF's frame, double-sided, valid for the Khronos
validator), frame meshes, GIF preview, and `wiltfit animate`."""

import json

import numpy as np
import pytest

from conftest import gltf_frame, gltf_problems
from wiltfit import WiltfitError
from wiltfit.animate import wilt, write_frames, write_glb, write_preview
from wiltfit.plant import Plant, strip_leaf
from wiltfit.schedule import plant_schedule

N_FRAMES = 12


@pytest.fixture(scope="module")
def result():
    leaves = (
        strip_leaf(8.0, 2.0, n_joints=6, nx=8, ny=2, position=(0, 0, 4.0)),
        strip_leaf(6.0, 2.0, n_joints=5, nx=6, ny=2, position=(0, 0, 8.0), azimuth_deg=180.0,
                   inclination_deg=20.0),
    )
    plant = Plant(leaves, stem_height_cm=10.0)
    T = plant_schedule(plant.leaves, N_FRAMES, t_final=0.7)
    return wilt(plant, T, max_droop_cm=4.0, avoid_collisions=False)


def accessor_array(gltf, index):
    import pygltflib as g

    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    blob = gltf.binary_blob()
    dtype = {g.FLOAT: np.float32, g.UNSIGNED_INT: np.uint32}[acc.componentType]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[acc.type]
    start = view.byteOffset + (acc.byteOffset or 0)
    data = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return data.reshape(acc.count, width) if width > 1 else data


@pytest.mark.parametrize("max_targets", [None, 5])
def test_glb_reloads_with_one_morph_target_per_frame_and_the_vertices(result, tmp_path, max_targets):
    import pygltflib as g

    path = write_glb(tmp_path / "wilt.glb", result, fps=24.0, max_targets=max_targets)
    gltf = g.GLTF2().load(str(path))
    n_keys = N_FRAMES if max_targets is None else max_targets
    leaves = gltf.meshes[gltf.nodes[1].mesh]
    prim = leaves.primitives[0]
    V = result.vertices.shape[1]
    assert len(prim.targets) == n_keys
    assert gltf.accessors[prim.attributes.POSITION].count == V
    assert gltf.accessors[prim.attributes.TEXCOORD_0].count == V
    assert gltf.accessors[prim.indices].count == 3 * len(result.plant.leaf_faces)
    base = accessor_array(gltf, prim.attributes.POSITION)
    np.testing.assert_allclose(base, result.vertices[0], atol=1e-4)
    # the last morph target, added to the base, is the last frame
    last = base + accessor_array(gltf, prim.targets[-1]["POSITION"])
    np.testing.assert_allclose(last, result.vertices[-1], atol=1e-4)
    # one animation on the mesh node's weights: a key per target, one weight per target per key
    (anim,) = gltf.animations
    (ch,) = anim.channels
    assert ch.target.path == "weights" and ch.target.node == 1
    s = anim.samplers[ch.sampler]
    times = accessor_array(gltf, s.input)
    assert times.shape == (n_keys,) and np.all(np.diff(times) > 0)
    np.testing.assert_allclose(times[-1], (N_FRAMES - 1) / 24.0, rtol=1e-6)
    assert gltf.accessors[s.output].count == n_keys * n_keys
    # the static stem is there as well
    assert len(gltf.meshes) == 2
    assert gltf.accessors[gltf.meshes[1].primitives[0].attributes.POSITION].count == len(result.plant.stem().vertices)


def test_glb_loads_in_trimesh_with_the_plant_geometry(result, tmp_path):
    import trimesh

    path = write_glb(tmp_path / "wilt.glb", result)
    scene = trimesh.load(str(path), force="scene")
    n_vertices = sum(len(m.vertices) for m in scene.geometry.values())
    assert n_vertices == result.plant.n_vertices


def test_frame_meshes_keep_faces_and_uvs(result, tmp_path):
    import trimesh

    paths = write_frames(tmp_path / "frames", result, every=4)
    assert [p.name for p in paths] == ["frame_0000.ply", "frame_0004.ply", "frame_0008.ply"]
    m = trimesh.load(str(paths[-1]), process=False)
    assert len(m.vertices) == result.plant.n_vertices and len(m.faces) == result.plant.n_faces
    mk = result.mesh(8)
    np.testing.assert_allclose(mk.visual.uv[: len(result.plant.leaf_uv)], result.plant.leaf_uv)


def test_frame_files_are_the_bytes_trimesh_writes_for_each_frame(result, tmp_path):
    paths = write_frames(tmp_path / "frames", result)
    for k, p in enumerate(paths):
        assert p.read_bytes() == result.mesh(k).export(file_type="ply")


def test_preview_is_an_animated_gif_that_changes(result, tmp_path):
    from PIL import Image

    path = write_preview(tmp_path / "preview.gif", result, n_images=6, size=96)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.size == (96, 96) and im.n_frames >= 2
        first = np.asarray(im.convert("RGB"))
        im.seek(im.n_frames - 1)
        last = np.asarray(im.convert("RGB"))
    assert np.abs(last.astype(int) - first).sum() > 0


def test_bad_output_arguments_raise_a_named_error(result, tmp_path):
    with pytest.raises(WiltfitError, match="fps"):
        write_glb(tmp_path / "x.glb", result, fps=0.0)
    with pytest.raises(WiltfitError, match="max_targets"):
        write_glb(tmp_path / "x.glb", result, max_targets=1)
    with pytest.raises(WiltfitError, match="t_frames must have shape"):
        wilt(result.plant, np.zeros((3, 2)))
    assert not (tmp_path / "x.glb").exists()


@pytest.fixture(scope="module")
def cli_animation(tmp_path_factory):
    """One `wiltfit animate` run: (exit status, the folder it was asked to write)."""
    from wiltfit.cli import main

    out = tmp_path_factory.mktemp("cli") / "anim"
    return main(["-q", "animate", "--frames", "5", "--out", str(out)]), out


def test_cli_animate_writes_everything_atomically(cli_animation):
    rc, out = cli_animation
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["animation.json", "frames", "preview.gif", "wilt.glb"]
    summary = json.loads((out / "animation.json").read_text())
    assert summary["frames"] == 5 and len(summary["t"]) == 5
    assert len(list((out / "frames").iterdir())) == 5
    # nothing left behind next to it
    assert sorted(p.name for p in out.parent.iterdir()) == ["anim"]


@pytest.fixture(scope="module")
def glbs(result, cli_animation, tmp_path_factory):
    """Animation GLBs: the two-leaf plant with its stem (all frames, and 5 key frames), and the
    command line's."""
    d = tmp_path_factory.mktemp("glb")
    return [write_glb(d / "all.glb", result, max_targets=None), write_glb(d / "five.glb", result, max_targets=5),
            cli_animation[1] / "wilt.glb"]


def test_glb_root_node_turns_cm_z_up_into_metres_y_up(result, glbs):
    import trimesh

    scene = trimesh.load(str(glbs[0]), force="scene")

    def world(node):
        transform, geometry = scene.graph[node]
        return trimesh.transform_points(scene.geometry[geometry].vertices, transform)

    np.testing.assert_allclose(world("leaves"), gltf_frame(result.vertices[0]), atol=1e-6)
    np.testing.assert_allclose(world("stem"), gltf_frame(result.plant.stem().vertices), atol=1e-6)
    # the plant stands up: its 10 cm stem rises 0.1 m along glTF's +Y
    stem = world("stem")
    assert stem[:, 1].min() == pytest.approx(0.0, abs=1e-6)
    assert stem[:, 1].max() == pytest.approx(0.10, abs=1e-6)


def test_glb_materials_are_double_sided(glbs):
    import pygltflib as g

    for path in glbs:
        materials = g.GLTF2().load(str(path)).materials
        assert materials and all(m.doubleSided for m in materials), path


def test_glbs_pass_the_khronos_validator(glbs, validate_gltf):
    assert gltf_problems(validate_gltf(*glbs)) == []


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--frames", "1"], "--frames"),
        (["--preset", "banana"], "preset"),
        (["--plant", "--preset", "watermelon"], "--plant"),
        (["--length-cm", "-3"], "--length-cm"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, argv, match):
    from wiltfit.cli import main

    out = tmp_path / "anim"
    rc = main(["animate", *argv, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and match in err[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []
