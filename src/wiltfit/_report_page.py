"""The HTML page of :func:`wiltfit.report.write_report`: one self-contained file, CSS and JS inline.

The rows arrive as JSON in ``<script id="report-data">`` (``fields`` names the entries of each row
array); the script renders them a page at a time, sorts and filters on the array, and keeps the
view in the URL's hash (``#sort=droop_angle_deg&dir=desc&filter=error&q=leaf1&size=100&page=2``)
so that a link, a bookmark or a test can open a given view.

Hooks for tests and benchmarks: ``<body data-rendered="N">`` counts finished renders,
``data-render-ms`` is the last render's duration and ``data-first-render-at-ms`` the time from
navigation to the end of the first; every shown row is ``<tr data-id data-status data-index>``
and each numeric cell carries its raw value in ``data-value``. A script error anywhere on the
page is written into ``<pre id="errors">``, which is then shown.

Placeholders ``__TITLE__``, ``__SUMMARY__``, ``__CHIPS__``, ``__NOTES__``, ``__FIGURES__`` and
``__DATA__`` are filled in by ``wiltfit.report``.
"""

PAGE = r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>__TITLE__</title>
<style>
:root { --fitted: #2e7d32; --not_converged: #b86e00; --error: #c62828; --line: #dcdcdc; }
body { font: 14px/1.4 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 0 1.2em 2em;
       color: #222; background: #fff; }
h1 { font-size: 1.3em; margin: .7em 0 .1em; }
.summary, .note { color: #666; margin: 0 0 .5em; }
#errors { background: #fde8e8; color: #8b0000; border: 1px solid var(--error); padding: .5em;
          white-space: pre-wrap; }
.chips { display: flex; gap: .5em; flex-wrap: wrap; margin: .4em 0 .6em; }
.chip { border: 1px solid var(--line); border-radius: 1em; padding: .15em .8em; background: #f6f6f6;
        cursor: pointer; font: inherit; }
.chip b { font-size: 1.1em; }
.chip.active { outline: 2px solid #444; }
.figures { display: flex; flex-wrap: wrap; gap: .8em; }
.figures figure { margin: 0; flex: 1 1 520px; max-width: 1200px; }
.figures img { width: 100%; height: auto; border: 1px solid var(--line); }
figcaption { color: #666; font-size: .85em; }
.controls { position: sticky; top: 0; z-index: 1; background: #fff; padding: .5em 0; margin-top: .6em;
            display: flex; gap: 1em; align-items: center; flex-wrap: wrap; border-bottom: 1px solid var(--line); }
.controls button, .controls select, .controls input { font: inherit; }
table { border-collapse: collapse; width: 100%; }
th, td { padding: .3em .5em; border-bottom: 1px solid var(--line); text-align: left; vertical-align: top; }
th { background: #fafafa; vertical-align: bottom; }
th.sortable { cursor: pointer; user-select: none; }
th.sortable:hover { background: #eef; }
th .unit { color: #777; font-weight: normal; }
th[aria-sort="ascending"]::after { content: " \25B2"; font-size: .8em; }
th[aria-sort="descending"]::after { content: " \25BC"; font-size: .8em; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td[data-key="thumb"] { width: 200px; padding: .2em; }
img.thumb { width: 200px; height: auto; display: block; background: #eee; }
.noimg { display: block; width: 200px; color: #999; font-size: .85em; }
.status { font-weight: 600; white-space: nowrap; }
.st-fitted { color: var(--fitted); } .st-not_converged { color: var(--not_converged); } .st-error { color: var(--error); } .st-pending { color: #616161; }
tr.flag-not_converged { background: #fff8ec; } tr.flag-error { background: #fff1f1; }
td.msg { min-width: 10em; max-width: 22em; color: #444; font-size: .9em; }
.links { display: block; font-size: .85em; }
.links a { margin-right: .6em; }
</style>
</head>
<body data-rendered="0">
<pre id="errors" hidden></pre>
<script>
(function () {
  var box = document.getElementById("errors");
  function add(text) {
    box.hidden = false;
    box.textContent += (box.textContent ? "\n" : "Script error (the table may be wrong):\n") + text;
    box.setAttribute("data-count", String(+(box.getAttribute("data-count") || 0) + 1));
  }
  window.addEventListener("error", function (e) {
    add(String(e.message) + (e.filename ? " (" + e.filename + ":" + e.lineno + ")" : ""));
  });
  window.addEventListener("unhandledrejection", function (e) { add("unhandled rejection: " + String(e.reason)); });
})();
</script>
<header>
<h1>__TITLE__</h1>
<p class="summary">__SUMMARY__</p>
<div class="chips" id="counts">__CHIPS__</div>
__NOTES__
<div class="figures">__FIGURES__</div>
</header>
<noscript><p class="note">The table of rows needs JavaScript.</p></noscript>
<div class="controls">
  <label>status <select id="filter">
    <option value="all">all</option><option value="flagged">flagged (not fitted)</option>
    <option value="fitted">fitted</option><option value="not_converged">not converged</option>
    <option value="error">error</option></select></label>
  <label>search <input id="q" type="search" placeholder="id, message, photo, leaf"></label>
  <button type="button" id="default-order" title="not converged and error rows first, then traits.csv order">flagged first</button>
  <label>rows per page <select id="size"><option>50</option><option>100</option><option>250</option><option>1000</option></select></label>
  <span><button type="button" id="prev">&lsaquo; prev</button> <span id="pageinfo"></span> <button type="button" id="next">next &rsaquo;</button></span>
  <span id="shown"></span>
</div>
<table id="table"><thead><tr id="head"></tr></thead><tbody id="rows"></tbody></table>
<script type="application/json" id="report-data">__DATA__</script>
<script>
(function () {
  "use strict";
  var D = JSON.parse(document.getElementById("report-data").textContent);
  var F = D.fields;
  var ROWS = D.rows.map(function (a) {
    var o = {};
    for (var i = 0; i < F.length; i++) o[F[i]] = a[i];
    o.quality = (o.boundary_px != null && o.tolerance_px) ? o.boundary_px / o.tolerance_px : null;
    return o;
  });
  var RANK = {error: 0, not_converged: 1, pending: 2, fitted: 3};
  var STATUSES = ["fitted", "not_converged", "error", "pending"];
  var SIZES = [50, 100, 250, 1000];

  function fixed(d) { return function (v) { return v.toFixed(d); }; }
  var COLS = [
    {key: "thumb", label: "overlay", sort: false},
    {key: "index", label: "row", num: true, fmt: String, title: "row of traits.csv"},
    {key: "id", label: "id"},
    {key: "status", label: "status", title: "sorts error, not converged, fitted"},
    {key: "message", label: "message"},
    {key: "leaf", label: "leaf", optional: true},
    {key: "time", label: "time", optional: true},
    {key: "tip_drop_cm", label: "tip drop", unit: "cm", num: true, fmt: fixed(2), title: "positive = tip below base"},
    {key: "droop_angle_deg", label: "droop angle", unit: "\u00b0", num: true, fmt: fixed(1), title: "base-to-tip chord below horizontal"},
    {key: "projected_area_cm2", label: "projected area", unit: "cm\u00b2", num: true, fmt: fixed(1)},
    {key: "projected_area_ratio", label: "area / flat", num: true, fmt: fixed(2), title: "projected area over the flat leaf's area"},
    {key: "iou", label: "IoU", num: true, fmt: fixed(3)},
    {key: "quality", label: "outline / tolerance", unit: "px", num: true,
     title: "90th percentile distance between fitted and photo outline, against the tolerance within which a fit counts as converged; sorts by their ratio"},
    {key: "fit_seconds", label: "fit time", unit: "s", num: true, fmt: fixed(1)}
  ].filter(function (c) { return !c.optional || D.optional.indexOf(c.key) >= 0; });
  var BY_KEY = {};
  COLS.forEach(function (c) { if (c.sort !== false) BY_KEY[c.key] = c; });

  var S = {sort: "flagged", dir: "asc", filter: "all", q: "", size: 100, page: 1};

  function validFilter(f) {
    return f.split(",").every(function (t) { return t === "all" || t === "flagged" || STATUSES.indexOf(t) >= 0; });
  }
  function readHash() {
    var p = new URLSearchParams(location.hash.replace(/^#/, ""));
    var sort = p.get("sort"), filter = p.get("filter") || "all", size = parseInt(p.get("size"), 10);
    S.sort = (sort === "flagged" || BY_KEY[sort]) ? sort : "flagged";
    S.dir = p.get("dir") === "desc" ? "desc" : "asc";
    S.filter = validFilter(filter) ? filter : "all";
    S.q = p.get("q") || "";
    S.size = size > 0 ? Math.min(size, 100000) : 100;
    S.page = Math.max(1, parseInt(p.get("page"), 10) || 1);
  }
  function writeHash() {
    var p = new URLSearchParams();
    if (S.sort !== "flagged") p.set("sort", S.sort);
    if (S.dir !== "asc") p.set("dir", S.dir);
    if (S.filter !== "all") p.set("filter", S.filter);
    if (S.q) p.set("q", S.q);
    if (S.size !== 100) p.set("size", String(S.size));
    if (S.page !== 1) p.set("page", String(S.page));
    var h = p.toString();
    try { history.replaceState(null, "", h ? "#" + h : location.pathname + location.search); }
    catch (e) { /* some browsers refuse it for file:// pages: the view still works */ }
  }

  var collator = new Intl.Collator(undefined, {numeric: true, sensitivity: "base"});
  function isEmpty(v) { return v == null || v === ""; }
  function compare(key) {
    if (key === "flagged" || key === "status") return function (a, b) { return RANK[a.status] - RANK[b.status]; };
    if (BY_KEY[key].num) return function (a, b) { return a[key] - b[key]; };
    return function (a, b) { return collator.compare(a[key], b[key]); };
  }
  function order(list) {
    var key = S.sort, sign = S.dir === "desc" ? -1 : 1, cmp = compare(key);
    var nullable = key !== "flagged" && key !== "status";
    return list.sort(function (a, b) {
      if (nullable) {  // empty cells last, whichever the direction
        var ea = isEmpty(a[key]), eb = isEmpty(b[key]);
        if (ea || eb) return ea && eb ? a.index - b.index : (ea ? 1 : -1);
      }
      return sign * cmp(a, b) || a.index - b.index;
    });
  }
  function matches(r) {
    if (S.filter !== "all") {
      var ok = S.filter.split(",").some(function (t) {
        return t === "all" || t === r.status || (t === "flagged" && r.status !== "fitted");
      });
      if (!ok) return false;
    }
    if (S.q) {
      var q = S.q.toLowerCase();
      return [r.id, r.message, r.photo, r.leaf].some(function (t) { return t && t.toLowerCase().indexOf(q) >= 0; });
    }
    return true;
  }

  function el(tag, cls, text) {
    var e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text != null) e.textContent = text;
    return e;
  }
  function link(href, text) {
    var a = el("a", null, text);
    a.href = href;
    a.target = "_blank";
    return a;
  }
  function rowElement(r) {
    var tr = el("tr", "flag-" + r.status);
    tr.setAttribute("data-id", r.id);
    tr.setAttribute("data-status", r.status);
    tr.setAttribute("data-index", String(r.index));
    COLS.forEach(function (c) {
      var td = el("td", c.num ? "num" : null), v = r[c.key];
      td.setAttribute("data-key", c.key);
      tr.appendChild(td);
      if (c.key === "thumb") {
        if (r.thumb) {
          var img = el("img", "thumb");
          img.loading = "lazy";  // before src, so that rows below the fold wait
          img.decoding = "async";
          img.alt = "overlay of " + r.id;
          if (r.thumb_w) { img.width = r.thumb_w; img.height = r.thumb_h; }
          img.src = r.thumb;
          var a = link(r.overlay || r.thumb, "");
          a.title = "full overlay";
          a.appendChild(img);
          td.appendChild(a);
        } else if (r.status !== "error") {
          td.appendChild(el("span", "noimg", "no overlay"));
        }
      } else if (c.key === "id") {
        td.appendChild(document.createTextNode(r.id || "(no id)"));
        if (r.photo) td.title = r.photo;
        if (r.fit_json || r.glb) {
          var links = el("span", "links");
          if (r.fit_json) links.appendChild(link(r.fit_json, "fit.json"));
          if (r.glb) links.appendChild(link(r.glb, "leaf.glb"));
          td.appendChild(links);
        }
      } else if (c.key === "status") {
        td.textContent = r.status.replace("_", " ");
        td.className = "status st-" + r.status;
      } else if (c.key === "quality") {
        if (r.boundary_px != null) {
          td.textContent = r.boundary_px.toFixed(1) + (r.tolerance_px != null ? " / " + r.tolerance_px.toFixed(1) : "") + " px";
        }
        if (v != null) td.setAttribute("data-value", String(v));
      } else if (c.num) {
        if (v != null) { td.textContent = c.fmt(v); td.setAttribute("data-value", String(v)); }
      } else {
        td.textContent = v == null ? "" : String(v);
        if (c.key === "message") td.className = "msg";
      }
    });
    return tr;
  }

  var head = document.getElementById("head");
  COLS.forEach(function (c) {
    var th = el("th", null, c.label);
    th.setAttribute("data-key", c.key);
    if (c.unit) th.appendChild(el("span", "unit", " (" + c.unit + ")"));
    if (c.title) th.title = c.title;
    if (c.sort !== false) {
      th.className = "sortable";
      th.tabIndex = 0;
      var go = function () {
        if (S.sort === c.key) S.dir = S.dir === "asc" ? "desc" : "asc";
        else { S.sort = c.key; S.dir = "asc"; }
        S.page = 1;
        render();
      };
      th.addEventListener("click", go);
      th.addEventListener("keydown", function (e) { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); go(); } });
    }
    head.appendChild(th);
  });

  var $ = function (id) { return document.getElementById(id); };
  function setFilter(f) { S.filter = f; S.page = 1; render(); }
  $("filter").addEventListener("change", function () { setFilter(this.value); });
  Array.prototype.forEach.call(document.querySelectorAll("#counts .chip"), function (b) {
    b.addEventListener("click", function () { setFilter(b.getAttribute("data-filter")); });
  });
  var typing = null;
  $("q").addEventListener("input", function () {
    var box = this;
    clearTimeout(typing);
    typing = setTimeout(function () { S.q = box.value; S.page = 1; render(); }, 150);
  });
  $("size").addEventListener("change", function () { S.size = +this.value; S.page = 1; render(); });
  $("prev").addEventListener("click", function () { S.page -= 1; render(); });
  $("next").addEventListener("click", function () { S.page += 1; render(); });
  $("default-order").addEventListener("click", function () { S.sort = "flagged"; S.dir = "asc"; S.page = 1; render(); });
  window.addEventListener("hashchange", function () { readHash(); render(); });

  function selectValue(sel, value) {
    if (!Array.prototype.some.call(sel.options, function (o) { return o.value === value; })) {
      var o = el("option", null, value);
      o.value = value;
      sel.appendChild(o);
    }
    sel.value = value;
  }

  function render() {
    var t0 = performance.now();
    var list = order(ROWS.filter(matches));
    var pages = Math.max(1, Math.ceil(list.length / S.size));
    S.page = Math.min(Math.max(1, S.page), pages);
    var start = (S.page - 1) * S.size, part = list.slice(start, start + S.size);
    var frag = document.createDocumentFragment();
    part.forEach(function (r) { frag.appendChild(rowElement(r)); });
    var body = $("rows");
    body.textContent = "";
    body.appendChild(frag);

    Array.prototype.forEach.call(head.children, function (th) {
      var k = th.getAttribute("data-key");
      if (k === S.sort || (S.sort === "flagged" && k === "status")) th.setAttribute("aria-sort", S.dir === "desc" ? "descending" : "ascending");
      else th.removeAttribute("aria-sort");
    });
    Array.prototype.forEach.call(document.querySelectorAll("#counts .chip"), function (b) {
      b.classList.toggle("active", b.getAttribute("data-filter") === S.filter);
    });
    selectValue($("filter"), S.filter);
    selectValue($("size"), String(S.size));
    if ($("q").value !== S.q) $("q").value = S.q;
    $("prev").disabled = S.page <= 1;
    $("next").disabled = S.page >= pages;
    $("pageinfo").textContent = "page " + S.page + " of " + pages;
    $("shown").textContent = list.length
      ? "rows " + (start + 1) + "\u2013" + (start + part.length) + " of " + list.length + (list.length < ROWS.length ? " (" + ROWS.length + " in all)" : "")
      : "no rows match" + (ROWS.length ? " (" + ROWS.length + " in all)" : "");
    writeHash();

    var b = document.body, now = performance.now();
    b.setAttribute("data-render-ms", (now - t0).toFixed(1));
    if (!b.hasAttribute("data-first-render-at-ms")) b.setAttribute("data-first-render-at-ms", now.toFixed(1));
    b.setAttribute("data-shown", String(part.length));
    b.setAttribute("data-matching", String(list.length));
    b.setAttribute("data-rendered", String(+b.getAttribute("data-rendered") + 1));
  }

  readHash();
  render();
})();
</script>
</body>
</html>
"""
