"""``wiltfit report``: build (or rebuild) the HTML report of a batch folder.

::

    wiltfit report DIR [--thumbnail-width PX]

Writes ``DIR/report.html`` and ``DIR/report_files/`` (histograms, the series figure, overlay
thumbnails) from ``DIR/traits.csv`` and the per-row folders alone; the page opens from disk in any
browser, with no server. Thumbnails already made are kept unless their overlay is newer. Exit
status 2 with one line on stderr for a folder without traits.csv or with a malformed one.
"""

from __future__ import annotations

import argparse
import logging

from ._fit import one_line_error

log = logging.getLogger("wiltfit")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="build DIR/report.html: every row of a batch with its overlay, traits and fit quality",
        description=(
            "Build DIR/report.html for a batch folder (DIR/traits.csv and DIR/<id>/): counts by "
            "status, histograms of tip drop (cm), droop angle (deg) and projected-area ratio, "
            "traits against time for series, and a table of every row, sortable and filterable "
            "by status, with overlay thumbnails. One self-contained file; images by relative path."
        ),
    )
    p.add_argument("folder", metavar="DIR", help="batch output folder holding traits.csv")
    p.add_argument(
        "--thumbnail-width", type=int, default=320, metavar="PX",
        help="width of the overlay thumbnails, px (default 320)",
    )
    p.error = one_line_error(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..report import STATUSES, read_traits, write_report

    out = write_report(args.folder, thumbnail_width=args.thumbnail_width)
    _, rows = read_traits(out.parent / "traits.csv")
    n = {s: sum(r.status == s for r in rows) for s in STATUSES}
    counts = ", ".join(f"{n[s]} {s.replace('_', ' ')}" for s in STATUSES if s != "pending" or n[s])
    log.info("%s: %d rows (%s)", out, len(rows), counts)
    return 0
