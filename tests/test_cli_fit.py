"""`wiltfit fit` and `wiltfit synth` on the command line: outputs per the contract, exit status 2
with one line on bad input, nothing half-written."""

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from conftest import capturing_fits, gltf_frame, gltf_problems
from wiltfit.cli import main

FIT_KEYS = {"traits", "iou", "t", "converged"}
TRAIT_KEYS = {"tip_drop_cm", "droop_angle_deg", "projected_area_cm2"}


@pytest.fixture(autouse=True)
def _suite_cache(monkeypatch):
    """The CLI's compilation cache is the suite's (conftest.JAX_CACHE), never the user's home;
    JAX's config is left as it was."""
    import jax

    from conftest import JAX_CACHE

    monkeypatch.setenv("WILTFIT_CACHE_DIR", str(JAX_CACHE))
    before = jax.config.jax_compilation_cache_dir
    yield
    jax.config.update("jax_compilation_cache_dir", before)


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory):
    """A synthetic side-view case written by `wiltfit synth --single` (the demo's case: from
    above alone a wilted leaf's droop is ambiguous)."""
    d = tmp_path_factory.mktemp("synth") / "case"
    rc = main(["-q", "synth", "--out", str(d), "--single", "--n", "1", "--seed", "7", "--view", "side", "--size", "480,360"])
    assert rc == 0
    return d


def _run(argv) -> int:
    """`wiltfit ARGV` in this process; argparse's own errors exit through SystemExit."""
    try:
        return main(argv)
    except SystemExit as e:
        return int(e.code)


def _truth(d):
    return json.loads((d / "truth.json").read_text())


def _fit_argv(d, out, **over):
    tr = _truth(d)
    argv = {
        "photo": str(d / "photo.png"),
        "--template": str(d / "scan.png"),
        "--template-px-per-cm": str(tr["scan_px_per_cm"]),
        "--template-base": "{},{}".format(*tr["scan_base_px"]),
        "--template-tip": "{},{}".format(*tr["scan_tip_px"]),
        "--px-per-cm": str(tr["px_per_cm"]),
        "--view": "side",
        "--out": str(out),
    }
    argv.update(over)
    flat = ["-q", "fit", argv.pop("photo")]
    for k, v in argv.items():
        if v is not None:
            flat += [k, v]
    return flat


def _assert_one_line_error(capsys, rc, *words):
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err and "\n" not in err, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, err


def test_synth_writes_a_complete_case(case_dir):
    names = {p.name for p in case_dir.iterdir()}
    assert {"photo.png", "scan.png", "mask.png", "truth.json"} <= names
    assert not [n for n in names if n.startswith(".")]
    tr = _truth(case_dir)
    assert len(tr["t"]) == len(tr["joints_world"]) and tr["view"] == "side"


def test_synth_both_views_are_one_leaf(tmp_path):
    assert _run(["-q", "synth", "--out", str(tmp_path / "d"), "--n", "1", "--seed", "4", "--view", "both", "--size", "160,128"]) == 0
    dirs = sorted(p.name for p in (tmp_path / "d").iterdir())
    assert dirs == ["case_004_side", "case_004_top"]
    side, top = (_truth(tmp_path / "d" / n) for n in dirs)
    assert side["t"] == top["t"] and (side["view"], top["view"]) == ("side", "top")


@pytest.mark.parametrize(
    "argv, word",
    [(["--size", "12"], "--size"), (["--n", "0"], "--n"), (["--single", "--n", "2"], "--single")],
)
def test_synth_bad_arguments_exit_2(tmp_path, capsys, argv, word):
    rc = _run(["synth", "--out", str(tmp_path / "d"), *argv])
    _assert_one_line_error(capsys, rc, word)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize(
    "over, words",
    [
        ({"--template": None, "--template-px-per-cm": None, "--template-base": None, "--template-tip": None}, ["--template", "--leaf"]),
        ({"--leaf": "cucumber"}, ["either"]),
        ({"--px-per-cm": "-3"}, ["--px-per-cm"]),
        ({"--template-px-per-cm": "0"}, ["--template-px-per-cm"]),
        ({"--base": "12"}, ["--base"]),
        ({"--base": "5000,10"}, ["--base", "outside"]),
        ({"--template-tip": "9999,1"}, ["--template-tip", "outside"]),
        ({"--view": "front"}, ["--view"]),
        ({"--px-per-cm": None}, ["--px-per-cm"]),
        ({"--solver": "newton"}, ["--solver"]),
        ({"--length-cm": "10"}, ["--length-cm"]),
    ],
)
def test_bad_arguments_exit_2_with_one_line(case_dir, tmp_path, capsys, over, words):
    out = tmp_path / "out"
    rc = _run(_fit_argv(case_dir, out, **over))
    _assert_one_line_error(capsys, rc, *words)
    assert not out.exists()
    assert not list(tmp_path.iterdir())


def test_unreadable_photo_exits_2(case_dir, tmp_path, capsys):
    bad = tmp_path / "photo.png"
    bad.write_bytes(b"not an image")
    argv = _fit_argv(case_dir, tmp_path / "out")
    argv[2] = str(bad)
    _assert_one_line_error(capsys, main(argv), "photo.png")
    assert not (tmp_path / "out").exists()


def test_out_folder_with_other_files_is_refused(case_dir, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    _assert_one_line_error(capsys, main(_fit_argv(case_dir, out)), "--out")
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def _stub_fit(converged=True, mesh_ok=True):
    """A stand-in for wiltfit.fit.fit_photo that returns at once: these tests are about the
    command line's plumbing (files, atomicity, exit status), not about the fit."""
    from types import SimpleNamespace

    from wiltfit.traits import leaf_traits

    calls = []

    def fit_photo(photo, *, template, px_per_cm, base=None, view="side", **kw):
        calls.append(dict(px_per_cm=px_per_cm, base=base, view=view, **kw))
        t = np.zeros(template.n_joints)
        traits = leaf_traits(np.asarray(template.mesh.vertices), template)
        mask = np.zeros(photo.shape[:2], bool)
        mask[40:60, 30:120] = True
        summary = {
            "traits": traits.as_dict(), "iou": 0.95, "t": t.tolist(),
            "t_se": [float("nan")] * len(t), "converged": converged,
        }
        return SimpleNamespace(
            converged=converged, message="" if converged else "IoU 0.31 < 0.85", result="stub",
            t=t, traits=traits, iou=0.95, masks=[mask], target_masks=[mask], boundary_px=1.0,
            mesh=template.mesh if mesh_ok else None, as_dict=lambda: dict(summary),
        )

    fit_photo.calls = calls
    return fit_photo


def test_outputs_per_contract_with_the_fit_stubbed(case_dir, tmp_path, monkeypatch):
    import wiltfit.fit

    stub = _stub_fit()
    monkeypatch.setattr(wiltfit.fit, "fit_photo", stub, raising=False)
    out = tmp_path / "out"
    assert _run(_fit_argv(case_dir, out, **{"--base": "30,50"})) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert sorted(p.name for p in out.iterdir()) == ["fit.json", "leaf.glb", "overlay.png"]
    res = json.loads((out / "fit.json").read_text())  # strict JSON: NaN became null
    assert FIT_KEYS <= set(res) and TRAIT_KEYS <= set(res["traits"])
    assert res["t_se"][0] is None
    tr = _truth(case_dir)
    assert stub.calls == [dict(px_per_cm=tr["px_per_cm"], base=(30.0, 50.0), view="side", solver="levenberg-marquardt")]


def test_a_preset_template_is_built_from_leaf_and_length(case_dir, tmp_path, monkeypatch):
    import wiltfit.fit

    seen = []
    stub = _stub_fit()

    def spy(photo, *, template, **kw):
        seen.append(template)
        return stub(photo, template=template, **kw)

    monkeypatch.setattr(wiltfit.fit, "fit_photo", spy, raising=False)
    none = {"--template": None, "--template-px-per-cm": None, "--template-base": None, "--template-tip": None}
    argv = _fit_argv(case_dir, tmp_path / "out", **none, **{"--leaf": "watermelon", "--length-cm": "14"})
    assert _run(argv) == 0
    assert seen[0].length_cm == pytest.approx(14.0)
    res = json.loads((tmp_path / "out" / "fit.json").read_text())
    assert res["template"] == {"preset": "watermelon", "length_cm": 14.0}


def test_reruns_replace_results_and_a_fit_that_does_not_converge_exits_3_writing_them(case_dir, tmp_path, monkeypatch, capsys, caplog):
    import wiltfit.fit

    monkeypatch.setattr(wiltfit.fit, "fit_photo", _stub_fit(), raising=False)
    out = tmp_path / "out"
    assert _run(_fit_argv(case_dir, out)) == 0
    first = (out / "fit.json").stat().st_mtime_ns
    assert _run(_fit_argv(case_dir, out)) == 0  # a second run replaces the results
    assert (out / "fit.json").stat().st_mtime_ns != first
    capsys.readouterr()
    monkeypatch.setattr(wiltfit.fit, "fit_photo", _stub_fit(converged=False), raising=False)
    caplog.clear()
    assert _run(_fit_argv(case_dir, out)) == 3
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "converge" in warnings[0] and "IoU 0.31" in warnings[0]  # one warning line
    assert sorted(p.name for p in out.iterdir()) == ["fit.json", "leaf.glb", "overlay.png"]
    res = json.loads((out / "fit.json").read_text())
    assert res["converged"] is False
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_failure_while_writing_leaves_nothing_behind(case_dir, tmp_path, monkeypatch, capsys):
    import wiltfit.fit

    monkeypatch.setattr(wiltfit.fit, "fit_photo", _stub_fit(mesh_ok=False), raising=False)
    out = tmp_path / "out"
    rc = _run(_fit_argv(case_dir, out))
    assert rc == 2
    assert not list(tmp_path.iterdir())


class Fitted(NamedTuple):
    rc: int
    out: Path
    template: object  # the LeafModel the command line built from the scan
    result: object  # fit_photo's FitResult


@pytest.fixture(scope="module")
def fitted(case_dir, tmp_path_factory):
    """One `wiltfit fit` run on the synthetic case with its scan as the template."""
    import wiltfit.fit

    if not hasattr(wiltfit.fit, "fit_photo"):  # pragma: no cover - until the fit lands
        pytest.skip("wiltfit.fit.fit_photo is not in this checkout yet")
    out = tmp_path_factory.mktemp("fit") / "result"
    with capturing_fits() as seen:
        rc = main(_fit_argv(case_dir, out))
    ((template, result),) = seen
    return Fitted(rc, out, template, result)


def test_fit_writes_the_contracted_outputs(fitted, case_dir):
    rc, out = fitted.rc, fitted.out
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["fit.json", "leaf.glb", "overlay.png"]
    res = json.loads((out / "fit.json").read_text())
    assert FIT_KEYS <= set(res) and TRAIT_KEYS <= set(res["traits"])
    assert res["converged"] is True
    assert all(np.isfinite(res["traits"][k]) for k in TRAIT_KEYS)
    assert len(res["t"]) >= 2 and all(0.0 <= x <= 1.0 for x in res["t"])
    assert res["boundary_px"] <= min(q["tolerance_px"] for q in res["quality"])  # what converged means


def test_fit_traits_are_near_the_truth_and_match_the_mesh(fitted, case_dir):
    import trimesh

    from wiltfit.traits import projected_area

    out = fitted.out
    res, tr = json.loads((out / "fit.json").read_text()), _truth(case_dir)
    # A top view shows the projected area directly (the tip drop only through foreshortening).
    # The accuracy targets are tested on the library's fit; here the command line must carry
    # the numbers through, not garble them.
    assert res["traits"]["projected_area_cm2"] == pytest.approx(tr["traits"]["projected_area_cm2"], rel=0.1)
    assert res["traits"]["tip_drop_cm"] > 0
    mesh = trimesh.load(out / "leaf.glb", force="mesh", process=False)
    world = np.asarray(mesh.vertices)  # glTF's frame (m, +Y up) back to wiltfit's (cm, +Z up)
    v = 100.0 * np.column_stack([world[:, 0], -world[:, 2], world[:, 1]])
    area = projected_area(v, np.asarray(mesh.faces))
    assert area == pytest.approx(res["traits"]["projected_area_cm2"], rel=1e-3)


def test_fit_outputs_are_readable(fitted):
    import trimesh
    from PIL import Image

    out = fitted.out
    with Image.open(out / "overlay.png") as im:
        assert im.size[0] > 200 and im.size[1] > 100
    mesh = trimesh.load(out / "leaf.glb", force="mesh")
    assert len(mesh.faces) > 50 and np.all(np.isfinite(mesh.vertices))


def test_fit_leaves_no_hidden_files(fitted):
    rc, out = fitted.rc, fitted.out
    assert rc == 0
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_fitted_glb_has_the_scan_as_its_texture(fitted):
    import trimesh

    back = trimesh.load(fitted.out / "leaf.glb", force="mesh", process=False)
    texture = back.visual.material.baseColorTexture
    assert texture is not None
    scan = np.asarray(fitted.template.texture.convert("RGB"))
    np.testing.assert_array_equal(np.asarray(texture.convert("RGB")), scan)
    np.testing.assert_allclose(back.visual.uv, fitted.template.uv, atol=1e-6)


def test_fitted_glb_is_in_metres_with_plus_y_up(fitted):
    import trimesh

    world = np.asarray(trimesh.load(fitted.out / "leaf.glb", force="mesh", process=False).vertices)
    v = np.asarray(fitted.result.vertices)  # the fitted leaf, cm, +Z up
    np.testing.assert_allclose(world, gltf_frame(v), atol=1e-6)
    # the model's height (+Z, cm) is glTF's +Y in metres; the 10 cm leaf spans about 0.1 m
    np.testing.assert_allclose(world[:, 1], v[:, 2] / 100, atol=1e-6)
    assert 0.07 < np.ptp(world, axis=0).max() < 0.11


def test_fitted_glb_material_is_double_sided(fitted):
    import pygltflib

    materials = pygltflib.GLTF2().load(str(fitted.out / "leaf.glb")).materials
    assert len(materials) == 1 and materials[0].doubleSided


def test_fitted_glb_passes_the_khronos_validator(fitted, validate_gltf):
    assert gltf_problems(validate_gltf(fitted.out / "leaf.glb")) == []


def test_the_command_line_fills_its_persistent_compilation_cache(tmp_path):
    """In a fresh process (JAX sets its cache up once per process): the CLI's cache set-up
    points JAX at ``$WILTFIT_CACHE_DIR`` and compiled programs land there."""
    import os
    import subprocess
    import sys

    cache = tmp_path / "cache"
    code = (
        "import jax, jax.numpy as jnp\n"
        "from wiltfit.cli._fit import enable_cache, cache_dir\n"
        "enable_cache()\n"
        "assert jax.config.jax_compilation_cache_dir == cache_dir()\n"
        "jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((64, 64))).block_until_ready()\n"
    )
    env = dict(os.environ, WILTFIT_CACHE_DIR=str(cache), JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    assert cache.is_dir() and any(cache.iterdir())


def test_a_scans_template_is_built_once_per_setting_with_the_cache_on(tmp_path, monkeypatch):
    """``wiltfit fit`` and ``wiltfit batch`` take a scan's template from the cache folder when
    the same pixels, scale, base and tip were built before; anything else is built (a damaged
    entry too), and without the cache every call builds."""
    import jax

    from wiltfit import _cache, synth
    from wiltfit.model import LeafModel

    built = []
    real = LeafModel.from_scan.__func__

    def counted(cls, *a, **k):
        built.append(1)
        return real(cls, *a, **k)

    monkeypatch.setattr(LeafModel, "from_scan", classmethod(counted))
    case = synth.make_case(0, view="side", image_size=(240, 180))
    scan, px = case.scan, case.scan_px_per_cm

    def same(a, b):
        return (np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.mesh.faces, b.mesh.faces)
                and np.array_equal(a.rest, b.rest) and np.array_equal(a.mesh.visual.uv, b.mesh.visual.uv))

    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    try:
        first = _cache.cached_template(scan=scan, px_per_cm=px)
        again = _cache.cached_template(scan=scan, px_per_cm=px)
        assert len(built) == 1 and same(first, again) and again is not first
        assert again.length_cm == pytest.approx(first.length_cm)
        larger = _cache.cached_template(scan=scan, px_per_cm=0.5 * px)  # another scale
        assert len(built) == 2 and larger.length_cm == pytest.approx(2 * first.length_cm)
        other = scan.copy()
        other[0, 0] ^= 1  # one pixel's difference
        _cache.cached_template(scan=other, px_per_cm=px)
        _cache.cached_template(scan=scan, px_per_cm=px, base=tuple(case.scan_base_px), tip=tuple(case.scan_tip_px))
        assert len(built) == 4
        for f in (tmp_path / "wiltfit-templates").glob("*.pkl"):
            f.write_bytes(b"not a template")
        rebuilt = _cache.cached_template(scan=scan, px_per_cm=px)
        assert len(built) == 5 and same(first, rebuilt)
        jax.config.update("jax_compilation_cache_dir", None)
        _cache.cached_template(scan=scan, px_per_cm=px)
        _cache.cached_template(scan=scan, px_per_cm=px)
        assert len(built) == 7
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_overlay_figure_is_written_atomically(case_dir, tmp_path):
    import cv2
    import trimesh
    from PIL import Image

    from wiltfit.overlay import outline_from_mask, plot_fit_overlay

    photo = cv2.cvtColor(cv2.imread(str(case_dir / "photo.png")), cv2.COLOR_BGR2RGB)
    mask = cv2.imread(str(case_dir / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    outline = outline_from_mask(mask)
    assert outline and all(c.shape[1] == 2 for c in outline)
    # The outline traces the mask: every outline pixel is a mask pixel.
    for c in outline:
        u, v = c.astype(int).T
        assert mask[v, u].all()
    mesh = trimesh.creation.box((10.0, 6.0, 0.1))
    fig = plot_fit_overlay(photo, mask, mask, mesh3d=mesh, path=tmp_path / "o.png", title="t")
    assert len(fig.axes) == 3
    assert [p.name for p in tmp_path.iterdir()] == ["o.png"]
    with Image.open(tmp_path / "o.png") as im:
        assert im.size[0] > im.size[1] > 100
    assert len(plot_fit_overlay(photo, mask, outline).axes) == 2


def test_the_overlay_shows_the_leafs_part_of_the_photo_in_the_photos_shape():
    from wiltfit.overlay import plot_fit_overlay

    H, W = 720, 960
    photo = np.full((H, W, 3), 200, dtype=np.uint8)
    mask = np.zeros((H, W), dtype=bool)
    mask[300:340, 500:640] = True  # a small leaf
    outline = np.array([[490.0, 295.0], [660.0, 300.0], [650.0, 350.0], [495.0, 345.0]])
    fig = plot_fit_overlay(photo, mask, outline)
    for ax in fig.axes:
        (u0, u1), (v1, v0) = ax.get_xlim(), ax.get_ylim()
        assert 0 <= u0 + 0.5 and u1 + 0.5 <= W and 0 <= v0 + 0.5 and v1 + 0.5 <= H  # inside the photo
        assert u0 < 490 and u1 > 660 and v0 < 295 and v1 > 350  # the leaf and the fit, with a margin
        assert u1 - u0 < W / 2  # zoomed in
        assert (v1 - v0) / (u1 - u0) == pytest.approx(H / W, rel=0.02)  # the photo's shape
    # a leaf that fills the photo, or no leaf at all: the whole photo
    for m in (np.ones((H, W), dtype=bool), np.zeros((H, W), dtype=bool)):
        ax = plot_fit_overlay(photo, m, np.zeros((0, 2))).axes[0]
        assert ax.get_xlim() == (-0.5, W - 0.5) and ax.get_ylim() == (H - 0.5, -0.5)


@pytest.mark.parametrize(
    "which, word",
    [("photo", "photo"), ("mask", "target_mask"), ("outline", "fitted_outline_px"), ("path", "folder")],
)
def test_overlay_bad_input_raises_naming_it(case_dir, tmp_path, which, word):
    import cv2

    from wiltfit import WiltfitError
    from wiltfit.overlay import plot_fit_overlay

    photo = cv2.cvtColor(cv2.imread(str(case_dir / "photo.png")), cv2.COLOR_BGR2RGB)
    mask = cv2.imread(str(case_dir / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    args = dict(photo=photo, target_mask=mask, fitted_outline_px=mask, path=None)
    bad = {
        "photo": photo[..., 0],
        "mask": mask[:10],
        "outline": np.zeros((5, 3)),
        "path": tmp_path / "missing" / "o.png",
    }
    args["photo" if which == "photo" else {"mask": "target_mask", "outline": "fitted_outline_px", "path": "path"}[which]] = bad[which]
    with pytest.raises(WiltfitError, match=word):
        plot_fit_overlay(**args)


def test_several_photos_give_one_folder_each_and_a_traits_csv(case_dir, tmp_path, monkeypatch):
    import csv
    import shutil

    import wiltfit.fit

    stub = _stub_fit()
    calls = {"n": 0}

    def fit_photo(photo, **kw):  # the second photo does not converge
        calls["n"] += 1
        res = stub(photo, **kw)
        if calls["n"] == 2:
            res.converged, res.message = False, "IoU 0.31 < 0.7"
        return res

    monkeypatch.setattr(wiltfit.fit, "fit_photo", fit_photo, raising=False)
    photos = []
    for name in ("plant_a", "plant_b", "plant_c"):
        p = tmp_path / f"{name}.png"
        shutil.copy(case_dir / "photo.png", p)
        photos.append(str(p))
    out = tmp_path / "out"
    argv = _fit_argv(case_dir, out)
    i = argv.index(str(case_dir / "photo.png"))
    argv[i:i + 1] = photos
    assert _run(argv) == 3  # one photo did not converge
    assert sorted(p.name for p in out.iterdir()) == ["plant_a", "plant_b", "plant_c", "traits.csv"]
    assert sorted(p.name for p in (out / "plant_a").iterdir()) == ["fit.json", "leaf.glb", "overlay.png"]
    with open(out / "traits.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["photo"] for r in rows] == photos
    assert [r["converged"] for r in rows] == ["True", "False", "True"]
    assert "IoU" in rows[1]["message"]  # its traits are written, flagged by the converged column
    assert float(rows[0]["tip_drop_cm"]) == pytest.approx(json.loads((out / "plant_a" / "fit.json").read_text())["traits"]["tip_drop_cm"], abs=1e-3)
    assert {"tip_drop_cm", "droop_angle_deg", "projected_area_cm2"} <= set(rows[0])
