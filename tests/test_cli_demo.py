"""`wiltfit demo`: the whole job on the shipped case, and its refusal to clobber other files."""

import json

import numpy as np
import pytest
import trimesh
from PIL import Image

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


@pytest.mark.slow
def test_demo_writes_outputs_that_open_and_match_the_truth(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--no-cache"]) == 0
    printed = capsys.readouterr().out
    assert "tip drop (cm)" in printed and "IoU" in printed
    fit = json.loads((out / "fit.json").read_text())
    for key in ("tip_drop_cm", "droop_angle_deg", "projected_area_cm2"):
        assert np.isfinite(fit["traits"][key])
    assert fit["converged"] is True and fit["iou"] > 0.85
    truth = fit["truth"]["traits"]
    # the demo leaf is 10 cm long: the fitted tip drop is within 1 cm of the truth
    assert abs(fit["traits"]["tip_drop_cm"] - truth["tip_drop_cm"]) < 1.0
    mesh = trimesh.load(out / "leaf.glb", force="mesh")
    assert len(mesh.vertices) > 100 and np.all(np.isfinite(mesh.vertices))
    with Image.open(out / "overlay.png") as im:
        assert im.size[0] > 600 and im.size[1] > 200
