"""`wiltfit demo`: the whole job on the shipped case, and its refusal to clobber other files."""

import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import capturing_fits, gltf_frame, gltf_problems
from wiltfit.cli import main


def test_demo_refuses_a_folder_with_other_files(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["demo", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds other files" in err[0]
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_demo_rejects_an_incomplete_case(tmp_path, capsys):
    case = tmp_path / "case"
    case.mkdir()
    (case / "photo.png").write_bytes(b"")
    assert main(["demo", "--case", str(case), "--out", str(tmp_path / "out")]) == 2
    assert "lacks scan.png, truth.json" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One `wiltfit demo` run: (exit status, what it printed, its folder, template, fit result)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("demo") / "demo"
    printed = io.StringIO()
    with capturing_fits() as seen, contextlib.redirect_stdout(printed):
        rc = main(["demo", "--out", str(out), "--no-cache"])
    ((template, result),) = seen
    return rc, printed.getvalue(), out, template, result


@pytest.mark.slow
def test_demo_writes_outputs_that_open_and_match_the_truth(demo):
    rc, printed, out, _, _ = demo
    assert rc == 0
    assert "tip drop (cm)" in printed and "IoU" in printed
    fit = json.loads((out / "fit.json").read_text())
    for key in ("tip_drop_cm", "droop_angle_deg", "projected_area_cm2"):
        assert np.isfinite(fit["traits"][key])
    assert fit["converged"] is True
    assert fit["boundary_px"] <= min(q["tolerance_px"] for q in fit["quality"])  # what converged means
    truth = fit["truth"]["traits"]
    # the demo leaf is 10 cm long: the fitted tip drop is within 1 cm of the truth
    assert abs(fit["traits"]["tip_drop_cm"] - truth["tip_drop_cm"]) < 1.0
    mesh = trimesh.load(out / "leaf.glb", force="mesh")
    assert len(mesh.vertices) > 100 and np.all(np.isfinite(mesh.vertices))
    with Image.open(out / "overlay.png") as im:
        assert im.size[0] > 600 and im.size[1] > 200


@pytest.mark.slow
def test_demo_glb_is_the_textured_fitted_leaf_in_metres_with_plus_y_up(demo):
    import pygltflib


    _, _, out, template, result = demo
    back = trimesh.load(out / "leaf.glb", force="mesh", process=False)
    texture = back.visual.material.baseColorTexture
    assert texture is not None  # the scan, not a placeholder
    np.testing.assert_array_equal(np.asarray(texture.convert("RGB")), np.asarray(template.texture.convert("RGB")))
    np.testing.assert_allclose(back.vertices, gltf_frame(result.vertices), atol=1e-6)
    assert all(m.doubleSided for m in pygltflib.GLTF2().load(str(out / "leaf.glb")).materials)


@pytest.mark.slow
def test_demo_glb_passes_the_khronos_validator(demo, validate_gltf):

    _, _, out, _, _ = demo
    assert gltf_problems(validate_gltf(out / "leaf.glb")) == []
