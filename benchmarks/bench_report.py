"""Benchmark: the batch report of a 10,000-row batch folder.

Builds a synthetic batch folder in ``wiltfit batch``'s layout (traits.csv with leaf and time
columns: 1,000 leaves x 10 times; about 85 % fitted, 10 % not converged, 5 % errors; per row
``fit.json``, ``leaf.glb`` and a 1500x500 px ``overlay.png``, hard links to a few distinct
matplotlib figures so that building the folder is cheap while every thumbnail is still decoded
and encoded on its own), then times, in one process on this machine:

* ``write_report`` cold (every thumbnail made) and warm (every thumbnail up to date);
* headless Chromium opening the page from disk until the table's first render: the page's own
  ``data-first-render-at-ms`` (navigation start to rendered table, from ``performance.now()``)
  and the wall time of the whole ``chromium --dump-dom`` process, beside the same process on an
  empty page (the browser's start-up, which a person opening the report does not pay again);
* the same with the view set by the URL hash (sorted by droop angle, flagged rows only, 1,000
  rows a page), and the duration of the render itself (``data-render-ms``).

Run: ``.venv/bin/python benchmarks/bench_report.py [--rows 10000] [--keep DIR]``
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

import wiltfit


def overlay_png(path: Path, seed: int) -> None:
    from matplotlib.figure import Figure

    rng = np.random.default_rng(seed)
    fig = Figure(figsize=(15, 5), dpi=100)
    theta = np.linspace(0, 2 * np.pi, 120)
    for k in range(3):
        ax = fig.add_subplot(1, 3, k + 1)
        x = 40 + 30 * np.cos(theta)
        y = 30 + 12 * np.sin(theta) + rng.uniform(2, 10) * np.cos(theta) ** 2
        if k == 0:
            ax.imshow(rng.integers(90, 200, (60, 80, 3)).astype(np.uint8))
        else:
            ax.fill(x, y, color="0.8" if k == 1 else "#7ac27a")
        ax.plot(x, y, color="#ff3b30")
    fig.suptitle(f"outline within {rng.uniform(1, 4):.1f} px   tip drop {rng.uniform(0, 8):.2f} cm")
    fig.savefig(path)


def make_batch(folder: Path, n: int, distinct: int = 16) -> None:
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    sources = folder / ".sources"
    sources.mkdir()
    for k in range(distinct):
        overlay_png(sources / f"{k}.png", k)
    cols = ["id", "status", "message", "photo", "tip_drop_cm", "droop_angle_deg", "projected_area_cm2",
            "projected_area_ratio", "iou", "boundary_px", "fit_seconds", "leaf", "time"]
    lines = []
    for i in range(n):
        leaf, t = divmod(i, 10)
        rid = f"leaf{leaf:04d}_t{t:02d}"
        u = rng.random()
        status = "error" if u < 0.05 else "not_converged" if u < 0.15 else "fitted"
        if status == "error":
            lines.append([rid, "error", "no leaf found in the photo", f"photos/{rid}.jpg", *[""] * 7, f"leaf{leaf:04d}", t])
            continue
        droop = min(80.0, 3.0 * t + rng.normal(5, 3))
        boundary = rng.uniform(0.8, 2.9) if status == "fitted" else rng.uniform(3.1, 7)
        msg = "" if status == "fitted" else f"outline {boundary:.1f} px from the photo's, tolerance 3.0 px"
        lines.append([
            rid, status, msg, f"photos/{rid}.jpg", f"{12 * np.sin(np.radians(droop)):.4f}", f"{droop:.3f}",
            f"{rng.uniform(40, 90):.4f}", f"{np.cos(np.radians(droop)):.4f}", f"{rng.uniform(0.85, 0.99):.4f}",
            f"{boundary:.2f}", f"{rng.uniform(2, 8):.2f}", f"leaf{leaf:04d}", t,
        ])
        d = folder / rid
        d.mkdir()
        (d / "fit.json").write_text(json.dumps({
            "converged": status == "fitted",
            "quality": {"boundary_px": boundary, "tolerance_px": 3.0, "thickness_px": 14.0, "iou": 0.9},
        }))
        (d / "leaf.glb").write_bytes(b"glTF")
        try:
            os.link(sources / f"{i % distinct}.png", d / "overlay.png")
        except OSError:
            shutil.copyfile(sources / f"{i % distinct}.png", d / "overlay.png")
    with open(folder / "traits.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        w.writerows(lines)


def chromium_load(exe: str, url: str) -> tuple[float, dict]:
    """Wall seconds of ``chromium --dump-dom url`` and the <body> attributes it ended with."""
    with tempfile.TemporaryDirectory(prefix="wiltfit-bench-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-extensions", "--no-first-run",
               f"--user-data-dir={profile}", "--dump-dom", url]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-1000:])
    m = re.search(r"<body([^>]*)>", r.stdout)
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', m.group(1))) if m else {}
    return wall, attrs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=10_000, help="rows of traits.csv")
    ap.add_argument("--keep", metavar="DIR", help="build the batch folder here and keep it")
    ap.add_argument("--loads", type=int, default=3, help="Chromium loads per view (the median is printed)")
    args = ap.parse_args()

    tmp = None
    if args.keep:
        folder = Path(args.keep)
        if folder.exists():
            shutil.rmtree(folder)
    else:
        tmp = tempfile.mkdtemp(prefix="wiltfit-bench-report-")
        folder = Path(tmp) / "batch"
    try:
        t0 = time.perf_counter()
        make_batch(folder, args.rows)
        print(f"batch folder: {args.rows} rows in {time.perf_counter() - t0:.1f} s ({folder})")

        t0 = time.perf_counter()
        page = wiltfit.write_report(folder)
        cold = time.perf_counter() - t0
        n_thumbs = len(list((folder / "report_files" / "thumbs").glob("*.jpg")))
        t0 = time.perf_counter()
        wiltfit.write_report(folder)
        warm = time.perf_counter() - t0
        size_mb = page.stat().st_size / 1e6
        thumbs_mb = sum(p.stat().st_size for p in (folder / "report_files" / "thumbs").glob("*.jpg")) / 1e6
        print(f"write_report cold: {cold:7.1f} s  ({n_thumbs} thumbnails made, {1000 * cold / max(n_thumbs, 1):.1f} ms each)")
        print(f"write_report warm: {warm:7.1f} s  (thumbnails up to date; cold/warm {cold / warm:.0f}x)")
        print(f"report.html {size_mb:.2f} MB, thumbnails {thumbs_mb:.1f} MB in all")

        exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
        if exe is None:
            print("chromium not found: page load not timed")
            return
        empty = Path(tempfile.mkdtemp(prefix="wiltfit-bench-empty-")) / "empty.html"
        empty.write_text("<!DOCTYPE html><title>empty</title>")
        base = float(np.median([chromium_load(exe, empty.as_uri())[0] for _ in range(args.loads)]))
        shutil.rmtree(empty.parent)
        print(f"chromium --dump-dom on an empty page: {base:.2f} s (browser start-up)")
        for label, h in (("default view (flagged first, 100 a page)", ""),
                         ("sorted by droop, flagged only, 1000 a page", "#sort=droop_angle_deg&filter=flagged&size=1000")):
            runs = [chromium_load(exe, page.resolve().as_uri() + h) for _ in range(args.loads)]
            wall = float(np.median([w for w, _ in runs]))
            first = float(np.median([float(a["data-first-render-at-ms"]) for _, a in runs]))
            render = float(np.median([float(a["data-render-ms"]) for _, a in runs]))
            shown = runs[0][1].get("data-shown")
            print(f"{label}: rendered {first:.0f} ms after navigation (render itself {render:.0f} ms, "
                  f"{shown} rows shown); chromium process {wall:.2f} s, {wall - base:+.2f} s over the empty page")
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
