"""A batch of leaves with different templates through ``fit_manifest``: seconds per leaf with
compiling included, against compiling for every leaf, and what a new ``wiltfit fit`` process
pays with a cold and with a warm persistent compilation cache.

N leaves, each with its own template: even rows a preset (cucumber, a different length each;
every fourth a watermelon) photographed by ``wiltfit.synth``, odd rows a leaf of
``tests/leafgen.py`` (its own outlines) with its template rebuilt from its flat scan. Templates
of one size bucket share one compiled solver, so the batch compiles once per bucket.

    python benchmarks/bench_batch.py [--n 4] [--size 240x180] [--baseline-rows 2]

Prints, all measured in this run:

- the batch: wall seconds per leaf (compiling included), the buckets, the XLA compiles and
  their seconds (persistent cache off: every compile is a real one);
- the baseline: the first ``--baseline-rows`` rows fitted with ``jax.clear_caches()`` before
  each, which makes every leaf compile its solver again as a per-template compile would;
- ``wiltfit fit`` in a new process on the first preset row and the first scan row, with an
  empty cache folder and then ``--cli-runs`` times with it warm; ``--cli-baseline SRC`` (another
  checkout's ``src/``) alternates that code's runs with these, for a ratio measured side by side;
  ``--cli-only`` skips the batch;
- ``--overlap-runs K``: once compiled, the whole batch again 2K times into fresh folders, with
  its rows fitted one after the other (``batch._work.OVERLAP`` off) and overlapped (a helper
  thread reading the next photo and writing the last folder) alternating, and whether the two
  tables agree but for ``fit_seconds``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))


def _cases(folder: Path, n: int, size: tuple[int, int]) -> list[dict]:
    """Write the photos (and scans) into ``folder``; the manifest's rows."""
    import cv2

    import leafgen
    from wiltfit.model import LeafModel
    from wiltfit.synth import make_case

    def save(path, rgb):
        cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))

    rows = []
    for i in range(n):
        name = f"leaf{i:02d}"
        if i % 2 == 0:
            preset = "watermelon" if i % 4 == 2 else "cucumber"
            length = 8.0 + i
            case = make_case(i, model=LeafModel.from_preset(preset, length_cm=length), image_size=size, view="side")
            save(folder / f"{name}.png", case.photo)
            rows.append(dict(photo=f"{name}.png", preset=preset, length_cm=length, px_per_cm=case.truth["px_per_cm"]))
        else:
            case = leafgen.make_case(i, view="side", image_size=size, px_per_cm=size[0] / 16)
            save(folder / f"{name}.png", case.photos["side"])
            save(folder / f"{name}_scan.png", case.scan)
            rows.append(dict(photo=f"{name}.png", template=f"{name}_scan.png", template_px_per_cm=case.scan_px_per_cm,
                             px_per_cm=case.px_per_cm["side"]))
    return rows


def _write_manifests(folder: Path, rows: list[dict]) -> Path:
    """One manifest per template kind would need two runs; a manifest has one kind (template or
    preset), so the scans and presets go in two manifests fitted one after the other."""
    import csv

    out = []
    for kind, cols in (("preset", ["photo", "preset", "length_cm", "px_per_cm"]),
                       ("template", ["photo", "template", "template_px_per_cm", "px_per_cm"])):
        these = [r for r in rows if kind in r]
        if not these:
            continue
        path = folder / f"manifest_{kind}.csv"
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            w.writerows(these)
        out.append(path)
    return out


#: An XLA compile longer than this is counted as one of the solver's programs, s (the many
#: small ones — array set-up, the scoring of starts — take well under a second).
BIG_S = 1.0


class _Compiles:
    """Counts XLA compiles (and their seconds) through JAX's monitoring events."""

    def __init__(self):
        import jax

        self.n, self.big, self.seconds = 0, 0, 0.0
        jax.monitoring.register_event_duration_secs_listener(self._on)

    def _on(self, event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            self.n += 1
            self.big += duration > BIG_S
            self.seconds += duration

    def snapshot(self):
        return self.n, self.big, self.seconds

    def since(self, before) -> str:
        n, big, sec = (a - b for a, b in zip(self.snapshot(), before))
        return f"{n} XLA compiles ({big} over {BIG_S:g} s), {sec:.1f} s of compiling"


def _template(row, folder):
    from wiltfit import LeafModel, load_image

    if "preset" in row:
        return LeafModel.from_preset(row["preset"], length_cm=row["length_cm"])
    return LeafModel.from_scan(load_image(folder / row["template"]), px_per_cm=row["template_px_per_cm"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4, help="leaves (each with its own template)")
    ap.add_argument("--size", default="240x180", help="photo size WxH, px")
    ap.add_argument("--baseline-rows", type=int, default=2, help="rows of the compile-every-leaf baseline")
    ap.add_argument("--no-cli", action="store_true", help="skip the wiltfit fit subprocess timings")
    ap.add_argument("--cli-only", action="store_true", help="only the wiltfit fit subprocess timings")
    ap.add_argument("--cli-runs", type=int, default=3, help="wiltfit fit runs with a warm cache")
    ap.add_argument("--cli-baseline", metavar="SRC", help="another checkout's src/ to alternate with")
    ap.add_argument("--overlap-runs", type=int, default=0, metavar="K",
                    help="after the batch, K runs each with the rows overlapped and not, alternating")
    a = ap.parse_args(argv)
    W, H = (int(x) for x in a.size.split("x"))

    import jax

    jax.config.update("jax_enable_x64", True)
    import wiltfit
    from wiltfit.fit._fit import layout_of

    compiles = _Compiles()
    work = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    rows = _cases(work, a.n, (W, H))
    if a.cli_only:
        _cli_timings(rows, work, a.cli_runs, a.cli_baseline)
        return
    manifests = _write_manifests(work, rows)
    buckets = {tuple(sorted(layout_of(_template(r, work), 1).size.items())) for r in rows}
    print(f"{a.n} leaves, {len(buckets)} size buckets, photos {W}x{H} px, in {work}", flush=True)

    # ---- the batch (persistent cache off: every compile counted is a real one)
    before = compiles.snapshot()
    t0 = time.perf_counter()
    tables = [wiltfit.fit_manifest(m, work / f"out_{m.stem}", cache=False, progress=False) for m in manifests]
    wall = time.perf_counter() - t0
    import pandas as pd

    df = pd.concat(tables, ignore_index=True)
    print(f"batch: {wall:.1f} s for {len(df)} leaves = {wall / len(df):.1f} s per leaf, compiling included; "
          f"{compiles.since(before)}; statuses {df['status'].value_counts().to_dict()}")
    print(f"  fit_seconds per row: {', '.join(f'{i}: {x:.1f}' for i, x in zip(df['id'], df['fit_seconds']))}")

    if a.overlap_runs:
        _overlap_runs(manifests, work, a.overlap_runs, df)

    # ---- baseline: a compile for every leaf
    k = min(a.baseline_rows, len(rows))
    per = []
    for r in rows[:k]:
        tpl = _template(r, work)
        photo = wiltfit.load_image(work / r["photo"])
        jax.clear_caches()
        before = compiles.snapshot()
        t0 = time.perf_counter()
        wiltfit.fit_photo(photo, template=tpl, px_per_cm=r["px_per_cm"])
        per.append(time.perf_counter() - t0)
        print(f"  baseline row {r['photo']}: {per[-1]:.1f} s, {compiles.since(before)}", flush=True)
    if per:
        base = float(np.mean(per))
        print(f"baseline (jax.clear_caches() before each of {k} rows): {base:.1f} s per leaf; "
              f"the batch is {base / (wall / len(df)):.1f}x faster per leaf at N={len(df)}")

    # ---- wiltfit fit in a new process, cold and warm cache
    if not a.no_cli:
        _cli_timings(rows, work, a.cli_runs, a.cli_baseline)


def _overlap_runs(manifests, work: Path, k: int, first) -> None:
    """The batch again, compiled, ``k`` times with ``OVERLAP`` off and on in turn."""
    import pandas as pd

    import wiltfit
    from wiltfit.batch import _work

    keep = _work.OVERLAP
    times = {False: [], True: []}
    same = True
    cols = [c for c in first.columns if c != "fit_seconds"]
    try:
        for i in range(k):
            for overlap in (False, True):
                _work.OVERLAP = overlap
                t0 = time.perf_counter()
                df = pd.concat([wiltfit.fit_manifest(m, work / f"overlap_{overlap}_{i}_{m.stem}", cache=False, progress=False)
                                for m in manifests], ignore_index=True)
                times[overlap].append(time.perf_counter() - t0)
                same = same and df[cols].equals(first[cols])
                print(f"  rows {'overlapped' if overlap else 'one after the other'}: {times[overlap][-1]:.1f} s", flush=True)
    finally:
        _work.OVERLAP = keep
    ratios = [a / b for a, b in zip(times[False], times[True])]
    print(f"overlapped rows: {sum(times[False]) / sum(times[True]):.2f}x in all "
          f"({min(ratios):.2f}-{max(ratios):.2f}x a pair); tables the same but for fit_seconds: {same}")


def _cli_timings(rows, work: Path, runs: int, baseline: str | None) -> None:
    """``wiltfit fit`` from a new process on a preset row and on a scan row: once with an empty
    cache folder, then ``runs`` times with it warm; with ``baseline`` (another checkout's
    ``src``), that code's runs alternate with these, each with its own cache folder."""
    codes = {"this code": None}
    if baseline:
        codes["baseline"] = str(Path(baseline).resolve())
    for r in [next((x for x in rows if kind in x), None) for kind in ("preset", "template")]:
        if r is None:
            continue
        what = f"preset {r['preset']}" if "preset" in r else "its scan"
        tpl = (["--leaf", r["preset"], "--length-cm", str(r["length_cm"])] if "preset" in r
               else ["--template", str(work / r["template"]), "--template-px-per-cm", str(r["template_px_per_cm"])])
        cmd = [sys.executable, "-m", "wiltfit", "-q", "fit", str(work / r["photo"]), *tpl, "--px-per-cm", str(r["px_per_cm"])]
        envs = {}
        for label, src in codes.items():
            env = dict(os.environ, JAX_PLATFORMS="cpu", MPLBACKEND="Agg",
                       WILTFIT_CACHE_DIR=tempfile.mkdtemp(prefix="bench_batch_cache_"))
            if src:
                env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
            envs[label] = env
        times = {label: [] for label in codes}

        def once(label, out):
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            p = subprocess.run(cmd + ["--out", str(out)], env=envs[label], capture_output=True, text=True)
            if p.returncode not in (0, 3):
                print(f"  {label}: exit {p.returncode}: {p.stderr.strip()[-300:]}")
            return time.perf_counter() - t0

        for label in codes:
            print(f"wiltfit fit {r['photo']} with {what}, new process, cold cache, {label}: "
                  f"{once(label, work / 'cli_cold'):.1f} s", flush=True)
        for _ in range(runs):
            for label in codes:
                times[label].append(once(label, work / "cli_warm"))
        for label, ts in times.items():
            if ts:
                print(f"  warm cache, {label}: median {np.median(ts):.1f} s (runs {', '.join(f'{t:.1f}' for t in ts)})")
        if baseline and runs:
            print(f"  this code is {np.median(times['baseline']) / np.median(times['this code']):.2f}x faster (medians)")


if __name__ == "__main__":
    main()
