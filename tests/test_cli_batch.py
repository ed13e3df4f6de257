"""`wiltfit batch` and `wiltfit.fit_manifest`: every manifest row exactly once in traits.csv, in
manifest order; a bad row recorded with its reason while the batch goes on; a killed run
resumed without fitting a row twice; Dask workers giving a local run's table, also when one of
them dies; a bad manifest refused with one line and nothing written.

The real fits use one small synthetic side view (240x180 px, a 10 cm cucumber preset): every row
is in the same size bucket, so each process compiles the solver once, and the suite's persistent
compilation cache (conftest.JAX_CACHE, ``$WILTFIT_CACHE_DIR``) lets the subprocesses load it
instead of compiling again.
"""

from __future__ import annotations

import csv
import json
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import cli_env, run_cli
from wiltfit.cli import main

REPO = Path(__file__).resolve().parent.parent
TRAIT_COLUMNS = ("tip_drop_cm", "droop_angle_deg", "projected_area_cm2", "projected_area_ratio")
ROW_FILES = ["fit.json", "leaf.glb", "overlay.png", "row.json"]
#: Wall-clock limit of one subprocess run, s (a shared 2-core machine is slow).
LIMIT_S = 600


pytestmark = pytest.mark.usefixtures("suite_cache")  # the suite's compilation cache (conftest)
_env, _run = cli_env, run_cli


def _read_table(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _write_manifest(path: Path, header, rows) -> Path:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def _records(out: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in out.glob("*/row.json")}


def _hidden(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


@pytest.fixture(scope="module")
def leaf(tmp_path_factory):
    """One small synthetic side view (`wiltfit synth`, seed 3, 240x180 px) and its scale; the
    cucumber preset of its length fits it in a few seconds."""
    d = tmp_path_factory.mktemp("synth") / "case"
    assert main(["-q", "synth", "--out", str(d), "--single", "--n", "1", "--seed", "3", "--view", "side", "--size", "240,180"]) == 0
    truth = json.loads((d / "truth.json").read_text())
    return SimpleNamespace(photo=d / "photo.png", px_per_cm=truth["px_per_cm"], length_cm=truth["length_cm"])


def _good_rows(leaf, folder: Path, names) -> list[list]:
    rows = []
    for name in names:
        shutil.copy(leaf.photo, folder / f"{name}.png")
        rows.append([f"{name}.png", "cucumber", leaf.length_cm, leaf.px_per_cm])
    return rows


# ----------------------------------------------------------------------------- bad rows
#: The 20-row manifest: 12 single photos, a leaf photographed three times (its rows out of time
#: order) and five bad rows of different kinds, with the word each one's message must hold.
BAD = {
    "missing": "does not exist",
    "notes": "not a readable image",
    "blank": "no leaf found",
    "bad_scale": "px_per_cm",
    "bad_base": "base",
}
SERIES = {"leafA_t3": "3", "leafA_t1": "1", "leafA_t2": "2"}


@pytest.fixture(scope="module")
def bad_rows_run(leaf, tmp_path_factory):
    """`wiltfit batch` in this process on the 20-row manifest."""
    from PIL import Image

    d = tmp_path_factory.mktemp("badrows")
    header = ["photo", "preset", "length_cm", "px_per_cm", "base", "leaf", "time", "id", "genotype"]
    single = [r + ["", "", "", "", "wt"] for r in _good_rows(leaf, d, [f"plant_{i:02d}" for i in range(1, 13)])]
    series = {n: r + ["", "A", SERIES[n], "", "mut"] for n, r in zip(SERIES, _good_rows(leaf, d, SERIES))}
    (d / "notes.png").write_text("not an image")
    Image.fromarray(np.full((180, 240, 3), 255, np.uint8)).save(d / "blank.png")
    L, px = leaf.length_cm, leaf.px_per_cm
    bad = {
        "missing": ["missing.png", "cucumber", L, px, "", "", "", "", "wt"],
        "notes": ["notes.png", "cucumber", L, px, "", "", "", "", "wt"],
        "blank": ["blank.png", "cucumber", L, px, "", "", "", "", "wt"],
        "bad_scale": ["plant_01.png", "cucumber", L, "12,5", "", "", "", "bad_scale", "wt"],
        "bad_base": ["plant_02.png", "cucumber", L, px, "40", "", "", "bad_base", "wt"],
    }
    rows = (
        single[:4] + [series["leafA_t3"], bad["missing"]] + single[4:6] + [series["leafA_t1"], bad["notes"]]
        + single[6:8] + [bad["blank"], bad["bad_scale"]] + single[8:11] + [series["leafA_t2"], bad["bad_base"]]
        + single[11:]
    )
    ids = [Path(r[0]).stem if not r[7] else r[7] for r in rows]
    assert len(rows) == 20 and len(set(ids)) == 20
    manifest = _write_manifest(d / "manifest.csv", header, rows)
    out = d / "out"
    t0 = time.perf_counter()
    rc = _run(["-q", "batch", str(manifest), "--out", str(out)])
    return SimpleNamespace(rc=rc, out=out, manifest=manifest, ids=ids, seconds=time.perf_counter() - t0)


@pytest.mark.slow
def test_bad_rows_are_recorded_with_one_line_and_the_batch_goes_on(bad_rows_run):
    run = bad_rows_run
    assert run.rc == 3
    table = _read_table(run.out / "traits.csv")
    assert [r["id"] for r in table] == run.ids  # every row once, in manifest order
    by = {r["id"]: r for r in table}
    for rid, word in BAD.items():
        r = by[rid]
        assert r["status"] == "error" and word in r["message"] and "\n" not in r["message"], r
        assert all(r[c] == "" for c in TRAIT_COLUMNS)
        assert sorted(p.name for p in (run.out / rid).iterdir()) == ["row.json"]
    good = [r for r in table if r["id"] not in BAD]
    assert len(good) == 15 and {r["status"] for r in good} <= {"fitted", "not_converged"}
    assert sum(r["status"] == "fitted" for r in good) >= 12
    for r in good:
        assert sorted(p.name for p in (run.out / r["id"]).iterdir()) == ROW_FILES
        fit = json.loads((run.out / r["id"] / "fit.json").read_text())
        for c in TRAIT_COLUMNS:
            assert float(r[c]) == pytest.approx(fit["traits"][c], rel=1e-12)
        assert float(r["iou"]) > 0.5 and float(r["fit_seconds"]) > 0
    assert [r["genotype"] for r in table][:5] == ["wt", "wt", "wt", "wt", "mut"]  # other columns carried
    assert {"leaf", "time", "photo"} <= set(table[0]) and list(table[0])[:3] == ["id", "status", "message"]
    assert _hidden(run.out) == []


@pytest.mark.slow
def test_a_leaf_s_rows_are_fitted_as_a_series_in_time_order(bad_rows_run):
    recs = _records(bad_rows_run.out)
    by_time = sorted(SERIES, key=lambda n: float(SERIES[n]))
    finished = [recs[n]["finished"] for n in by_time]
    assert finished == sorted(finished)  # frame 1, then 2, then 3, whatever the manifest's order
    assert len({recs[n]["series"] for n in SERIES}) == 1 and recs["plant_01"]["series"] is None
    fits = [json.loads((bad_rows_run.out / n / "fit.json").read_text()) for n in by_time]
    assert [f["time"] for f in fits] == ["1", "2", "3"] and {f["leaf"] for f in fits} == {"A"}


@pytest.mark.slow
def test_a_rerun_of_a_finished_batch_fits_nothing(bad_rows_run, monkeypatch):
    import wiltfit.fit

    def no_fit(*a, **k):  # pragma: no cover - the assertion
        raise AssertionError("a row was fitted again")

    monkeypatch.setattr(wiltfit.fit, "fit_photo", no_fit)
    monkeypatch.setattr(wiltfit.fit, "fit_views", no_fit)
    monkeypatch.setattr(wiltfit.fit, "fit_series", no_fit)
    before = {k: v["finished"] for k, v in _records(bad_rows_run.out).items()}
    assert _run(["-q", "batch", str(bad_rows_run.manifest), "--out", str(bad_rows_run.out)]) == 3
    assert {k: v["finished"] for k, v in _records(bad_rows_run.out).items()} == before
    assert [r["id"] for r in _read_table(bad_rows_run.out / "traits.csv")] == bad_rows_run.ids


# ----------------------------------------------------------------------------- plumbing, fit stubbed
def _stub_fit(calls: list):
    """A stand-in for wiltfit.fit.fit_views (what a batch calls on each row's photo, segmented)
    that returns at once (these tests are about records and reruns, not the fit); it keeps the
    scale of every call in ``calls``."""
    from wiltfit.traits import leaf_traits

    def fit_views(views, template, **kw):
        (v,) = views
        calls.append(float(v.camera.px_per_cm))
        converged = True
        traits = leaf_traits(np.asarray(template.mesh.vertices), template)
        mask = np.zeros(v.mask.shape, bool)
        mask[40:60, 30:120] = True
        summary = {"traits": traits.as_dict(), "iou": 0.9, "t": [0.0] * template.n_joints, "converged": converged}
        return SimpleNamespace(
            converged=converged, message="" if converged else "stub: not converged", result="stub", t=None,
            traits=traits, iou=0.9, masks=[mask], target_masks=[mask], boundary_px=1.0, mesh=template.mesh,
            as_dict=lambda: dict(summary),
        )

    return fit_views


@pytest.fixture
def stubbed(monkeypatch, leaf, tmp_path):
    import wiltfit.fit

    calls = []
    monkeypatch.setattr(wiltfit.fit, "fit_views", _stub_fit(calls))
    rows = _good_rows(leaf, tmp_path, ["a", "b", "c"]) + [["gone.png", "cucumber", leaf.length_cm, leaf.px_per_cm]]
    header = ["photo", "preset", "length_cm", "px_per_cm"]
    return SimpleNamespace(calls=calls, rows=rows, header=header, manifest=_write_manifest(tmp_path / "m.csv", header, rows))


def test_a_changed_row_is_fitted_again_and_the_others_are_not(stubbed, tmp_path):
    from wiltfit import fit_manifest

    out = tmp_path / "out"
    df = fit_manifest(stubbed.manifest, out, progress=False)
    assert list(df["id"]) == ["a", "b", "c", "gone"] and list(df["status"]) == ["fitted"] * 3 + ["error"]
    assert len(stubbed.calls) == 3
    stubbed.rows[1][3] = 7.0  # b's scale changes: b alone is fitted again
    _write_manifest(stubbed.manifest, stubbed.header, stubbed.rows)
    df = fit_manifest(stubbed.manifest, out, progress=False)
    assert stubbed.calls == [stubbed.rows[0][3]] * 3 + [7.0]
    assert df.loc[1, "status"] == "fitted" and json.loads((out / "b" / "fit.json").read_text())["px_per_cm"] == 7.0
    # error rows are recorded: not retried, unless asked
    shutil.copy(tmp_path / "a.png", tmp_path / "gone.png")
    assert fit_manifest(stubbed.manifest, out, progress=False).loc[3, "status"] == "error"
    assert len(stubbed.calls) == 4
    df = fit_manifest(stubbed.manifest, out, progress=False, retry_errors=True)
    assert len(stubbed.calls) == 5 and df.loc[3, "status"] == "fitted"
    assert sorted(p.name for p in out.iterdir()) == ["a", "b", "c", "gone", "report.html", "report_files", "traits.csv"]


def test_without_out_the_table_comes_back_and_nothing_is_written(stubbed, tmp_path):
    from wiltfit import fit_manifest

    before = sorted(p.name for p in tmp_path.iterdir())
    df = fit_manifest(stubbed.manifest, progress=False)
    assert list(df.columns[:3]) == ["id", "status", "message"] and len(df) == 4
    assert df["tip_drop_cm"].dtype == float and np.isnan(df.loc[3, "tip_drop_cm"])
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def _table_without_times(path: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "fit_seconds"} for r in _read_table(path)]


def test_rows_fitted_while_the_next_photo_is_read_give_the_same_table(stubbed, tmp_path, monkeypatch):
    from wiltfit import fit_manifest
    from wiltfit.batch import _work

    tables = {}
    for overlap in (False, True):
        monkeypatch.setattr(_work, "OVERLAP", overlap)
        out = tmp_path / f"out_{overlap}"
        fit_manifest(stubbed.manifest, out, progress=False, chunk_size=4)
        tables[overlap] = _table_without_times(out / "traits.csv")
        assert sorted(_records(out)) == ["a", "b", "c", "gone"] and _hidden(out) == []
        for name in "abc":
            assert {p.name for p in (out / name).iterdir()} == {"fit.json", "overlay.png", "leaf.glb", "row.json"}
    assert tables[True] == tables[False] and len(stubbed.calls) == 6


def test_an_interrupt_during_a_fit_leaves_the_rows_before_it_complete(monkeypatch, leaf, tmp_path):
    import wiltfit.fit
    from wiltfit import fit_manifest

    calls = []
    stub = _stub_fit(calls)

    def interrupted(views, template, **kw):
        if len(calls) == 2:  # the third row: Ctrl-C while it is fitted
            raise KeyboardInterrupt
        return stub(views, template, **kw)

    monkeypatch.setattr(wiltfit.fit, "fit_views", interrupted)
    rows = _good_rows(leaf, tmp_path, ["a", "b", "c", "d"])
    manifest = _write_manifest(tmp_path / "m.csv", ["photo", "preset", "length_cm", "px_per_cm"], rows)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        fit_manifest(manifest, out, progress=False, chunk_size=4)
    # the second row's folder was being written while the third was fitted: it is complete
    assert sorted(_records(out)) == ["a", "b"] and _hidden(out) == []
    for name in "ab":
        assert {p.name for p in (out / name).iterdir()} == {"fit.json", "overlay.png", "leaf.glb", "row.json"}
    monkeypatch.setattr(wiltfit.fit, "fit_views", stub)
    df = fit_manifest(manifest, out, progress=False, chunk_size=4)
    assert list(df["status"]) == ["fitted"] * 4 and len(calls) == 4  # c and d only, once each


def test_an_out_folder_of_another_manifest_is_refused(stubbed, tmp_path, capsys):
    out = tmp_path / "out"
    assert _run(["-q", "batch", str(stubbed.manifest), "--out", str(out)]) == 3
    other = _write_manifest(tmp_path / "other.csv", stubbed.header, stubbed.rows[:1])
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    capsys.readouterr()
    rc = _run(["-q", "batch", str(other), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "other.csv" in err and "b, c" in err
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


# ----------------------------------------------------------------------------- a bad manifest
MANIFEST_ERRORS = [
    (None, "no such file"),
    ("", "empty"),
    ("a.png,cucumber,10,12.5\n", "no header"),
    ("photo,preset,length_cm\na.png,cucumber,10\n", "px_per_cm"),
    ("photo,template,template_px_per_cm,preset,length_cm,px_per_cm\na.png,s.png,20,cucumber,10,12\n", "both"),
    ("photo,px_per_cm\na.png,12\n", "neither"),
    ("photo,preset,px_per_cm\na.png,cucumber,12\n", "length_cm"),
    ("photo,template,px_per_cm\na.png,s.png,12\n", "template_px_per_cm"),
    ("photo,preset,length_cm,px_per_cm,id\na.png,cucumber,10,12,x\nb.png,cucumber,10,12,x\n", "twice"),
    ("photo,preset,length_cm,px_per_cm,id\na.png,cucumber,10,12,../x\n", "id"),
    ("photo,preset,length_cm,px_per_cn\na.png,cucumber,10,12\n", "px_per_cm"),
    ("photo,preset,length_cm,px_per_cm,status\na.png,cucumber,10,12,x\n", "status"),
    ("photo,preset,length_cm,px_per_cm\n", "no rows"),
    ("photo;preset;length_cm;px_per_cm\na.png;cucumber;10;12\n", "commas"),
]


@pytest.mark.parametrize("text, word", MANIFEST_ERRORS, ids=[w for _, w in MANIFEST_ERRORS])
def test_a_bad_manifest_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, text, word):
    manifest = tmp_path / "manifest.csv"
    if text is not None:
        manifest.write_text(text)
    before = sorted(p.name for p in tmp_path.iterdir())
    rc = _run(["batch", str(manifest), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err and "\n" not in err and "Traceback" not in err, err
    assert word in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_scheduler_that_cannot_be_reached_exits_2_and_writes_nothing(stubbed, tmp_path, capsys, monkeypatch):
    import wiltfit.batch._run

    monkeypatch.setattr(wiltfit.batch._run, "CONNECT_TIMEOUT", "1s")
    rc = _run(["-q", "batch", str(stubbed.manifest), "--out", str(tmp_path / "out"), "--scheduler", f"tcp://127.0.0.1:{_free_port()}"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "scheduler" in err, err
    assert not (tmp_path / "out").exists() and stubbed.calls == []


# ----------------------------------------------------------------------------- a killed batch resumed
def _wait_for(predicate, timeout: float, what: str, proc=None):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the process ended (status {proc.returncode}) before {what}")
        time.sleep(0.2)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


@pytest.mark.slow
def test_a_killed_batch_resumes_without_fitting_a_row_twice(leaf, tmp_path, cache_dir):
    names = [f"r{i}" for i in range(1, 7)]
    manifest = _write_manifest(tmp_path / "m.csv", ["photo", "preset", "length_cm", "px_per_cm"], _good_rows(leaf, tmp_path, names))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "wiltfit", "-q", "batch", str(manifest), "--out", str(out)]
    first = subprocess.Popen(cmd, env=_env(cache_dir), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: len(list(out.glob("*/row.json"))) >= 2, LIMIT_S, "two rows done", first)
        first.send_signal(signal.SIGKILL)  # no chance to tidy up
    finally:
        first.kill()
        first.wait()
    done = _records(out)
    assert 2 <= len(done) < len(names), "the batch finished before it could be killed"
    for rid in done:  # a row's folder is complete or absent, never half
        assert sorted(p.name for p in (out / rid).iterdir()) == ROW_FILES
    assert {r["worker"].rsplit(":", 1)[1] for r in done.values()} == {str(first.pid)}

    second = subprocess.run(cmd, env=_env(cache_dir), capture_output=True, text=True, timeout=LIMIT_S)
    assert second.returncode in (0, 3), second.stderr[-2000:]
    table = _read_table(out / "traits.csv")
    assert [r["id"] for r in table] == names and {r["status"] for r in table} <= {"fitted", "not_converged"}
    after = _records(out)
    for rid, rec in done.items():  # rows done before the kill were not fitted again
        assert after[rid] == rec
    later = {rid: rec for rid, rec in after.items() if rid not in done}
    assert len(later) == len(names) - len(done)
    assert len({rec["worker"] for rec in later.values()}) == 1 and str(first.pid) not in {r["worker"].rsplit(":", 1)[1] for r in later.values()}
    assert _hidden(out) == []  # what the killed run left half-written is gone
    assert sorted(p.name for p in out.iterdir()) == sorted(names + ["report.html", "report_files", "traits.csv"])


# ----------------------------------------------------------------------------- Dask
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory, cache_dir):
    """A real `dask scheduler` and two `dask worker` processes (one thread each, no nanny, so
    that killing one kills the worker itself) on 127.0.0.1."""
    logs = tmp_path_factory.mktemp("dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = _env(cache_dir)
    procs = []

    def start(name, args):
        fh = open(logs / f"{name}.log", "w")
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", *args], env=env, stdout=fh, stderr=subprocess.STDOUT))
        fh.close()
        return procs[-1]

    try:
        start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"])
        workers = [
            start(f"worker{k}", ["worker", address, "--nthreads", "1", "--nworkers", "1", "--no-nanny", "--no-dashboard", "--name", f"w{k}"])
            for k in range(2)
        ]
        _wait_for(lambda: (logs / "scheduler.log").read_text().count("Register worker") >= 2, 120, "two workers to register")
        yield SimpleNamespace(address=address, workers=workers, logs=logs)
    finally:
        for p in procs[::-1]:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 10
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:  # a worker still trying to say goodbye
                p.kill()
                p.wait()


def _traits_agree(a: dict, b: dict) -> None:
    assert a["status"] == b["status"], (a, b)
    for c in (*TRAIT_COLUMNS, "iou", "boundary_px"):
        if a[c] == "" or b[c] == "":
            assert a[c] == b[c] == "", (c, a, b)
        else:
            assert float(a[c]) == pytest.approx(float(b[c]), rel=1e-6, abs=1e-9), (c, a, b)


@pytest.mark.slow
def test_dask_workers_give_the_local_run_s_table(dask_cluster, bad_rows_run, tmp_path, cache_dir):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "wiltfit", "-q", "batch", str(bad_rows_run.manifest), "--out", str(out), "--scheduler", dask_cluster.address]
    r = subprocess.run(cmd, env=_env(cache_dir), capture_output=True, text=True, timeout=LIMIT_S)
    assert r.returncode == bad_rows_run.rc == 3, r.stderr[-2000:]
    local, remote = _read_table(bad_rows_run.out / "traits.csv"), _read_table(out / "traits.csv")
    assert [x["id"] for x in remote] == [x["id"] for x in local]
    for a, b in zip(local, remote):
        _traits_agree(a, b)
        if a["status"] == "error":
            assert a["message"] == b["message"]
    workers = {rec["worker"] for rid, rec in _records(out).items() if rid not in BAD}
    assert len(workers) == 2  # both workers fitted rows
    assert _hidden(out) == []


@pytest.mark.slow
def test_a_killed_worker_s_rows_are_fitted_elsewhere_exactly_once(dask_cluster, bad_rows_run, leaf, tmp_path, cache_dir):
    names = [f"k{i:02d}" for i in range(1, 13)]
    manifest = _write_manifest(tmp_path / "m.csv", ["photo", "preset", "length_cm", "px_per_cm"], _good_rows(leaf, tmp_path, names))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "wiltfit", "-q", "batch", str(manifest), "--out", str(out),
           "--scheduler", dask_cluster.address, "--chunk-size", "3"]
    batch = subprocess.Popen(cmd, env=_env(cache_dir), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    pids = {str(w.pid): w for w in dask_cluster.workers}
    try:
        first = _wait_for(lambda: _records(out), LIMIT_S, "a row done", batch)
        victim = pids[next(iter(first.values()))["worker"].rsplit(":", 1)[1]]
        victim.send_signal(signal.SIGKILL)  # mid-chunk: its chunk has rows left
        victim.wait()
        done = _records(out)
        _, err = batch.communicate(timeout=LIMIT_S)
    finally:
        if batch.poll() is None:
            batch.kill()
            batch.wait()
    assert batch.returncode in (0, 3), err[-2000:]
    table = _read_table(out / "traits.csv")
    assert [r["id"] for r in table] == names
    assert {r["status"] for r in table} <= {"fitted", "not_converged"}  # the lost chunk was retried
    after = _records(out)
    assert sorted(after) == names
    for rid, rec in done.items():  # done before the kill: not fitted again
        assert after[rid] == rec
    survivor = {str(w.pid) for w in dask_cluster.workers if w is not victim}
    assert {r["worker"].rsplit(":", 1)[1] for rid, r in after.items() if rid not in done} <= survivor
    assert _hidden(out) == []
    ref = {r["id"]: r for r in _read_table(bad_rows_run.out / "traits.csv")}["plant_01"]  # the same photo, fitted locally
    for r in table:
        _traits_agree(r, ref)


def test_a_batch_builds_each_template_once_however_many_it_has(monkeypatch):
    """A batch builds each row's template to find its size bucket, and again to fit it. With
    the compilation cache off there is no template cache on disk, and only the last 16 built
    were kept: a batch of 100 templates built most of them twice (0.6-0.9 s a scan). They are
    now kept pickled as well, up to a size."""
    import numpy as np

    from wiltfit import _cache
    from wiltfit.batch import _work
    from wiltfit.batch._manifest import TemplateSpec

    builds = []
    real = _cache.cached_template

    def counting(**kw):
        builds.append(kw["length_cm"])
        return real(**kw)

    monkeypatch.setattr(_cache, "cached_template", counting)
    monkeypatch.setattr(_work, "_TEMPLATE_CACHE", 1)
    monkeypatch.setattr(_work, "_TEMPLATES", type(_work._TEMPLATES)())
    monkeypatch.setattr(_work, "_PICKLED", type(_work._PICKLED)())
    specs = [TemplateSpec("preset", "cucumber", float(L)) for L in (6, 7, 8)]
    first = [_work._template(s) for s in specs]  # as for the buckets
    again = [_work._template(s) for s in specs]  # as for the fits
    assert builds == [6.0, 7.0, 8.0]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
    # beyond the size kept, the oldest are built again
    monkeypatch.setattr(_work, "_TEMPLATE_BYTES_MAX", 1)
    _work._template(TemplateSpec("preset", "cucumber", 9.0))
    _work._template(specs[0])
    assert builds == [6.0, 7.0, 8.0, 9.0, 6.0]
