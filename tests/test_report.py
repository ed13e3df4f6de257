"""The batch report: ``wiltfit.write_report`` / ``wiltfit report DIR`` on a realistic 12-row batch
folder (9 fits with overlays and fit.json, 2 of them not converged, and 3 errors), checked as
files and, with headless Chromium, as a page: it loads without script errors, shows every row,
sorts and filters, and draws something.

The batch folder is made here, in the layout ``wiltfit batch`` writes, with real PNG overlays.
Chromium is looked up on PATH; without it the browser tests are skipped, unless
``WILTFIT_REQUIRE_CHROMIUM=1`` (CI sets it), which fails them.
"""

from __future__ import annotations

import csv
import html.parser
import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

import wiltfit
from wiltfit.cli import main

COLUMNS = [
    "id", "status", "message", "photo", "tip_drop_cm", "droop_angle_deg", "projected_area_cm2",
    "projected_area_ratio", "iou", "boundary_px", "fit_seconds", "leaf", "time",
]
ERRORS = {"A_t2": "photo not found: photos/A_t2.jpg", "B_t1": "no leaf found in the photo",
          "C_t3": "the silhouette touches the image border"}
NOT_CONVERGED = {"B_t3": "outline 4.6 px from the photo's, tolerance 3.0 px",
                 "C_t0": "ambiguous: another start explains the photo with a droop 11 deg apart"}


# ----------------------------------------------------------------------------- a batch folder
def _overlay(path: Path, seed: int) -> None:
    """A 1500x500 px figure like wiltfit's overlays: photo + outline, silhouette, 3D leaf."""
    from matplotlib.figure import Figure

    rng = np.random.default_rng(seed)
    fig = Figure(figsize=(15, 5), dpi=100)
    theta = np.linspace(0, 2 * np.pi, 100)
    droop = rng.uniform(0.2, 1.2)
    for k in range(3):
        ax = fig.add_subplot(1, 3, k + 1)
        x, y = 40 + 30 * np.cos(theta), 30 + 12 * np.sin(theta) + droop * 8 * np.cos(theta) ** 2
        if k == 0:
            ax.imshow(rng.integers(90, 200, (60, 80, 3)).astype(np.uint8))
        else:
            ax.fill(x, y, color="0.8" if k == 1 else "#7ac27a")
        ax.plot(x, y + rng.normal(0, 0.5, x.shape), color="#ff3b30")
        ax.set_title(["photo + fitted outline", "silhouette vs fit", "fitted leaf"][k])
    fig.savefig(path)


def make_batch(folder: Path, *, columns=COLUMNS, overlays=True) -> list[dict]:
    """A 12-row batch folder (3 leaves x 4 times) in ``wiltfit batch``'s layout; returns the rows
    as written to traits.csv."""
    rng = np.random.default_rng(7)
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for k, (leaf, time) in enumerate((leaf, time) for leaf in "ABC" for time in range(4)):
        rid = f"{leaf}_t{time}"
        status = "error" if rid in ERRORS else "not_converged" if rid in NOT_CONVERGED else "fitted"
        row = {"id": rid, "status": status, "message": ERRORS.get(rid) or NOT_CONVERGED.get(rid, ""),
               "photo": f"photos/{rid}.jpg", "leaf": leaf, "time": str(time)}
        if status != "error":
            droop = float(rng.uniform(5, 60))
            boundary = float(rng.uniform(0.8, 2.8)) if status == "fitted" else float(rng.uniform(3.5, 6))
            row.update(tip_drop_cm=f"{12 * np.sin(np.radians(droop)):.4f}", droop_angle_deg=f"{droop:.3f}",
                       projected_area_cm2=f"{rng.uniform(40, 90):.4f}", projected_area_ratio=f"{rng.uniform(0.5, 0.98):.4f}",
                       iou=f"{rng.uniform(0.85, 0.99):.4f}", boundary_px=f"{boundary:.2f}",
                       fit_seconds=f"{rng.uniform(2, 8):.2f}")
            d = folder / rid
            d.mkdir()
            quality = {"boundary_px": boundary, "tolerance_px": 3.0, "thickness_px": 14.2,
                       "iou": float(row["iou"])}
            (d / "fit.json").write_text(json.dumps({
                "traits": {"tip_drop_cm": float(row["tip_drop_cm"]), "droop_angle_deg": droop},
                "converged": status == "fitted", "quality": quality, "t": [0.0, 0.1, 0.2]}))
            if overlays:
                _overlay(d / "overlay.png", k)
            (d / "leaf.glb").write_bytes(b"glTF")
        rows.append(row)
    with open(folder / "traits.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, restval="", extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return rows


@pytest.fixture(scope="module")
def _batch_master(tmp_path_factory):
    folder = tmp_path_factory.mktemp("batch") / "run"
    rows = make_batch(folder)
    return folder, rows


@pytest.fixture
def batch(_batch_master, tmp_path):
    """A fresh copy of the 12-row batch folder and its rows."""
    src, rows = _batch_master
    dst = tmp_path / "run"
    shutil.copytree(src, dst)
    return dst, rows


def page_data(report: Path) -> dict:
    """The JSON the page embeds, rows as dicts."""
    text = report.read_text(encoding="utf-8")
    m = re.search(r'<script type="application/json" id="report-data">(.*?)</script>', text, re.S)
    data = json.loads(m.group(1))
    data["rows"] = [dict(zip(data["fields"], r)) for r in data["rows"]]
    return data


# ----------------------------------------------------------------------------- files
def test_report_holds_every_row_of_traits_csv_in_order(batch):
    folder, rows = batch
    out = wiltfit.write_report(folder)
    assert out == folder / "report.html"
    got = page_data(out)["rows"]
    assert [r["id"] for r in got] == [r["id"] for r in rows]
    assert [r["status"] for r in got] == [r["status"] for r in rows]
    for g, r in zip(got, rows):
        if r["status"] == "error":
            assert g["message"] == r["message"] and g["droop_angle_deg"] is None and g["thumb"] is None
        else:
            assert g["droop_angle_deg"] == pytest.approx(float(r["droop_angle_deg"]))
            assert g["boundary_px"] == pytest.approx(float(r["boundary_px"]))
            assert g["tolerance_px"] == 3.0  # from fit.json's quality
            assert g["thumb"] and g["overlay"] == f"{r['id']}/overlay.png"


def test_page_is_self_contained_with_relative_paths_that_exist(batch, tmp_path):
    folder, _ = batch
    wiltfit.write_report(folder)
    moved = tmp_path / "elsewhere" / "copy"
    shutil.copytree(folder, moved)
    shutil.rmtree(folder)
    text = (moved / "report.html").read_text(encoding="utf-8")
    assert "http://" not in text and "https://" not in text
    assert not re.search(r'<(link|script)[^>]+(href|src)=', text), "CSS and JS must be inline"
    static = re.findall(r'(?:src|href)="([^"]+)"', text)
    data = page_data(moved / "report.html")
    dynamic = [r[k] for r in data["rows"] for k in ("thumb", "overlay", "fit_json", "glb") if r[k]]
    assert len(static) >= 2 and len(dynamic) == 9 * 4
    for ref in static + dynamic:
        assert not ref.startswith(("/", "file:")), ref
        assert (moved / ref).is_file(), ref


def test_histograms_and_series_figures_are_pngs(batch):
    from PIL import Image

    folder, _ = batch
    wiltfit.write_report(folder)
    for name in ("histograms.png", "series.png"):
        with Image.open(folder / "report_files" / name) as im:
            assert im.format == "PNG" and im.width >= 800
            assert np.asarray(im.convert("L")).std() > 5


def test_thumbnails_are_small_jpegs_made_once_and_remade_when_the_overlay_changes(batch):
    from PIL import Image

    folder, rows = batch
    wiltfit.write_report(folder)
    thumbs = sorted((folder / "report_files" / "thumbs").glob("*.jpg"))
    assert len(thumbs) == 9
    for p in thumbs:
        with Image.open(p) as im:
            assert im.format == "JPEG" and im.width == 320 and 90 <= im.height <= 120
        assert p.stat().st_size < 40_000
    before = {p.name: p.stat().st_mtime_ns for p in thumbs}
    wiltfit.write_report(folder)
    assert {p.name: p.stat().st_mtime_ns for p in thumbs} == before

    overlay = folder / "A_t0" / "overlay.png"
    t = (folder / "report_files" / "thumbs" / "A_t0.jpg").stat().st_mtime + 10
    os.utime(overlay, (t, t))
    wiltfit.write_report(folder)
    after = {p.name: p.stat().st_mtime_ns for p in thumbs}
    assert [n for n in after if after[n] != before[n]] == ["A_t0.jpg"]

    wiltfit.write_report(folder, thumbnail_width=200)  # another width: every one remade
    for p in thumbs:
        with Image.open(p) as im:
            assert im.width == 200


def test_report_copes_with_missing_columns_overlays_fit_json_and_nan_cells(tmp_path, caplog):
    folder = tmp_path / "run"
    rows = make_batch(folder, columns=["id", "status", "tip_drop_cm", "droop_angle_deg"], overlays=False)
    from matplotlib.figure import Figure

    Figure(figsize=(3, 1)).savefig(folder / "A_t0" / "overlay.png")
    (folder / "A_t1" / "overlay.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    (folder / "A_t3" / "fit.json").unlink()
    (folder / "B_t0" / "fit.json").write_text("{not json")
    text = (folder / "traits.csv").read_text().replace(rows[4]["droop_angle_deg"][:6], "nan", 1)
    (folder / "traits.csv").write_text(text)

    got = page_data(wiltfit.write_report(folder))
    assert got["optional"] == []
    by_id = {r["id"]: r for r in got["rows"]}
    assert len(by_id) == 12
    assert by_id["A_t0"]["thumb"] and by_id["A_t0"]["thumb_w"] == 300  # narrower than 320: kept
    assert by_id["A_t1"]["thumb"] is None and by_id["A_t1"]["overlay"]  # unreadable: link only
    assert by_id["A_t3"]["tolerance_px"] is None and by_id["A_t3"]["fit_json"] is None
    assert by_id["B_t0"]["tolerance_px"] is None
    assert by_id["B_t0"]["droop_angle_deg"] is None
    assert not (folder / "report_files" / "series.png").exists()
    assert any("A_t1" in r.message and "no thumbnail" in r.message for r in caplog.records)
    assert any("B_t0" in r.message for r in caplog.records)


def test_odd_ids_and_messages_get_distinct_thumbnails_and_working_links(tmp_path):
    import urllib.parse

    from matplotlib.figure import Figure

    folder = tmp_path / "run"
    folder.mkdir()
    ids = ["leaf #1", "Leaf_1", "leaf_1", "blad ø 100%"]
    for k, rid in enumerate(ids):
        (folder / rid).mkdir()
        fig = Figure(figsize=(6, 2))
        fig.add_subplot().plot([0, 1], [k, 0])
        fig.savefig(folder / rid / "overlay.png")
    evil = "</script><script>document.title='x'</script> & <b>"
    with open(folder / "traits.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "status", "message"])
        w.writerows([[rid, "fitted", ""] for rid in ids] + [["../up", "error", evil]])
    out = wiltfit.write_report(folder)
    assert "</script><script>document.title" not in out.read_text(encoding="utf-8")
    rows = page_data(out)["rows"]
    assert [r["id"] for r in rows] == ids + ["../up"] and rows[-1]["message"] == evil
    thumbs = [r["thumb"] for r in rows[:4]]
    assert len({t.lower() for t in thumbs}) == 4
    for r in rows[:4]:
        for ref in (r["thumb"], r["overlay"]):
            assert (folder / urllib.parse.unquote(ref)).is_file(), ref
    assert rows[-1]["overlay"] is None


def test_series_figure_caps_the_leaves_drawn(tmp_path, monkeypatch):
    import wiltfit.report as report

    folder = tmp_path / "run"
    folder.mkdir()
    rng = np.random.default_rng(0)
    lines = ["id,status,leaf,time,tip_drop_cm,droop_angle_deg,projected_area_ratio"]
    for leaf in range(60):
        for t in range(3):
            lines.append(f"L{leaf}_{t},fitted,L{leaf},2024-05-0{t + 1}T10:00,{rng.uniform(0, 5):.3f},"
                         f"{rng.uniform(0, 60):.2f},{rng.uniform(0.4, 1):.3f}")
    (folder / "traits.csv").write_text("\n".join(lines) + "\n")
    drawn = []
    real_plot = report._series

    def spy(rows, path):
        drawn.append(len({r.text["leaf"] for r in rows}))
        return real_plot(rows, path)

    monkeypatch.setattr(report, "_series", spy)
    monkeypatch.setattr(report, "MAX_SERIES_LEAVES", 12)
    wiltfit.write_report(folder)
    assert drawn == [60] and (folder / "report_files" / "series.png").is_file()


def test_a_failed_rebuild_leaves_the_previous_report(batch, monkeypatch):
    import wiltfit.report as report

    folder, _ = batch
    out = wiltfit.write_report(folder)
    before = out.read_bytes()

    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(report, "_page", broken)
    with pytest.raises(RuntimeError):
        wiltfit.write_report(folder)
    assert out.read_bytes() == before
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]


def test_wiltfit_report_rebuilds_the_same_rows_from_the_folder_alone(batch, caplog):
    folder, _ = batch
    first = page_data(wiltfit.write_report(folder))
    (folder / "report.html").unlink()
    shutil.rmtree(folder / "report_files")
    caplog.set_level("INFO", logger="wiltfit")
    assert main(["report", str(folder)]) == 0
    assert "12 rows (7 fitted, 2 not converged, 3 error)" in caplog.text
    again = page_data(folder / "report.html")
    assert again["rows"] == first["rows"]
    assert len(list((folder / "report_files" / "thumbs").glob("*.jpg"))) == 9


@pytest.mark.parametrize(
    "traits, words",
    [
        (None, "holds no traits.csv"),
        ("", "empty"),
        ("id,message\na,\n", "no 'status' column"),
        ("id,status\na,done\n", "line 2: status 'done'"),
        ("id,status,droop_angle_deg\na,fitted,steep\n", "droop_angle_deg = 'steep' is not a number"),
        ("id,status\na,fitted,extra\n", "line 2: 3 cells where the header has 2"),
        ("id,status,id\na,fitted,b\n", "names column 'id' twice"),
        (b"id,status\n\xff\xfe,fitted\n", "not UTF-8"),
    ],
)
def test_wiltfit_report_bad_folder_exits_2_with_one_line(tmp_path, capsys, traits, words):
    folder = tmp_path / "run"
    folder.mkdir()
    if isinstance(traits, str):
        (folder / "traits.csv").write_text(traits)
    elif isinstance(traits, bytes):
        (folder / "traits.csv").write_bytes(traits)
    assert main(["report", str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wiltfit report: error:") and words in err, err
    assert "Traceback" not in err
    assert sorted(p.name for p in folder.iterdir()) == ([] if traits is None else ["traits.csv"])


def test_wiltfit_report_missing_folder_and_bad_width_exit_2(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "traits.csv").write_text("id,status\n")
    assert main(["report", str(tmp_path), "--thumbnail-width", "0"]) == 2
    assert "thumbnail_width" in capsys.readouterr().err
    with pytest.raises(wiltfit.WiltfitError, match="thumbnail_width"):
        wiltfit.write_report(tmp_path, thumbnail_width=12.5)


# ----------------------------------------------------------------------------- in a browser
class _Dom(html.parser.HTMLParser):
    """What the tests read from a dumped DOM: body attributes, the table's rows and #errors."""

    def __init__(self, text: str):
        super().__init__(convert_charrefs=True)
        self.body: dict = {}
        self.rows: list[dict] = []
        self.errors = None
        self._in_errors = self._in_tbody = False
        self._cell = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "body":
            self.body = a
        elif tag == "pre" and a.get("id") == "errors":
            self.errors = {"hidden": "hidden" in a, "text": ""}
            self._in_errors = True
        elif tag == "tbody" and a.get("id") == "rows":
            self._in_tbody = True
        elif tag == "tr" and self._in_tbody:
            self.rows.append({"id": a["data-id"], "status": a["data-status"], "cells": {}, "imgs": []})
        elif tag == "td" and self._in_tbody:
            self._cell = {"value": a.get("data-value"), "text": ""}
            self.rows[-1]["cells"][a["data-key"]] = self._cell
        elif tag == "img" and self._in_tbody:
            self.rows[-1]["imgs"].append(a.get("src"))

    def handle_endtag(self, tag):
        if tag == "pre":
            self._in_errors = False
        elif tag == "tbody":
            self._in_tbody = False
        elif tag == "td":
            self._cell = None

    def handle_data(self, data):
        if self._in_errors:
            self.errors["text"] += data
        elif self._cell is not None:
            self._cell["text"] += data


def _chromium_path():
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        if path := shutil.which(name):
            return path
    return None


class Chromium:
    """Headless Chromium, one fresh profile per page load."""

    def __init__(self, exe: str):
        self.exe = exe

    def _run(self, url: str, *extra: str) -> subprocess.CompletedProcess:
        with tempfile.TemporaryDirectory(prefix="wiltfit-chromium-") as profile:
            cmd = [self.exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-extensions",
                   "--no-first-run", "--no-default-browser-check", f"--user-data-dir={profile}",
                   "--enable-logging=stderr", "--v=0", "--virtual-time-budget=5000", *extra, url]
            return subprocess.run(cmd, capture_output=True, text=True, timeout=120)

    @staticmethod
    def console(stderr: str) -> list[str]:
        """Chromium's log lines of the page's console messages (the page itself logs none)."""
        return [ln for ln in stderr.splitlines() if re.search(r":CONSOLE[:(]", ln)]

    def load(self, page: Path, hash: str = "") -> tuple[_Dom, list[str]]:
        r = self._run(page.resolve().as_uri() + (f"#{hash}" if hash else ""), "--dump-dom")
        assert r.returncode == 0, r.stderr[-2000:]
        return _Dom(r.stdout), self.console(r.stderr)

    def screenshot(self, page: Path, png: Path, size=(1280, 900)) -> list[str]:
        r = self._run(page.resolve().as_uri(), f"--screenshot={png}", f"--window-size={size[0]},{size[1]}",
                      "--hide-scrollbars")
        assert r.returncode == 0 and png.is_file(), r.stderr[-2000:]
        return self.console(r.stderr)


@pytest.fixture(scope="session")
def chromium():
    exe = _chromium_path()
    if exe is None:
        reason = "the report's browser tests need chromium, not found on PATH (apt-get install chromium)"
        if os.environ.get("WILTFIT_REQUIRE_CHROMIUM") == "1":
            pytest.fail(reason + " (WILTFIT_REQUIRE_CHROMIUM=1)")
        pytest.skip(reason)
    return Chromium(exe)


@pytest.fixture(scope="module")
def report(_batch_master, tmp_path_factory):
    """The report of the 12-row batch, copied to another folder after it was written (it must
    work wherever the folder goes)."""
    src, rows = _batch_master
    built = tmp_path_factory.mktemp("built") / "run"
    shutil.copytree(src, built)
    wiltfit.write_report(built)
    moved = tmp_path_factory.mktemp("moved") / "copy of run"
    shutil.copytree(built, moved)
    shutil.rmtree(built)
    return moved / "report.html", rows


def _inject(page: Path, script: str, tmp_name: str = "report-test.html") -> Path:
    """A copy of the page beside it with ``script`` run after the page's own."""
    out = page.with_name(tmp_name)
    out.write_text(page.read_text(encoding="utf-8").replace("</body>", f"<script>{script}</script></body>"),
                   encoding="utf-8")
    return out


def _values(dom: _Dom, key: str) -> list:
    return [None if r["cells"][key]["value"] is None else float(r["cells"][key]["value"]) for r in dom.rows]


def test_page_loads_without_script_errors_and_shows_every_row_flagged_first(chromium, report):
    page, rows = report
    dom, console = chromium.load(page)
    assert console == []
    assert dom.errors == {"hidden": True, "text": ""}
    assert dom.body["data-rendered"] == "1" and dom.body["data-shown"] == "12"
    flagged = [r["id"] for r in rows if r["status"] == "error"] + [r["id"] for r in rows if r["status"] == "not_converged"]
    assert [r["id"] for r in dom.rows] == flagged + [r["id"] for r in rows if r["status"] == "fitted"]
    shown = {r["id"]: r for r in dom.rows}
    for r in rows:
        got = shown[r["id"]]
        assert got["status"] == r["status"]
        if r["status"] == "error":
            assert got["cells"]["message"]["text"] == r["message"] and got["imgs"] == []
            assert got["cells"]["droop_angle_deg"]["text"] == ""
        else:
            assert got["cells"]["quality"]["text"] == f"{float(r['boundary_px']):.1f} / 3.0 px"
            assert got["cells"]["droop_angle_deg"]["text"] == f"{float(r['droop_angle_deg']):.1f}"
            assert len(got["imgs"]) == 1 and (page.parent / got["imgs"][0]).is_file()
    assert shown["B_t3"]["cells"]["message"]["text"] == NOT_CONVERGED["B_t3"]


def test_the_error_checks_catch_a_deliberate_script_error(chromium, report):
    page, _ = report
    dom, console = chromium.load(_inject(page, "null.deliberate();", "report-broken.html"))
    assert not dom.errors["hidden"] and "deliberate" in dom.errors["text"]
    assert any("Uncaught" in ln and "deliberate" in ln for ln in console), console


@pytest.mark.parametrize("direction", ["asc", "desc"])
def test_sorting_by_droop_angle_puts_rows_in_order_and_empty_cells_last(chromium, report, direction):
    page, rows = report
    dom, console = chromium.load(page, f"sort=droop_angle_deg&dir={direction}")
    assert console == [] and dom.errors["text"] == ""
    values = _values(dom, "droop_angle_deg")
    assert len(values) == 12 and values[9:] == [None] * 3
    want = sorted(float(r["droop_angle_deg"]) for r in rows if r["status"] != "error")
    assert values[:9] == pytest.approx(want if direction == "asc" else want[::-1])
    assert [r["status"] for r in dom.rows[9:]] == ["error"] * 3


def test_filtering_to_error_shows_exactly_the_failed_rows(chromium, report):
    page, rows = report
    dom, console = chromium.load(page, "filter=error")
    assert console == [] and dom.errors["text"] == ""
    assert [r["id"] for r in dom.rows] == [r["id"] for r in rows if r["status"] == "error"]
    assert [r["cells"]["message"]["text"] for r in dom.rows] == list(ERRORS.values())
    dom, _ = chromium.load(page, "filter=flagged&sort=id&dir=desc")
    assert [r["id"] for r in dom.rows] == sorted({*ERRORS, *NOT_CONVERGED}, reverse=True)


def test_clicking_headers_and_status_chips_sorts_and_filters(chromium, report):
    page, rows = report
    clicks = (
        "var th = document.querySelector('th[data-key=\"tip_drop_cm\"]'); th.click(); th.click();"
        "document.querySelector('.chip[data-filter=\"fitted\"]').click();"
    )
    dom, console = chromium.load(_inject(page, clicks, "report-clicked.html"))
    assert console == [] and dom.errors["text"] == ""
    assert dom.body["data-rendered"] == "4"
    values = _values(dom, "tip_drop_cm")
    assert values == sorted(float(r["tip_drop_cm"]) for r in rows if r["status"] == "fitted")[::-1]
    assert {r["status"] for r in dom.rows} == {"fitted"}


def test_screenshot_of_the_page_is_not_blank(chromium, report, tmp_path):
    from PIL import Image

    page, _ = report
    png = tmp_path / "report.png"
    assert chromium.screenshot(page, png) == []
    with Image.open(png) as im:
        assert im.size == (1280, 900)
        grey = np.asarray(im.convert("L"), dtype=float)
    assert grey.std() > 20
    assert (grey < 128).mean() > 0.01  # text and figures, not a white page
