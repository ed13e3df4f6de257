"""`wiltfit fit CLOUD` and the point-cloud rows of `wiltfit batch`: the three files per the
contract (fit.json, points.png, leaf.glb), exit status 0/3 for a fit and 2 with one line and
nothing written for bad input; a manifest that mixes clouds and photos.

The cloud is an independent synthetic scan: ``tests/leafgen.py`` builds the leaf (its own outline,
ribbon wilting, stem) and samples it in 3D (``sample_points``: noise, a strip with no points, a
stem, outliers), and the template is rebuilt by wiltfit from leafgen's flat scan. One real fit
runs in a fresh process (``wiltfit fit``) and two in the batch; every process shares the suite's
persistent compilation cache (``conftest.JAX_CACHE``, ``$WILTFIT_CACHE_DIR``), so the cloud
solver compiles once.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import gltf_problems
from conftest import cli_env, run_cli

REPO = Path(__file__).resolve().parent.parent
POINTS_FILES = ["fit.json", "leaf.glb", "points.png"]
TRAIT_KEYS = ("tip_drop_cm", "droop_angle_deg", "projected_area_cm2", "projected_area_ratio")
QUALITY_KEYS = {"median_cm", "rms_cm", "p90_cm", "inlier_fraction", "coverage", "tolerance_cm", "n_points"}
#: Wall-clock limit of the subprocess, s (a shared 2-core machine is slow).
LIMIT_S = 600
#: leafgen's leaf: seed, photo size and scale of its side view (the photo row of the batch).
SEED = 0
N_POINTS = 4000


pytestmark = pytest.mark.usefixtures("suite_cache")  # the suite's compilation cache (conftest)
_env, _run = cli_env, run_cli


def _strict_json(path: Path):
    """JSON as the standard has it: NaN and infinities are refused."""

    def refuse(name):
        raise AssertionError(f"{path} holds {name}")

    return json.loads(path.read_text(), parse_constant=refuse)


def _write_xyz(path: Path, xyz, header="x y z", extra=None) -> Path:
    cols = [np.asarray(xyz, dtype=float)] + ([np.asarray(extra, dtype=float)[:, None]] if extra is not None else [])
    np.savetxt(path, np.hstack(cols), header=header, comments="", fmt="%.17g")
    return path


@pytest.fixture(scope="module")
def leaf(tmp_path_factory):
    """leafgen's leaf: its 3D scan as a PLY (cm), its flat scan (the template) and its side view
    (a photo), with the truth."""
    from PIL import Image

    from leafgen import make_case, sample_points
    from wiltfit.points import PointCloud, write_points_ply

    d = tmp_path_factory.mktemp("cloud")
    case = make_case(SEED, view="side", image_size=(320, 240), px_per_cm=20.0)
    xyz = sample_points(case, n=N_POINTS)
    write_points_ply(d / "leaf.ply", PointCloud(xyz))
    Image.fromarray(case.scan).save(d / "scan.png")
    Image.fromarray(case.photos["side"]).save(d / "side.png")
    return SimpleNamespace(
        dir=d, xyz=xyz, ply=d / "leaf.ply", scan=d / "scan.png", photo=d / "side.png", case=case,
        scan_px_per_cm=float(case.scan_px_per_cm), px_per_cm=float(case.px_per_cm["side"]),
        length_cm=float(case.length_cm), truth=case.truth,
    )


def _fit_argv(leaf, cloud, out, *more, template=True) -> list[str]:
    tpl = (["--template", str(leaf.scan), "--template-px-per-cm", str(leaf.scan_px_per_cm)] if template
           else ["--leaf", "cucumber", "--length-cm", f"{leaf.length_cm:.3f}"])
    return ["fit", str(cloud), *tpl, "--out", str(out), *more]


# ----------------------------------------------------------------------------- one real fit
@pytest.fixture(scope="module")
def fitted(leaf, cache_dir, tmp_path_factory):
    """`wiltfit fit leaf.ply --template scan.png ...` in a fresh process."""
    out = tmp_path_factory.mktemp("fit") / "result"
    cmd = [sys.executable, "-m", "wiltfit", *_fit_argv(leaf, leaf.ply, out)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=_env(cache_dir), capture_output=True, text=True, timeout=LIMIT_S)
    seconds = time.perf_counter() - t0
    assert r.returncode in (0, 3), r.stderr[-3000:]
    return SimpleNamespace(rc=r.returncode, out=out, stderr=r.stderr, seconds=seconds)


def test_a_cloud_fit_writes_fit_json_points_png_and_leaf_glb(fitted):
    assert fitted.rc in (0, 3)
    assert sorted(p.name for p in fitted.out.iterdir()) == POINTS_FILES
    assert sorted(p.name for p in fitted.out.parent.iterdir()) == ["result"]  # no temporary folder left
    lines = [ln for ln in fitted.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, fitted.stderr  # one line: the result, or the warning of exit status 3
    assert ("did not converge" in lines[0]) == (fitted.rc == 3)


def test_fit_json_describes_the_cloud_fit(fitted, leaf):
    res = _strict_json(fitted.out / "fit.json")
    assert res["input"] == "points"
    assert res["points"] == str(leaf.ply) and res["points_unit"] == "cm"
    assert res["n_points"] == res["n_points_read"] == N_POINTS and res["selection"] is None
    assert res["base_xyz_given"] is None
    assert res["template"] == {"scan": str(leaf.scan), "px_per_cm": leaf.scan_px_per_cm}
    assert res["converged"] is (fitted.rc == 0) and isinstance(res["message"], str)
    assert (res["message"] == "") == res["converged"]
    assert set(TRAIT_KEYS) <= set(res["traits"]) and all(math.isfinite(res["traits"][k]) for k in TRAIT_KEYS)
    assert len(res["t"]) >= 2 and all(-0.5 < x <= 1.0 for x in res["t"])  # a side vein's t may fold up
    base = res["pose"]["base_xyz"]
    assert len(base) == 3 and all(math.isfinite(x) for x in base)
    assert {"azimuth_deg", "inclination_deg", "roll_deg", "scale"} <= set(res["pose"])
    (q,) = res["quality"]
    assert QUALITY_KEYS <= set(q) and q["n_points"] == N_POINTS
    assert res["iou"] is None and res["boundary_px"] is None  # no photo: unknown, not 0
    assert res["fit_seconds"] > 0 and res["wiltfit_version"] and "base_xyz" in res["units"]


def test_the_cloud_fit_json_is_consistent(fitted, leaf):
    """What fit.json says agrees with itself and the exit status (the fit's accuracy is
    tests/test_fit_points.py's, on held-out clouds)."""
    res = _strict_json(fitted.out / "fit.json")
    assert (fitted.rc == 0) == bool(res["converged"]) and fitted.rc in (0, 3)
    q = res["quality"][0]
    if res["converged"]:
        assert q["median_cm"] <= q["tolerance_cm"] and not res["message"]
    else:
        assert res["message"]
    for k in ("tip_drop_cm", "droop_angle_deg", "projected_area_cm2"):
        assert np.isfinite(res["traits"][k])
    # the base lies within the cloud's extent, and the leaf about as long as the template
    base = np.asarray(res["pose"]["base_xyz"])
    assert np.all(base >= leaf.xyz.min(axis=0) - 1.0) and np.all(base <= leaf.xyz.max(axis=0) + 1.0)
    assert 0.8 < res["pose"]["scale"] < 1.25


def test_the_glb_is_the_fitted_leaf_with_its_base_at_the_origin(fitted, leaf):
    import trimesh

    from wiltfit.traits import projected_area

    res = _strict_json(fitted.out / "fit.json")
    mesh = trimesh.load(fitted.out / "leaf.glb", force="mesh", process=False)
    w = np.asarray(mesh.vertices)  # glTF's frame (m, +Y up) back to wiltfit's (cm, +Z up)
    v = 100.0 * np.column_stack([w[:, 0], -w[:, 2], w[:, 1]])
    assert projected_area(v, np.asarray(mesh.faces)) == pytest.approx(res["traits"]["projected_area_cm2"], rel=1e-3)
    assert np.linalg.norm(v, axis=1).min() < 0.02 * leaf.length_cm  # the base, at the origin
    # placed at base_xyz, the leaf lies on the cloud (its points within a few mm)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(leaf.xyz).query(v + np.asarray(res["pose"]["base_xyz"]))
    assert np.median(d) < 0.3


def test_the_glb_passes_the_khronos_validator(fitted, validate_gltf):
    assert gltf_problems(validate_gltf(fitted.out / "leaf.glb")) == []


def test_points_png_is_a_png_of_the_figure_s_size(fitted):
    from PIL import Image

    with Image.open(fitted.out / "points.png") as im:
        assert im.format == "PNG"
        assert 1000 <= im.size[0] <= 1600 and 400 <= im.size[1] <= 800  # plot_points_fit: 1300 x 560
        assert len(set(np.asarray(im.convert("L")).ravel()[::97].tolist())) > 10  # not blank


# ----------------------------------------------------------------------------- bad input
def _assert_one_line_error(capsys, rc, *words):
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert err and "\n" not in err, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, err


@pytest.fixture(scope="module")
def bad_files(leaf, tmp_path_factory):
    """Point files that must be refused, by name."""
    d = tmp_path_factory.mktemp("bad")
    header = "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    (d / "empty.ply").write_text(header)
    _write_xyz(d / "empty.xyz", np.zeros((0, 3)))
    nan = leaf.xyz.copy()
    nan[7, 2] = np.nan
    _write_xyz(d / "nan.xyz", nan)
    (d / "junk.ply").write_bytes(b"\x00\x01 not a ply file")
    (d / "leaf.obj").write_text("v 0 0 0\n")
    return d


BAD_CLOUDS = [
    ("empty.ply", [], ["empty.ply", "no points"]),
    ("empty.xyz", [], ["empty.xyz", "no points"]),
    ("nan.xyz", [], ["nan.xyz", "NaN"]),
    ("junk.ply", [], ["junk.ply", "PLY"]),
    ("missing.ply", [], ["missing.ply", "does not exist"]),
    ("leaf.obj", [], ["leaf.obj", ".ply"]),  # an unknown extension is a photo, and says so
]


@pytest.mark.parametrize("name, more, words", BAD_CLOUDS, ids=[n for n, _, _ in BAD_CLOUDS])
def test_a_bad_point_file_exits_2_and_writes_nothing(leaf, bad_files, tmp_path, capsys, name, more, words):
    out = tmp_path / "out"
    rc = _run(_fit_argv(leaf, bad_files / name, out, *more, template=False))
    _assert_one_line_error(capsys, rc, *words)
    assert not list(tmp_path.iterdir())


BAD_OPTIONS = [
    (["--points-unit", "m"], ["2 m", "unit"]),  # a 10 cm leaf read in metres: 10 m across
    (["--points-unit", "mm"], ["--points-unit", "across"]),  # 1 cm across for a 9 cm leaf
    (["--points-unit", "inch"], ["--points-unit"]),
    (["--base-xyz", "1,2"], ["--base-xyz", "X,Y,Z"]),
    (["--base-xyz", "1,2,nan"], ["--base-xyz", "finite"]),
    (["--base-xyz", "500,0,0"], ["--base-xyz", "cm"]),  # far from every point: another unit or frame
    (["--seed-xyz", "0,0,100"], ["seed_xyz", "cm"]),
    (["--label", "3"], ["labels"]),  # the cloud has none
    (["--label", "three"], ["--label"]),
    (["--px-per-cm", "20"], ["--px-per-cm", "photo"]),
    (["--base", "30,40"], ["--base", "photo", "--base-xyz"]),
    (["--view", "side"], ["--view", "photo"]),
]


@pytest.mark.parametrize("more, words", BAD_OPTIONS, ids=[" ".join(m) for m, _ in BAD_OPTIONS])
def test_bad_options_with_a_cloud_exit_2_and_write_nothing(leaf, tmp_path, capsys, more, words):
    out = tmp_path / "out"
    rc = _run(_fit_argv(leaf, leaf.ply, out, *more, template=False))
    _assert_one_line_error(capsys, rc, *words)
    assert not list(tmp_path.iterdir())


def test_two_clouds_or_a_cloud_and_a_photo_exit_2(leaf, tmp_path, capsys):
    argv = _fit_argv(leaf, leaf.ply, tmp_path / "out", template=False)
    for other in (leaf.ply, leaf.photo):
        rc = _run(argv[:2] + [str(other)] + argv[2:])
        _assert_one_line_error(capsys, rc, "one point cloud")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "more", [["--points-unit", "mm"], ["--base-xyz", "0,0,0"], ["--seed-xyz", "0,0,0"], ["--label", "1"]],
    ids=lambda m: m[0],
)
def test_cloud_options_with_a_photo_exit_2(leaf, tmp_path, capsys, more):
    argv = _fit_argv(leaf, leaf.photo, tmp_path / "out", "--px-per-cm", str(leaf.px_per_cm), *more)
    _assert_one_line_error(capsys, _run(argv), more[0], "point cloud")
    assert not list(tmp_path.iterdir())


def test_a_photo_still_needs_its_scale(leaf, tmp_path, capsys):
    _assert_one_line_error(capsys, _run(_fit_argv(leaf, leaf.photo, tmp_path / "out")), "--px-per-cm")
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- a batch of clouds and photos
def _stub_fit_views(calls: list):
    """A stand-in for wiltfit.fit.fit_views (what a batch calls on a photo's row, segmented)
    that returns at once: the photo row is there for the batch's plumbing, not for the photo
    fit."""
    from wiltfit.traits import leaf_traits

    def fit_views(views, template, **kw):
        (v,) = views
        calls.append(float(v.camera.px_per_cm))
        traits = leaf_traits(np.asarray(template.mesh.vertices), template)
        mask = np.zeros(v.mask.shape, bool)
        mask[40:60, 30:120] = True
        summary = {"traits": traits.as_dict(), "iou": 0.9, "t": [0.0] * template.n_joints, "converged": True}
        return SimpleNamespace(
            converged=True, message="", result="stub", t=None, traits=traits, iou=0.9, masks=[mask],
            target_masks=[mask], boundary_px=1.0, mesh=template.mesh, as_dict=lambda: dict(summary),
        )

    return fit_views


def _read_table(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def batch_run(leaf, bad_files, cache_dir, tmp_path_factory):
    """`wiltfit batch` in this process on 2 clouds (leafgen's scan as a PLY in cm; as a text file
    in mm holding a second, labelled leaf beside it, picked by its label), a photo (its fit
    stubbed) and a cloud with a NaN coordinate."""
    import shutil

    import jax

    import wiltfit.fit

    d = tmp_path_factory.mktemp("batch")
    shutil.copy(leaf.ply, d / "leaf.ply")
    shutil.copy(leaf.scan, d / "scan.png")
    shutil.copy(leaf.photo, d / "side.png")
    shutil.copy(bad_files / "nan.xyz", d / "nan.xyz")
    two = np.concatenate([leaf.xyz, leaf.xyz + [0.0, 30.0, 0.0]])  # a neighbour 30 cm away, label 2
    labels = np.repeat([1, 2], len(leaf.xyz))
    _write_xyz(d / "plant_mm.xyz", 10.0 * two, header="x y z label", extra=labels)
    s = leaf.scan_px_per_cm
    header = ["photo", "points", "points_unit", "label", "template", "template_px_per_cm", "px_per_cm", "genotype"]
    rows = [
        ["", "leaf.ply", "", "", "scan.png", s, "", "wt"],
        ["", "plant_mm.xyz", "mm", "1", "scan.png", s, "", "wt"],
        ["side.png", "", "", "", "scan.png", s, leaf.px_per_cm, "mut"],
        ["", "nan.xyz", "", "", "scan.png", s, "", "mut"],
    ]
    manifest = d / "manifest.csv"
    with open(manifest, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    out = d / "out"
    calls = []
    before = jax.config.jax_compilation_cache_dir
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WILTFIT_CACHE_DIR", str(cache_dir))
        mp.setattr(wiltfit.fit, "fit_views", _stub_fit_views(calls))
        t0 = time.perf_counter()
        rc = _run(["-q", "batch", str(manifest), "--out", str(out)])
        seconds = time.perf_counter() - t0
    jax.config.update("jax_compilation_cache_dir", before)
    return SimpleNamespace(rc=rc, out=out, manifest=manifest, calls=calls, seconds=seconds)


def test_a_batch_of_clouds_and_a_photo_records_each_row(batch_run, leaf):
    run = batch_run
    assert run.rc == 3  # the bad cloud
    table = _read_table(run.out / "traits.csv")
    assert [r["id"] for r in table] == ["leaf", "plant_mm", "side", "nan"]
    by = {r["id"]: r for r in table}
    assert by["leaf"]["status"] in ("fitted", "not_converged") and by["plant_mm"]["status"] in ("fitted", "not_converged")
    assert by["side"]["status"] == "fitted" and run.calls == [leaf.px_per_cm]
    assert by["nan"]["status"] == "error" and "NaN" in by["nan"]["message"] and "\n" not in by["nan"]["message"]
    assert all(by["nan"][c] == "" for c in TRAIT_KEYS)
    # the clouds' rows: traits, no IoU or outline distance; the table names the cloud
    for rid in ("leaf", "plant_mm"):
        r = by[rid]
        assert r["iou"] == "" and r["boundary_px"] == "" and r["photo"] == ""
        assert all(math.isfinite(float(r[c])) for c in TRAIT_KEYS) and float(r["fit_seconds"]) > 0
        fit = _strict_json(run.out / rid / "fit.json")
        for c in TRAIT_KEYS:
            assert float(r[c]) == pytest.approx(fit["traits"][c], rel=1e-12)
        assert fit["input"] == "points" and fit["id"] == rid
    assert [by[i]["points"] for i in ("leaf", "plant_mm", "side", "nan")] == ["leaf.ply", "plant_mm.xyz", "", "nan.xyz"]
    assert [r["genotype"] for r in table] == ["wt", "wt", "mut", "mut"]  # other columns carried
    # the same leaf, once in cm and once in mm beside a neighbour: the same fit
    a, b = (_strict_json(run.out / i / "fit.json") for i in ("leaf", "plant_mm"))
    assert b["points_unit"] == "mm" and b["selection"] == {"seed_xyz": None, "label": 1}
    assert b["n_points"] == N_POINTS and b["n_points_read"] == 2 * N_POINTS
    assert b["traits"]["tip_drop_cm"] == pytest.approx(a["traits"]["tip_drop_cm"], abs=0.02 * leaf.length_cm)
    np.testing.assert_allclose(b["pose"]["base_xyz"], a["pose"]["base_xyz"], atol=0.02 * leaf.length_cm)


def test_a_batch_row_s_folder_holds_its_kind_of_files(batch_run):
    out = batch_run.out
    for rid in ("leaf", "plant_mm"):
        assert sorted(p.name for p in (out / rid).iterdir()) == [*POINTS_FILES, "row.json"]
    assert sorted(p.name for p in (out / "side").iterdir()) == ["fit.json", "leaf.glb", "overlay.png", "row.json"]
    assert sorted(p.name for p in (out / "nan").iterdir()) == ["row.json"]
    rec = json.loads((out / "plant_mm" / "row.json").read_text())
    assert rec["input"] == "points" and rec["points"] == "plant_mm.xyz" and rec["series"] is None
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]
    # the report shows a cloud's figure as its thumbnail
    assert {"leaf.jpg", "plant_mm.jpg", "side.jpg"} <= {p.name for p in (out / "report_files" / "thumbs").iterdir()}


def test_a_rerun_of_the_batch_fits_nothing(batch_run, monkeypatch):
    import wiltfit.fit

    def no_fit(*a, **k):  # pragma: no cover - the assertion
        raise AssertionError("a row was fitted again")

    monkeypatch.setattr(wiltfit.fit, "fit_photo", no_fit)
    monkeypatch.setattr(wiltfit.fit, "fit_views", no_fit)
    monkeypatch.setattr(wiltfit.fit, "fit_points", no_fit)
    records = {p.parent.name: json.loads(p.read_text())["finished"] for p in batch_run.out.glob("*/row.json")}
    assert _run(["-q", "batch", str(batch_run.manifest), "--out", str(batch_run.out)]) == 3
    assert {p.parent.name: json.loads(p.read_text())["finished"] for p in batch_run.out.glob("*/row.json")} == records


# ----------------------------------------------------------------------------- manifest cells and columns
def _manifest(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_a_cloud_row_s_cells_are_checked_when_the_manifest_is_read(tmp_path):
    from wiltfit.batch import read_manifest

    text = (
        "photo,points,points_unit,base_xyz,seed_xyz,label,preset,length_cm,px_per_cm,view,leaf,time\n"
        ",a.ply,mm,\"1,2,3\",\"0,0,0\",4,cucumber,10,,,A,1\n"  # good: a cloud, not in A's series
        "b.png,,,,,,cucumber,10,12,side,A,2\n"  # good: a photo, A's series
        ",c.ply,furlong,,,,cucumber,10,,,,\n"
        ",d.ply,,\"1,2\",,,cucumber,10,,,,\n"
        ",e.ply,,,,x,cucumber,10,,,,\n"
        ",f.ply,,,,,cucumber,10,12,,,\n"
        "g.png,g.ply,,,,,cucumber,10,12,,,\n"
        "h.png,,mm,,,,cucumber,10,12,,,\n"
        ",h.png,,,,,cucumber,10,,,,\n"
        ",,,,,,cucumber,10,,,,\n"
        ",k.ply,,,,,cucumber,10,,top,,\n"
    )
    m = read_manifest(_manifest(tmp_path / "m.csv", text))
    rows = {r.id: r for r in m.rows}
    a = rows["a"]
    assert a.error == "" and a.is_points and a.points == str(tmp_path / "a.ply") and a.points_unit == "mm"
    assert a.base_xyz == (1.0, 2.0, 3.0) and a.seed_xyz == (0.0, 0.0, 0.0) and a.label == 4 and a.photo is None
    assert not a.in_series and m.series == {"A": (1,)}  # the photo alone is A's series
    assert rows["b"].error == "" and not rows["b"].is_points and rows["b"].points is None
    words = {
        "c": "points_unit", "d": "base_xyz", "e": "label", "f": "px_per_cm", "g": "both",
        "h": "points_unit", "h_2": "point-cloud file", "row": "empty", "k": "view",
    }
    for rid, word in words.items():
        assert word in rows[rid].error, (rid, rows[rid].error)


@pytest.mark.parametrize(
    "text, word",
    [
        ("points,preset,length_cm,px_per_cm\na.ply,cucumber,10,12\n", "px_per_cm"),  # no photos: no px/cm
        ("photo,preset,length_cm,px_per_cm,label\na.png,cucumber,10,12,3\n", "label"),  # a cloud's column, no clouds
        ("preset,length_cm\ncucumber,10\n", "points"),
    ],
    ids=["px_per_cm without photo", "label without points", "neither photo nor points"],
)
def test_cloud_columns_are_checked_with_the_manifest(tmp_path, capsys, text, word):
    manifest = _manifest(tmp_path / "manifest.csv", text)
    rc = _run(["batch", str(manifest), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err and "\n" not in err and word in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.csv"]


def test_a_manifest_of_clouds_alone_needs_no_px_per_cm(tmp_path):
    from wiltfit.batch import read_manifest, traits_columns

    m = read_manifest(_manifest(tmp_path / "m.csv", "points,preset,length_cm,plot\na.ply,cucumber,10,7\n"))
    assert m.rows[0].error == "" and m.rows[0].id == "a"
    assert traits_columns(m)[-2:] == ["points", "plot"]
