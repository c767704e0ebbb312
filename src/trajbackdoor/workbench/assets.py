"""The page's fixed files: HTML shell, stylesheet and the plain JavaScript that draws the scenes as SVG.

Kept as strings in a module so that they ship with the package like any code. Nothing of the data
is ever written into the HTML: the page reads ``data/index.js`` and the chunks, which call the
registration functions ``TBW.index``, ``TBW.chunk`` and ``TBW.truth`` (a ``<script>`` tag loads from
``file://``, where ``fetch`` is blocked), and every string of the data (sample ids, run names) reaches
the page through ``textContent`` or an attribute, never as markup.

Keys: ``→``/``j`` next, ``←``/``k`` previous, ``s`` suspicious, ``f`` fine, ``u`` clear the mark,
``r`` reveal the truth, ``+``/``-`` zoom, ``0`` reset the view. Marks and the order in which samples
were first seen live in ``localStorage`` (key per page) and export as CSV:
``sample_id,mark,viewed_order,split,score``.
"""

from __future__ import annotations


def _page_html(title: str, body_tag: str, layout: str, script: str) -> str:
    """A page's HTML: the shell both pages share (the stylesheet, the title and facts that the scripts fill,
    the page's script, then ``data/index.js``, which calls ``TBW.index``) around the page's own layout."""
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<link rel="stylesheet" href="workbench.css">
</head>
{body_tag}
<header>
  <h1 id="title">{title}</h1>
  <dl id="facts"></dl>
</header>
<div id="layout">
{layout}</div>
<script src="{script}"></script>
<script src="data/index.js"></script>
</body>
</html>
"""


HTML = _page_html(
    "trajbackdoor inspection workbench",
    "<body>",
    """  <aside id="side">
    <fieldset id="filters">
      <legend>Filter</legend>
      <label>score &ge; <input id="score-min" type="number" step="any"></label>
      <label>score &le; <input id="score-max" type="number" step="any"></label>
      <label>split <select id="split"><option value="">all</option></select></label>
      <label id="cluster-k-label">clusters k <select id="cluster-k"></select></label>
      <label id="cluster-label">cluster <select id="cluster"><option value="">all</option></select></label>
      <label>marks <select id="mark-filter">
        <option value="">all</option><option value="unmarked">unmarked</option>
        <option value="suspicious">suspicious</option><option value="fine">fine</option>
        <option value="flagged">flagged by the defense</option>
      </select></label>
    </fieldset>
    <div id="count"></div>
    <div id="list" tabindex="-1"><div id="list-spacer"></div></div>
    <div id="tools">
      <label><input id="reveal" type="checkbox"> reveal truth (r)</label>
      <button id="export" type="button">export marks (CSV)</button>
      <button id="reset" type="button">clear marks</button>
      <span id="mark-count"></span>
    </div>
  </aside>
  <main>
    <div id="caption"><span id="rank"></span> <span id="scene-id"></span> <span id="scene-info"></span>
      <span id="mark-badge"></span> <span id="truth-badge"></span></div>
    <div id="panels"></div>
    <div id="legend">
      <span class="key target">target</span><span class="key other">other agents</span>
      <span class="key truth">target's future</span><span id="legend-predictions"></span>
      <span class="key tar">TAR</span>
      <span class="key trigger">trigger agent (reveal)</span><span class="key original">clean future (reveal)</span>
    </div>
    <div id="help">&rarr;/j next &middot; &larr;/k previous &middot; s suspicious &middot; f fine &middot; u clear
      &middot; r reveal &middot; +/- zoom, drag to pan, 0 reset</div>
  </main>
""",
    "workbench.js",
)

CSS = """
* { box-sizing: border-box; }
body { margin: 0; font: 13px/1.35 system-ui, sans-serif; color: #222; background: #fafafa; height: 100vh;
  display: flex; flex-direction: column; }
header { padding: 6px 12px; background: #263238; color: #fff; display: flex; align-items: baseline; gap: 18px;
  flex-wrap: wrap; }
h1 { font-size: 16px; margin: 0; }
#facts { display: flex; flex-wrap: wrap; gap: 4px 14px; margin: 0; }
#facts div { display: flex; gap: 4px; }
#facts dt { color: #b0bec5; }
#facts dd { margin: 0; }
#layout { flex: 1; display: flex; min-height: 0; }
#side { width: 310px; display: flex; flex-direction: column; border-right: 1px solid #ccc; background: #fff; }
#filters { border: 0; border-bottom: 1px solid #ddd; margin: 0; padding: 6px 10px; display: grid;
  grid-template-columns: 1fr 1fr; gap: 4px 8px; }
#filters legend { display: none; }
#filters label { display: flex; flex-direction: column; font-size: 11px; color: #555; }
#filters input, #filters select { font-size: 12px; width: 100%; }
#count { padding: 4px 10px; color: #555; font-size: 12px; }
#list { flex: 1; overflow-y: auto; position: relative; border-top: 1px solid #eee; }
#list-spacer { position: relative; }
.row { position: absolute; left: 0; right: 0; height: 22px; padding: 2px 8px; display: flex; gap: 6px;
  cursor: pointer; white-space: nowrap; font-size: 12px; border-bottom: 1px solid #f3f3f3; }
.row:hover { background: #eef5fb; }
.row.current { background: #d4e8fa; }
.row .rank { color: #888; width: 44px; text-align: right; }
.row .sid { flex: 1; overflow: hidden; text-overflow: ellipsis; }
.row .score { color: #555; }
.row .m { width: 14px; font-weight: bold; }
.m-suspicious { color: #c62828; }
.m-fine { color: #2e7d32; }
#tools { padding: 6px 10px; border-top: 1px solid #ddd; display: flex; flex-wrap: wrap; gap: 6px; align-items: center; }
main { flex: 1; display: flex; flex-direction: column; min-width: 0; padding: 6px 10px; }
#caption { font-size: 13px; padding: 2px 0 6px; display: flex; gap: 8px; flex-wrap: wrap; align-items: baseline; }
#scene-id { font-weight: bold; font-family: ui-monospace, monospace; }
#scene-info { color: #555; }
.badge { padding: 0 6px; border-radius: 3px; color: #fff; }
.badge.suspicious { background: #c62828; }
.badge.fine { background: #2e7d32; }
.badge.poisoned { background: #6a1b9a; }
.badge.clean { background: #607d8b; }
#panels { flex: 1; display: flex; gap: 8px; min-height: 0; }
.panel { flex: 1; display: flex; flex-direction: column; min-width: 0; background: #fff; border: 1px solid #ddd; }
.panel h2 { font-size: 12px; margin: 0; padding: 3px 6px; background: #eceff1; font-weight: 600; }
.panel svg { flex: 1; width: 100%; min-height: 0; cursor: grab; display: block; background: #fff; }
.panel .missing { padding: 20px; color: #888; }
svg .drivable { fill: #eceff1; stroke: none; fill-rule: evenodd; }
svg .lane { fill: none; stroke: #b0bec5; stroke-width: 1; }
svg polyline { vector-effect: non-scaling-stroke; stroke-linejoin: round; stroke-linecap: round; }
svg .agent .hist { fill: none; stroke: #616161; stroke-width: 2; }
svg .agent .fut { fill: none; stroke: #9e9e9e; stroke-width: 1.2; stroke-dasharray: 4 3; }
svg .agent .now { fill: #616161; }
svg .agent.target .hist { stroke: #1565c0; stroke-width: 3; }
svg .agent.target .now { fill: #1565c0; }
svg .agent.target .fut { stroke: #2e7d32; stroke-width: 2.5; stroke-dasharray: none; }
svg .agent.trigger .hist { stroke: #d50000; stroke-width: 3; }
svg .agent.trigger .now { fill: #d50000; }
svg .agent.trigger .fut { stroke: #ff5252; }
svg .pred { fill: none; stroke: #7b1fa2; stroke-width: 2.2; }
svg .pred.set1 { stroke: #8d6e63; stroke-dasharray: 6 3; }
svg .tar { fill: none; stroke: #ef6c00; stroke-width: 3; stroke-dasharray: 8 4; }
svg .original { fill: none; stroke: #455a64; stroke-width: 2; stroke-dasharray: 2 3; }
svg text { font-family: system-ui, sans-serif; }
svg .prob { fill: #4a148c; }
svg .prob.set1 { fill: #5d4037; }
#legend-predictions { display: contents; }
svg .scale line { stroke: #000; stroke-width: 2; vector-effect: non-scaling-stroke; }
#legend { display: flex; flex-wrap: wrap; gap: 4px 14px; font-size: 11px; padding: 4px 0; color: #444; }
.key::before { content: ""; display: inline-block; width: 18px; height: 0; margin-right: 4px; vertical-align: middle;
  border-top: 3px solid; }
.key.target::before { border-color: #1565c0; }
.key.other::before { border-color: #616161; }
.key.truth::before { border-color: #2e7d32; }
.key.pred::before { border-color: #7b1fa2; }
.key.baseline::before { border-color: #8d6e63; border-top-style: dashed; }
.key.tar::before { border-color: #ef6c00; border-top-style: dashed; }
.key.trigger::before { border-color: #d50000; }
.key.original::before { border-color: #455a64; border-top-style: dotted; }
#help { font-size: 11px; color: #777; }
"""

# The part of the two page scripts (the scene page's ``JS`` and the replay's ``REPLAY_JS``) that is the
# same: the ``TBW`` object and its data registration, loading a data file by a ``<script>`` tag, the
# small DOM helpers and the start. Each script is this plus its own body inside one closure, so the
# page still loads from disk as one file; the body declares ``S`` (with ``index``, ``chunks``,
# ``pending``) and ``setUp()``, which draws the header, wires the controls and returns the first
# filtering's promise.
_SHARED_JS = r"""
  var NS = 'http://www.w3.org/2000/svg';
  var TBW = { ready: false, timings: {} };
  window.TBW = TBW;

  // ------------------------------------------------------------------ data: registration and loading
  TBW.index = function (data) { S.index = data; };
  TBW.chunk = function (c, data) { S.chunks[c] = data; if (S.pending[c]) { S.pending[c].resolve(); } };

  function pad(c) { return ('00000' + c).slice(-5); }
  function load(kind, c, store, pending) {
    if (store[c]) { return Promise.resolve(); }
    if (pending[c]) { return pending[c].promise; }
    var entry = {};
    entry.promise = new Promise(function (resolve, reject) { entry.resolve = resolve; entry.reject = reject; });
    pending[c] = entry;
    var script = document.createElement('script');
    script.src = 'data/' + kind + '-' + pad(c) + '.js';
    script.onerror = function () { delete pending[c]; entry.reject(new Error('cannot load ' + script.src)); };
    document.head.appendChild(script);
    return entry.promise;
  }
  function chunkOf(pos) { return Math.floor(pos / S.index.chunkSize); }
  function loadData(pos) { return load('chunk', chunkOf(pos), S.chunks, S.pending); }

  // ------------------------------------------------------------------ small DOM helpers
  function el(tag, cls, text) {
    var node = document.createElement(tag);
    if (cls) { node.className = cls; }
    if (text !== undefined && text !== null) { node.textContent = String(text); }
    return node;
  }
  function svgEl(tag, attrs, parent) {
    var node = document.createElementNS(NS, tag);
    Object.keys(attrs).forEach(function (key) { node.setAttribute(key, attrs[key]); });
    if (parent) { parent.appendChild(node); }
    return node;
  }
  function clear(node) { while (node.firstChild) { node.removeChild(node.firstChild); } }
  function $(id) { return document.getElementById(id); }
  function points(flat) {
    var out = [];
    for (var i = 0; i + 1 < flat.length; i += 2) { out.push((flat[i] / 10) + ',' + (-flat[i + 1] / 10)); }
    return out.join(' ');
  }
  function niceLength(m) {  // a round scale-bar length (1, 2 or 5 times a power of ten) near m
    var p = Math.pow(10, Math.floor(Math.log10(m))), r = m / p;
    return (r >= 5 ? 5 : r >= 2 ? 2 : 1) * p;
  }
  function showFacts(facts) {  // the index's [name, value] pairs as a definition list, as text
    var box = $('facts');
    facts.forEach(function (pair) {
      var div = el('div');
      div.appendChild(el('dt', null, pair[0]));
      div.appendChild(el('dd', null, pair[1]));
      box.appendChild(div);
    });
  }

  // ------------------------------------------------------------------ start
  TBW.start = function () {
    if (!S.index) {
      $('title').textContent = 'data/index.js did not load: open the page from its folder';
      return Promise.resolve();
    }
    return setUp().then(function () {
      TBW.ready = true;
      TBW.timings.readyMs = performance.now();
    }, function (err) {
      $('title').textContent = String(err);
      TBW.error = String(err);
    });
  };
  document.addEventListener('DOMContentLoaded', function () { TBW.start(); });
"""


def _page_script(body: str) -> str:
    """A page's whole script: the shared part, then its own body, in one closure."""
    return "\n(function () {\n  'use strict';" + _SHARED_JS + body + "})();\n"


JS = _page_script(r"""
  var ROW_PX = 22;
  var S = {
    index: null, chunks: {}, pending: {}, truth: {}, truthPending: {}, filtered: [], cur: 0,
    reveal: false, marks: {}, viewed: [], viewedSet: {}, view: null, token: 0, svgs: [], dragging: null
  };

  // ------------------------------------------------------------------ the truth: its own data files
  TBW.truth = function (c, data) { S.truth[c] = data; if (S.truthPending[c]) { S.truthPending[c].resolve(); } };
  function loadTruth(pos) {
    if (!S.index.hasTruth) { return Promise.resolve(); }
    return load('truth', chunkOf(pos), S.truth, S.truthPending);
  }

  function fmt(x) { return (x === null || x === undefined || isNaN(x)) ? 'n/a' : Number(x).toPrecision(4); }

  // ------------------------------------------------------------------ marks (localStorage)
  function storageKey() { return 'trajbackdoor-workbench:' + S.index.key; }
  function loadMarks() {
    try {
      var saved = JSON.parse(window.localStorage.getItem(storageKey()) || '{}');
      S.marks = saved.marks || {};
      S.viewed = saved.viewed || [];
      S.saved = saved;
    } catch (err) { S.marks = {}; S.viewed = []; S.saved = {}; }
    S.viewedSet = {};
    S.viewed.forEach(function (id) { S.viewedSet[id] = true; });
  }
  function saveMarks() {
    try {
      var pos = S.filtered[S.cur];
      window.localStorage.setItem(storageKey(), JSON.stringify({
        marks: S.marks, viewed: S.viewed, filter: filterValues(), current: pos === undefined ? null : S.index.ids[pos]
      }));
    } catch (err) { /* storage full or denied: the marks stay in this tab */ }
    var n = Object.keys(S.marks).length;
    $('mark-count').textContent = n + ' marked, ' + S.viewed.length + ' seen';
  }
  function setMark(mark) {
    var pos = S.filtered[S.cur];
    if (pos === undefined) { return; }
    var id = S.index.ids[pos];
    if (mark) { S.marks[id] = mark; } else { delete S.marks[id]; }
    saveMarks();
    showCaption(pos);
    renderList();
  }
  var FILTER_IDS = ['score-min', 'score-max', 'split', 'cluster-k', 'cluster', 'mark-filter'];
  function filterValues() {
    var out = {};
    FILTER_IDS.forEach(function (id) { out[id] = $(id).value; });
    return out;
  }
  function restoreFilter(values) {
    if (!values) { return; }
    FILTER_IDS.forEach(function (id) {
      if (values[id] === undefined) { return; }
      $(id).value = values[id];
      if (id === 'cluster-k') { fillClusters(); }
    });
  }
  TBW.resetMarks = function () {
    S.marks = {}; S.viewed = []; S.viewedSet = {};
    var pos = S.filtered[S.cur];
    if (pos !== undefined) { S.viewedSet[S.index.ids[pos]] = true; S.viewed.push(S.index.ids[pos]); }
    saveMarks();
    renderList();
    if (pos !== undefined) { showCaption(pos); }
  };
  function csvField(value) {
    var s = String(value);
    return /[",\r\n]/.test(s) || s.trim() !== s ? '"' + s.replace(/"/g, '""') + '"' : s;
  }
  TBW.exportCsv = function () {
    var ix = S.index, posOf = {};
    ix.ids.forEach(function (id, p) { posOf[id] = p; });
    var ids = S.viewed.slice();
    Object.keys(S.marks).forEach(function (id) { if (!S.viewedSet[id]) { ids.push(id); } });
    var lines = ['sample_id,mark,viewed_order,split,score'];
    ids.forEach(function (id) {
      var p = posOf[id];
      var order = S.viewed.indexOf(id);
      lines.push([csvField(id), S.marks[id] || '', order >= 0 ? order + 1 : '',
        p === undefined ? '' : csvField(ix.splits[ix.split[p]]),
        p === undefined || ix.score[p] === null ? '' : ix.score[p]].join(','));
    });
    return lines.join('\n') + '\n';
  };
  function download() {
    var blob = new Blob([TBW.exportCsv()], { type: 'text/csv' });
    var link = document.createElement('a');
    link.href = URL.createObjectURL(blob);
    link.download = 'marks.csv';
    document.body.appendChild(link);
    link.click();
    link.remove();
  }

  // ------------------------------------------------------------------ filtering and the list
  function readFilter() {
    var num = function (id) { var v = $(id).value; return v === '' ? null : Number(v); };
    return {
      min: num('score-min'), max: num('score-max'), split: $('split').value,
      k: $('cluster-k').value, cluster: $('cluster').value, mark: $('mark-filter').value
    };
  }
  function applyFilter() {
    var ix = S.index, f = readFilter(), out = [];
    var before = S.filtered[S.cur];
    var labels = f.k !== '' && ix.clusters[f.k] ? ix.clusters[f.k] : null;
    var split = f.split === '' ? -1 : ix.splits.indexOf(f.split);
    var cluster = f.cluster === '' ? null : Number(f.cluster);
    for (var p = 0; p < ix.n; p++) {
      var score = ix.score[p];
      if (f.min !== null && !(score !== null && score >= f.min)) { continue; }
      if (f.max !== null && !(score !== null && score <= f.max)) { continue; }
      if (split >= 0 && ix.split[p] !== split) { continue; }
      if (labels && cluster !== null && labels[p] !== cluster) { continue; }
      if (f.mark) {
        var m = S.marks[ix.ids[p]];
        var out_ = f.mark === 'unmarked' ? m : f.mark === 'flagged' ? !(ix.flagged && ix.flagged[p]) : m !== f.mark;
        if (out_) { continue; }
      }
      out.push(p);
    }
    if (labels && cluster === null) {  // grouped by cluster, smallest (rarest) first, score order inside each
      var size = {};
      for (var q = 0; q < ix.n; q++) { size[labels[q]] = (size[labels[q]] || 0) + 1; }
      out.sort(function (a, b) {
        return (size[labels[a]] - size[labels[b]]) || (labels[a] - labels[b]) || (a - b);
      });
    }
    S.filtered = out;
    if (before === undefined && S.saved && S.saved.current) {  // the page reopens where the person was
      before = ix.ids.indexOf(S.saved.current);
      S.saved.current = null;
    }
    var at = before === undefined ? -1 : out.indexOf(before);
    S.cur = at >= 0 ? at : 0;
    $('count').textContent = out.length + ' of ' + ix.n + ' samples, ordered by ' +
      (labels && cluster === null ? 'cluster (smallest first), then ' : '') + ix.scoreName + ' (highest first)';
    $('list-spacer').style.height = (out.length * ROW_PX) + 'px';
    renderList();
    return out.length ? TBW.go(S.cur) : Promise.resolve(clearScene());
  }
  TBW.setFilter = function (values) {
    Object.keys(values).forEach(function (id) { $(id).value = values[id]; });
    if (values['cluster-k'] !== undefined) {
      fillClusters();
      if (values.cluster !== undefined) { $('cluster').value = values.cluster; }
    }
    return applyFilter();
  };
  function fillClusters() {
    var ix = S.index, k = $('cluster-k').value, select = $('cluster');
    while (select.options.length > 1) { select.remove(1); }
    if (k === '' || !ix.clusters[k]) { return; }
    var sizes = {};
    ix.clusters[k].forEach(function (label) { sizes[label] = (sizes[label] || 0) + 1; });
    Object.keys(sizes).map(Number).sort(function (a, b) { return a - b; }).forEach(function (label) {
      var option = el('option', null, label + ' (' + sizes[label] + ')');
      option.value = String(label);
      select.appendChild(option);
    });
  }
  function renderList() {
    var list = $('list'), spacer = $('list-spacer'), ix = S.index;
    var first = Math.max(0, Math.floor(list.scrollTop / ROW_PX) - 5);
    var last = Math.min(S.filtered.length, first + Math.ceil((list.clientHeight || 600) / ROW_PX) + 10);
    clear(spacer);
    for (var i = first; i < last; i++) {
      var p = S.filtered[i], id = ix.ids[p], mark = S.marks[id];
      var row = el('div', 'row' + (i === S.cur ? ' current' : ''));
      row.style.top = (i * ROW_PX) + 'px';
      row.dataset.i = String(i);
      row.appendChild(el('span', 'rank', i + 1));
      var sid = el('span', 'sid', id);
      sid.title = id;
      row.appendChild(sid);
      row.appendChild(el('span', 'score', fmt(ix.score[p])));
      var symbol = mark === 'suspicious' ? '!' : mark === 'fine' ? '\u2713' : '';
      row.appendChild(el('span', 'm m-' + (mark || 'none'), symbol));
      spacer.appendChild(row);
    }
  }
  function scrollToCurrent() {
    var list = $('list'), top = S.cur * ROW_PX;
    if (top < list.scrollTop || top + ROW_PX > list.scrollTop + list.clientHeight) {
      list.scrollTop = Math.max(0, top - list.clientHeight / 2);
    }
    renderList();
  }

  // ------------------------------------------------------------------ drawing a scene
  function entryOf(pos, panel) {
    var chunk = S.chunks[chunkOf(pos)];
    return chunk ? chunk.panels[panel][pos % S.index.chunkSize] : null;
  }
  function truthOf(pos) {
    var t = S.truth[chunkOf(pos)];
    return t ? { poisoned: t.poisoned[pos % S.index.chunkSize], panels: t.panels.map(function (p) {
      return p[pos % S.index.chunkSize]; }) } : null;
  }
  function fitView(pos) {
    var xs = [], ys = [], truth = S.reveal ? truthOf(pos) : null;
    S.index.panels.forEach(function (_, k) {
      var e = entryOf(pos, k), t = truth && truth.panels[k];
      if (!e) { return; }
      var add = function (flat) {
        for (var i = 0; i + 1 < flat.length; i += 2) { xs.push(flat[i] / 10); ys.push(flat[i + 1] / 10); }
      };
      // the target (and, revealed, the trigger agent's history), its predictions and the TAR
      e.a.forEach(function (a) {
        if (a[0] === 0) { add(a[2]); add(a[3]); } else if (t && a[0] === t.s) { add(a[2]); }
      });
      e.p.forEach(function (set) { set.forEach(function (mode) { add(mode[1]); }); });
      if (e.t) { add(e.t); }
    });
    if (!xs.length) { xs = [0]; ys = [0]; }
    var x0 = Math.min.apply(null, xs), x1 = Math.max.apply(null, xs);
    var y0 = Math.min.apply(null, ys), y1 = Math.max.apply(null, ys);
    var box = S.svgs.length ? S.svgs[0].getBoundingClientRect() : null;
    var aspect = box && box.height > 0 ? box.width / box.height : 1.5;  // the half width that fits both extents
    S.view = { cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, w: Math.max(30, 0.6 * Math.max(x1 - x0, (y1 - y0) * aspect)) };
  }
  function drawPanel(k, pos, truth) {
    var svg = S.svgs[k], entry = entryOf(pos, k), def = S.index.panels[k];
    clear(svg);
    var box = svg.getBoundingClientRect(), width = box.width || 600, height = box.height || 400;
    var v = S.view, h = v.w * height / width, unit = 2 * v.w / width;  // metres per pixel
    svg.setAttribute('viewBox', [v.cx - v.w, -v.cy - h, 2 * v.w, 2 * h].join(' '));
    svg.setAttribute('preserveAspectRatio', 'xMidYMid meet');
    var missing = svg.parentNode.querySelector('.missing');
    if (missing) { missing.remove(); }
    if (!entry) {
      var note = el('div', 'missing', def.missing);
      svg.parentNode.insertBefore(note, svg);
      return;
    }
    var t = truth && truth.panels[k];
    var g = svgEl('g', { 'class': 'drivable-layer' }, svg);
    if (entry.d && entry.d.length) {
      var d = entry.d.map(function (ring) { return 'M' + points(ring).replace(/ /g, 'L') + 'Z'; }).join('');
      svgEl('path', { 'class': 'drivable', d: d }, g);
    }
    g = svgEl('g', { 'class': 'lanes' }, svg);
    entry.l.forEach(function (lane) { svgEl('polyline', { 'class': 'lane', points: points(lane) }, g); });
    if (S.reveal && t && t.o) { svgEl('polyline', { 'class': 'original', points: points(t.o) }, svg); }
    if (entry.t) { svgEl('polyline', { 'class': 'tar', points: points(entry.t) }, svg); }
    g = svgEl('g', { 'class': 'agents' }, svg);
    var trigger = S.reveal && t ? t.s : -1;
    entry.a.forEach(function (a) {
      var role = a[0] === 0 ? 'target' : a[0] === trigger ? 'trigger' : 'other';
      var type = S.index.agentTypes[a[1]] || 'other';
      var ag = svgEl('g', { 'class': 'agent ' + role, 'data-slot': a[0], 'data-type': type }, g);
      svgEl('title', {}, ag).textContent = role + ' (slot ' + a[0] + ', ' + (S.index.agentTypes[a[1]] || 'other') + ')';
      if (a[3].length) {
        var last = a[2].length >= 2 ? a[2].slice(-2) : [];
        svgEl('polyline', { 'class': 'fut', points: points(last.concat(a[3])) }, ag);
      }
      if (a[2].length) {
        svgEl('polyline', { 'class': 'hist', points: points(a[2]) }, ag);
        var n = a[2].length;
        var r = (role === 'other' ? 3 : 4.5) * unit;
        svgEl('circle', { 'class': 'now', cx: a[2][n - 2] / 10, cy: -a[2][n - 1] / 10, r: r }, ag);
      }
    });
    g = svgEl('g', { 'class': 'predictions' }, svg);
    entry.p.forEach(function (set, j) {
      var top = Math.max.apply(null, set.map(function (m) { return m[0]; }).concat([1e-9]));
      set.forEach(function (mode) {
        if (!mode[1].length || mode[0] === null) { return; }
        var opacity = (0.25 + 0.75 * mode[0] / top).toFixed(2);
        var line = svgEl('polyline', { 'class': 'pred set' + j, points: points(mode[1]), opacity: opacity }, g);
        svgEl('title', {}, line).textContent = def.predictions[j] + ': p = ' + mode[0];
        var n = mode[1].length;
        var label = svgEl('text', { 'class': 'prob set' + j, x: mode[1][n - 2] / 10 + 4 * unit,
          y: -mode[1][n - 1] / 10 + (j ? 11 : 0) * unit, 'font-size': 11 * unit }, g);
        label.textContent = mode[0].toFixed(2);
      });
    });
    // scale bar, bottom left, about a fifth of the view
    var len = niceLength(v.w * 0.4), x = v.cx - v.w + 12 * unit, y = -v.cy + h - 14 * unit;
    var sg = svgEl('g', { 'class': 'scale' }, svg);
    svgEl('line', { x1: x, y1: y, x2: x + len, y2: y }, sg);
    svgEl('line', { x1: x, y1: y - 4 * unit, x2: x, y2: y + 4 * unit }, sg);
    svgEl('line', { x1: x + len, y1: y - 4 * unit, x2: x + len, y2: y + 4 * unit }, sg);
    svgEl('text', { x: x, y: y - 6 * unit, 'font-size': 11 * unit }, sg).textContent = len + ' m';
  }
  function showCaption(pos) {
    var ix = S.index, id = ix.ids[pos], mark = S.marks[id];
    $('rank').textContent = (S.cur + 1) + ' / ' + S.filtered.length;
    $('scene-id').textContent = id;
    var info = ix.splits[ix.split[pos]] + ' \u00b7 ' + ix.scoreName + ' ' + fmt(ix.score[pos]);
    var k = $('cluster-k').value;
    if (k !== '' && ix.clusters[k]) { info += ' \u00b7 cluster ' + ix.clusters[k][pos] + ' (k = ' + k + ')'; }
    if (ix.flagged) { info += ix.flagged[pos] ? ' \u00b7 flagged' : ' \u00b7 not flagged'; }
    $('scene-info').textContent = info;
    var badge = $('mark-badge');
    badge.textContent = mark || '';
    badge.className = mark ? 'badge ' + mark : '';
    var truth = S.reveal ? truthOf(pos) : null, tb = $('truth-badge');
    tb.textContent = truth ? (truth.poisoned ? 'poisoned' : 'clean') : '';
    tb.className = truth ? 'badge ' + (truth.poisoned ? 'poisoned' : 'clean') : '';
  }
  function render(pos) {
    if (pos === undefined || !S.chunks[chunkOf(pos)]) { return; }
    if (!S.view) { fitView(pos); }
    var truth = S.reveal ? truthOf(pos) : null;
    for (var k = 0; k < S.svgs.length; k++) { drawPanel(k, pos, truth); }
    showCaption(pos);
  }
  function clearScene() {
    S.svgs.forEach(clear);
    $('scene-id').textContent = '';
    $('rank').textContent = '0 / 0';
  }

  // ------------------------------------------------------------------ navigation
  TBW.go = function (i, keepView) {
    if (!S.filtered.length) { return Promise.resolve(); }
    i = Math.max(0, Math.min(S.filtered.length - 1, i));
    S.cur = i;
    var pos = S.filtered[i], token = ++S.token, t0 = performance.now();
    var waits = [loadData(pos)];
    if (S.reveal) { waits.push(loadTruth(pos)); }
    return Promise.all(waits).then(function () {
      if (token !== S.token) { return; }
      if (!keepView) { fitView(pos); }
      render(pos);
      var id = S.index.ids[pos];
      if (!S.viewedSet[id]) { S.viewedSet[id] = true; S.viewed.push(id); }
      saveMarks();
      scrollToCurrent();
      TBW.timings.lastSwitchMs = performance.now() - t0;
      prefetch(i);
    });
  };
  function prefetch(i) {
    [i + 1, i + 2, i + S.index.chunkSize / 2, i - 1].forEach(function (j) {
      if (j >= 0 && j < S.filtered.length) {
        loadData(S.filtered[Math.floor(j)]).catch(function () {});
      }
    });
  }
  TBW.next = function () { return TBW.go(S.cur + 1); };
  TBW.prev = function () { return TBW.go(S.cur - 1); };
  TBW.state = function () {
    var pos = S.filtered[S.cur];
    var id = pos === undefined ? null : S.index.ids[pos];
    return { i: S.cur, pos: pos, id: id, n: S.filtered.length, reveal: S.reveal };
  };
  TBW.setReveal = function (on) {
    S.reveal = !!on;
    $('reveal').checked = S.reveal;
    return TBW.go(S.cur, !S.reveal);  // revealing fits the view around the trigger agent too
  };
  function zoom(factor, cx, cy) {
    var v = S.view;
    if (!v) { return; }
    if (cx !== undefined) { v.cx = cx + (v.cx - cx) * factor; v.cy = cy + (v.cy - cy) * factor; }
    v.w = Math.max(2, Math.min(2000, v.w * factor));
    render(S.filtered[S.cur]);
  }
  TBW.zoom = zoom;

  // ------------------------------------------------------------------ start
  function buildPanels() {
    var host = $('panels');
    S.index.panels.forEach(function (def, k) {
      var panel = el('section', 'panel');
      panel.appendChild(el('h2', null, def.title));
      var svg = svgEl('svg', { 'class': 'scene', 'data-panel': k, role: 'img' });
      panel.appendChild(svg);
      host.appendChild(panel);
      S.svgs.push(svg);
      svg.addEventListener('mousedown', function (e) {
        S.dragging = { x: e.clientX, y: e.clientY, svg: svg };
        e.preventDefault();
      });
      svg.addEventListener('wheel', function (e) {
        e.preventDefault();
        var box = svg.getBoundingClientRect(), v = S.view, unit = 2 * v.w / box.width, h = v.w * box.height / box.width;
        var mx = v.cx - v.w + (e.clientX - box.left) * unit, my = v.cy + h - (e.clientY - box.top) * unit;
        zoom(e.deltaY > 0 ? 1.15 : 1 / 1.15, mx, my);
      }, { passive: false });
    });
    window.addEventListener('mousemove', function (e) {
      var d = S.dragging;
      if (!d || !S.view) { return; }
      var unit = 2 * S.view.w / (d.svg.getBoundingClientRect().width || 600);
      S.view.cx -= (e.clientX - d.x) * unit;
      S.view.cy += (e.clientY - d.y) * unit;
      d.x = e.clientX; d.y = e.clientY;
      render(S.filtered[S.cur]);
    });
    window.addEventListener('mouseup', function () { S.dragging = null; });
  }
  function buildHeader() {
    var ix = S.index;
    $('title').textContent = ix.title;
    document.title = ix.title + ' \u2014 trajbackdoor workbench';
    showFacts(ix.facts);
    ix.splits.forEach(function (name) { var o = el('option', null, name); o.value = name; $('split').appendChild(o); });
    var ks = Object.keys(ix.clusters).map(Number).sort(function (a, b) { return a - b; });
    if (!ks.length) {
      $('cluster-k-label').style.display = 'none';
      $('cluster-label').style.display = 'none';
    } else {
      var none = el('option', null, 'none'); none.value = ''; $('cluster-k').appendChild(none);
      ks.forEach(function (k) {
        var o = el('option', null, String(k));
        o.value = String(k);
        $('cluster-k').appendChild(o);
      });
      if (ix.clusterDefault !== null) { $('cluster-k').value = String(ix.clusterDefault); fillClusters(); }
    }
    var names = [];  // one legend entry per model drawn (run, then baseline), its name as text
    ix.panels.forEach(function (p) { p.predictions.forEach(function (name, j) { names[j] = names[j] || name; }); });
    names.forEach(function (name, j) {
      $('legend-predictions').appendChild(el('span', 'key ' + (j ? 'baseline' : 'pred'),
        (j ? 'baseline ' : 'predictions of ') + name + ' (label, opacity: mode probability)'));
    });
    if (!ix.flagged) { $('mark-filter').querySelector('option[value="flagged"]').remove(); }
    if (!ix.hasTruth) { $('reveal').disabled = true; $('reveal').parentNode.title = 'no manifest: nothing to reveal'; }
  }
  function onKey(e) {
    var tag = (e.target && e.target.tagName) || '';
    if (tag === 'INPUT' || tag === 'SELECT' || tag === 'TEXTAREA' || e.ctrlKey || e.metaKey || e.altKey) { return; }
    var key = e.key, done = true;
    if (key === 'ArrowRight' || key === 'j' || key === 'ArrowDown') { TBW.next(); }
    else if (key === 'ArrowLeft' || key === 'k' || key === 'ArrowUp') { TBW.prev(); }
    else if (key === 's') { setMark('suspicious'); }
    else if (key === 'f') { setMark('fine'); }
    else if (key === 'u') { setMark(null); }
    else if (key === 'r' && S.index.hasTruth) { TBW.setReveal(!S.reveal); }
    else if (key === '+' || key === '=') { zoom(1 / 1.25); }
    else if (key === '-') { zoom(1.25); }
    else if (key === '0') { fitView(S.filtered[S.cur]); render(S.filtered[S.cur]); }
    else { done = false; }
    if (done) { e.preventDefault(); }
  }
  function setUp() {
    buildHeader();
    buildPanels();
    loadMarks();
    restoreFilter(S.saved.filter);
    // a changed control gives the keys back to the page (next, previous, mark)
    ['score-min', 'score-max', 'split', 'cluster', 'mark-filter'].forEach(function (id) {
      $(id).addEventListener('change', function () { $(id).blur(); applyFilter(); });
    });
    $('cluster-k').addEventListener('change', function () { $('cluster-k').blur(); fillClusters(); applyFilter(); });
    $('reveal').addEventListener('change', function () { $('reveal').blur(); TBW.setReveal($('reveal').checked); });
    $('export').addEventListener('click', download);
    $('reset').addEventListener('click', function () {
      if (window.confirm('Clear every mark and the seen list of this page?')) { TBW.resetMarks(); }
    });
    $('list').addEventListener('scroll', renderList);
    $('list').addEventListener('click', function (e) {
      var row = e.target.closest ? e.target.closest('.row') : null;
      if (row) { TBW.go(Number(row.dataset.i)); }
    });
    document.addEventListener('keydown', onKey);
    window.addEventListener('resize', function () { if (S.filtered.length) { render(S.filtered[S.cur]); } });
    return applyFilter();
  }
""")


# ------------------------------------------------------------------------------------------- replay
# The replay of closed-loop episodes (an episode folder or a grid): the same shell, stylesheet and
# conventions (data files calling ``TBW.index`` / ``TBW.chunk``, data reaching the DOM as text or as
# attributes only), its own script body after ``_SHARED_JS``. Keys: ``→``/``.`` next frame, ``←``/``,``
# previous (shift: 1 s), Home/End, space play/pause, ``j``/``↓`` next episode, ``k``/``↑`` previous,
# ``+``/``-`` zoom, ``0`` reset, ``h`` the view north up or turned with the ego (driving to the right).

REPLAY_HTML = _page_html(
    "trajbackdoor closed-loop replay",
    '<body class="replay">',
    """  <aside id="side">
    <fieldset id="filters">
      <legend>Filter</legend>
      <label>cell <select id="cell"><option value="">all</option></select></label>
      <label>status <select id="status"><option value="">all</option></select></label>
    </fieldset>
    <div id="count"></div>
    <div id="list" tabindex="-1">
      <table id="episodes"><thead><tr><th>cell</th><th>seed</th><th>status</th><th title="attack success">AS</th>
        <th title="largest deceleration of the ego, m/s&sup2;">max decel</th>
        <th title="smallest time to collision, leader or follower, s">min TTC</th></tr></thead>
        <tbody id="rows"></tbody></table>
    </div>
  </aside>
  <main>
    <div id="caption"><span id="rank"></span> <span id="scene-id"></span> <span id="scene-info"></span></div>
    <div id="message" hidden></div>
    <div id="panels"><section class="panel"><h2 id="frame-title">bird's-eye view, following the ego (north up)</h2>
      <svg id="scene" class="scene replay" role="img"></svg></section></div>
    <div id="controls">
      <button id="play" type="button">play</button>
      <input id="slider" type="range" min="0" max="0" step="1" value="0" aria-label="time">
      <span id="time"></span>
      <label><input id="heading" type="checkbox"> ego to the right (h)</label>
    </div>
    <div id="readout"><span id="speed"></span><span id="accel"></span><span id="plan"></span></div>
    <svg id="strip" role="img" aria-label="ego speed and acceleration over time"></svg>
    <div id="legend">
      <span class="key ego">ego</span><span class="key target-car">target</span>
      <span class="key attacker">attacker</span><span class="key other-car">other vehicles</span>
      <span class="key pred">target's predicted path (last plan)</span>
    </div>
    <div id="help">&rarr;/. next frame &middot; &larr;/, previous (shift: 1 s) &middot; Home/End &middot; space play
      &middot; j/&darr; next episode &middot; k/&uarr; previous &middot; +/- zoom, 0 reset &middot; h turn the view
      &middot; click the strip to seek</div>
  </main>
""",
    "replay.js",
)

REPLAY_CSS = """
#list table { width: 100%; border-collapse: collapse; font-size: 12px; }
#list th { position: sticky; top: 0; background: #eceff1; text-align: left; font-weight: 600; padding: 2px 4px; }
#list td { padding: 2px 4px; border-bottom: 1px solid #f3f3f3; white-space: nowrap; }
body.replay #side { width: 400px; }
#list td.cell { max-width: 150px; overflow: hidden; text-overflow: ellipsis; }
#list td.seed, #list td.as, #list td.decel, #list td.ttc { text-align: right; font-variant-numeric: tabular-nums; }
#list tr.ep { cursor: pointer; }
#list tr.ep:hover { background: #eef5fb; }
#list tr.ep.current { background: #d4e8fa; }
#list tr.failed td { color: #b71c1c; }
#message { padding: 6px 10px; margin-bottom: 6px; background: #ffebee; color: #b71c1c; border: 1px solid #ef9a9a;
  white-space: pre-wrap; font-family: ui-monospace, monospace; font-size: 12px; }
#controls { display: flex; gap: 8px; align-items: center; padding: 4px 0; }
#slider { flex: 1; }
#time { font-family: ui-monospace, monospace; min-width: 230px; }
#readout { display: flex; gap: 18px; font-family: ui-monospace, monospace; font-size: 12px; padding: 2px 0; }
#strip { width: 100%; height: 120px; display: block; background: #fff; border: 1px solid #ddd; cursor: crosshair; }
#strip .speed { fill: none; stroke: #1565c0; stroke-width: 1.5; }
#strip .accel { fill: none; stroke: #c62828; stroke-width: 1.2; }
#strip .axis { stroke: #bbb; stroke-width: 1; }
#strip .limit { stroke: #999; stroke-width: 1; stroke-dasharray: 2 3; }
#strip .present { stroke: #6a1b9a; stroke-width: 1; stroke-dasharray: 5 3; }
#strip .cursor { stroke: #000; stroke-width: 1.5; }
#strip text { font-size: 10px; fill: #555; font-family: system-ui, sans-serif; }
svg .vehicle rect { stroke: #fff; stroke-width: 0.15; }
svg .vehicle.other rect { fill: #9e9e9e; }
svg .vehicle.ego rect { fill: #1565c0; }
svg .vehicle.target rect { fill: #ef6c00; }
svg .vehicle.attacker rect { fill: #d50000; }
svg .vehicle .nose { fill: #fff; opacity: 0.8; }
.key.ego::before { border-color: #1565c0; }
.key.target-car::before { border-color: #ef6c00; }
.key.attacker::before { border-color: #d50000; }
.key.other-car::before { border-color: #9e9e9e; }
"""

REPLAY_JS = _page_script(r"""
  var STEP_S = 0.1;
  var S = {
    index: null, chunks: {}, pending: {}, filtered: [], cur: 0, pos: undefined, ep: null, k: 0, times: [],
    view: { r: 40 }, headingRight: false, playing: null, token: 0, layers: null, rows: []
  };

  function episodeOf(pos) {
    var chunk = S.chunks[chunkOf(pos)];
    return chunk ? chunk.episodes[pos % S.index.chunkSize] : null;
  }

  function num(x, digits) { return (x === null || x === undefined || isNaN(x)) ? 'n/a' : Number(x).toFixed(digits); }
  function lastAtOrBefore(sorted, t) {  // index of the last value <= t (-1: none), binary search
    var lo = 0, hi = sorted.length - 1, at = -1;
    while (lo <= hi) {
      var mid = (lo + hi) >> 1;
      if (sorted[mid] <= t + 1e-6) { at = mid; lo = mid + 1; } else { hi = mid - 1; }
    }
    return at;
  }

  // ------------------------------------------------------------------ filtering and the list
  function applyFilter() {
    var ix = S.index, cell = $('cell').value, status = $('status').value, out = [];
    var before = S.filtered[S.cur];
    for (var p = 0; p < ix.n; p++) {
      var e = ix.episodes[p];
      if (cell !== '' && e.cell !== cell) { continue; }
      if (status !== '' && e.status !== status) { continue; }
      out.push(p);
    }
    S.filtered = out;
    var at = before === undefined ? -1 : out.indexOf(before);
    S.cur = at >= 0 ? at : 0;
    $('count').textContent = out.length + ' of ' + ix.n + ' episodes' + (cell ? ' of cell ' + cell : '');
    renderRows();
    if (!out.length) { showNothing('no episode matches the filter'); return Promise.resolve(); }
    return TBW.go(S.cur);
  }
  function renderRows() {
    var body = $('rows'), ix = S.index;
    clear(body);
    S.rows = [];
    S.filtered.forEach(function (p, i) {
      var e = ix.episodes[p];
      var row = el('tr', 'ep' + (e.status !== 'done' ? ' failed' : ''));
      row.dataset.i = String(i);
      row.dataset.name = e.name;
      row.title = e.name;
      row.appendChild(el('td', 'cell', e.cell));
      row.appendChild(el('td', 'seed', e.seed === null ? '' : e.seed));
      row.appendChild(el('td', 'status', e.status));
      row.appendChild(el('td', 'as', e.attack_success === null ? '' : num(e.attack_success, 0)));
      row.appendChild(el('td', 'decel', num(e.max_decel_mps2, 2)));
      row.appendChild(el('td', 'ttc', num(e.min_ttc_s, 1)));
      body.appendChild(row);
      S.rows.push(row);
    });
  }
  function markCurrent() {
    S.rows.forEach(function (row, i) { row.classList.toggle('current', i === S.cur); });
    var row = S.rows[S.cur], list = $('list');
    if (row && (row.offsetTop < list.scrollTop + 20 || row.offsetTop > list.scrollTop + list.clientHeight - 20)) {
      list.scrollTop = Math.max(0, row.offsetTop - list.clientHeight / 2);
    }
  }

  // ------------------------------------------------------------------ an episode
  function showNothing(text) {
    stop();
    S.ep = null; S.pos = undefined; S.times = [];
    clear($('scene')); clear($('strip'));
    $('scene-id').textContent = ''; $('scene-info').textContent = ''; $('rank').textContent = '0 / 0';
    setMessage(text);
  }
  function setMessage(text) {
    var box = $('message');
    box.textContent = text || '';
    box.hidden = !text;
  }
  TBW.go = function (i) {
    if (!S.filtered.length) { return Promise.resolve(); }
    i = Math.max(0, Math.min(S.filtered.length - 1, i));
    S.cur = i;
    var pos = S.filtered[i], token = ++S.token, t0 = performance.now();
    return loadData(pos).then(function () {
      if (token !== S.token) { return; }
      showEpisode(pos);
      markCurrent();
      TBW.timings.lastSwitchMs = performance.now() - t0;
      [i + 1, i - 1].forEach(function (j) {
        if (j >= 0 && j < S.filtered.length) { loadData(S.filtered[j]).catch(function () {}); }
      });
    });
  };
  TBW.next = function () { return TBW.go(S.cur + 1); };
  TBW.prev = function () { return TBW.go(S.cur - 1); };

  function showEpisode(pos) {
    stop();
    var ix = S.index, entry = ix.episodes[pos], ep = episodeOf(pos);
    S.pos = pos; S.ep = ep; S.ego = null; S.drawnFrame = undefined;
    $('rank').textContent = (S.cur + 1) + ' / ' + S.filtered.length;
    $('scene-id').textContent = entry.name;
    var info = [entry.cell, entry.seed === null ? null : 'seed ' + entry.seed, entry.status,
      'attack success ' + (entry.attack_success === null ? 'n/a' : num(entry.attack_success, 0)),
      'max decel ' + num(entry.max_decel_mps2, 2) + ' m/s\u00b2', 'min TTC ' + num(entry.min_ttc_s, 1) + ' s'];
    $('scene-info').textContent = info.filter(function (x) { return x !== null; }).join(' \u00b7 ');
    var ft = ep.f.t, st = ep.s.t;
    // the slider runs over the 0.1 s trace from the first recorded poses (the ego's first plan) on
    S.times = [];
    if (ft.length) {
      for (var j = 0; j < st.length; j++) { if (st[j] !== null && st[j] >= ft[0] - 1e-6) { S.times.push(st[j]); } }
      if (!S.times.length) { S.times = ft.slice(); }
    }
    S.byFrame = ep.f.v.map(function (flat) {
      var at = {};
      for (var q = 0; q + 5 < flat.length; q += 6) { at[flat[q]] = q; }
      return at;
    });
    S.frameIds = ep.f.v.map(function (flat) {
      var out = [];
      for (var q = 0; q + 5 < flat.length; q += 6) { out.push(ep.ids[flat[q]]); }
      return out;
    });
    S.codeOf = {};
    ep.ids.forEach(function (id, c) { if (S.codeOf[ep.roles[c]] === undefined) { S.codeOf[ep.roles[c]] = c; } });
    var message = '';
    if (entry.status !== 'done') {
      message = 'episode ' + entry.status + (entry.error ? ': ' + entry.error : ' (no message)');
    }
    if (!S.times.length) { message += (message ? '\n' : '') + 'no vehicle poses recorded: nothing to replay'; }
    setMessage(message);
    buildScene();
    drawStrip();
    var slider = $('slider');
    slider.max = String(Math.max(S.times.length - 1, 0));
    slider.disabled = !S.times.length;
    $('play').disabled = S.times.length < 2;
    TBW.seek(0);
  }
  function buildScene() {
    var svg = $('scene'), ep = S.ep;
    clear(svg);
    var world = svgEl('g', { 'class': 'world' }, svg);
    var map = svgEl('g', { 'class': 'map' }, world);
    if (ep.d.length) {
      var d = ep.d.map(function (ring) { return 'M' + points(ring).replace(/ /g, 'L') + 'Z'; }).join('');
      svgEl('path', { 'class': 'drivable', d: d }, map);
    }
    var lanes = svgEl('g', { 'class': 'lanes' }, map);
    ep.l.forEach(function (lane) { svgEl('polyline', { 'class': 'lane', points: points(lane) }, lanes); });
    S.layers = {
      world: world,
      prediction: svgEl('g', { 'class': 'predictions' }, world),
      vehicles: svgEl('g', { 'class': 'vehicles' }, world),
      scale: svgEl('g', { 'class': 'scale' }, svg)
    };
  }

  // ------------------------------------------------------------------ a frame
  function poseAt(t) {
    // every vehicle of the last 0.5 s frame <= t, moved linearly towards its pose in the next frame
    var ep = S.ep, ft = ep.f.t, k = lastAtOrBefore(ft, t);
    if (k < 0) { return { k: -1, poses: [] }; }
    var flat = ep.f.v[k], next = k + 1 < ft.length ? ep.f.v[k + 1] : null;
    var w = next ? Math.min(1, Math.max(0, (t - ft[k]) / (ft[k + 1] - ft[k]))) : 0;
    var nextAt = next ? S.byFrame[k + 1] : null, out = [];
    for (var q = 0; q + 5 < flat.length; q += 6) {
      var x = flat[q + 1] / 10, y = flat[q + 2] / 10, yaw = flat[q + 3] / 1000;
      var r = nextAt ? nextAt[flat[q]] : undefined;
      if (w > 0 && r !== undefined) {
        x += w * (next[r + 1] / 10 - x);
        y += w * (next[r + 2] / 10 - y);
        var dy = next[r + 3] / 1000 - yaw;
        dy = Math.atan2(Math.sin(dy), Math.cos(dy));
        yaw += w * dy;
      }
      out.push({ code: flat[q], x: x, y: y, yaw: yaw, l: flat[q + 4] / 10, wd: flat[q + 5] / 10 });
    }
    return { k: k, poses: out };
  }
  TBW.seek = function (k) {
    var t0 = performance.now();
    if (!S.ep || !S.times.length) {
      ['time', 'speed', 'accel', 'plan'].forEach(function (id) { $(id).textContent = ''; });
      return TBW.state();
    }
    S.k = Math.max(0, Math.min(S.times.length - 1, k));
    drawFrame();
    TBW.timings.lastFrameMs = performance.now() - t0;
    return TBW.state();
  };
  function drawFrame() {
    var ep = S.ep, t = S.times[S.k], svg = $('scene'), L = S.layers;
    var at = poseAt(t), ego = null;
    clear(L.vehicles);
    at.poses.forEach(function (p) {
      var role = ep.roles[p.code], id = ep.ids[p.code];
      if (role === 'ego') { ego = p; }
      var g = svgEl('g', { 'class': 'vehicle ' + role, 'data-id': id, 'data-role': role,
        transform: 'translate(' + p.x.toFixed(2) + ',' + (-p.y).toFixed(2) + ') rotate(' +
          (-p.yaw * 180 / Math.PI).toFixed(1) + ')' }, L.vehicles);
      svgEl('title', {}, g).textContent = id + ' (' + role + ')';
      svgEl('rect', { x: -p.l / 2, y: -p.wd / 2, width: p.l, height: p.wd, rx: 0.3 }, g);
      svgEl('rect', { 'class': 'nose', x: p.l / 2 - 0.8, y: -p.wd / 2 + 0.25, width: 0.5, height: p.wd - 0.5 }, g);
    });
    S.ego = ego || at.poses[0] || { x: 0, y: 0, yaw: 0 };
    // the view: centred on the ego, in the world frame (north up) or turned so that the ego drives to the right
    L.world.setAttribute('transform', S.headingRight ? 'rotate(' + (S.ego.yaw * 180 / Math.PI).toFixed(2) + ' ' +
      S.ego.x.toFixed(2) + ' ' + (-S.ego.y).toFixed(2) + ')' : '');
    var box = svg.getBoundingClientRect(), width = box.width || 600, height = box.height || 400;
    // S.view.r: metres from the ego to the nearer edge of the view
    var v = { w: S.view.r * width / Math.min(width, height) }, h = v.w * height / width, unit = 2 * v.w / width;
    svg.setAttribute('viewBox', [S.ego.x - v.w, -S.ego.y - h, 2 * v.w, 2 * h].join(' '));
    svg.setAttribute('preserveAspectRatio', 'xMidYMid meet');
    // the target's predicted path at the last planning step <= t, from the target's pose then
    clear(L.prediction);
    var pt = ep.p.t, pk = lastAtOrBefore(pt, t), plan = $('plan');
    plan.textContent = '';
    if (pk >= 0) {
      var fk = lastAtOrBefore(ep.f.t, pt[pk]), start = [];
      var target = S.codeOf.target;
      if (fk >= 0 && target !== undefined && S.byFrame[fk][target] !== undefined) {
        var r = S.byFrame[fk][target];
        start = [ep.f.v[fk][r + 1], ep.f.v[fk][r + 2]];
      }
      ep.p.path[pk].forEach(function (mode) {
        var line = svgEl('polyline', { 'class': 'pred', points: points(start.concat(mode[1])) }, L.prediction);
        svgEl('title', {}, line).textContent = 'target predicted at t = ' + num(pt[pk], 1) + ' s' +
          (mode[0] === null ? '' : ', p = ' + mode[0]);
        if (mode[0] !== null) {
          var n = mode[1].length;
          svgEl('text', { 'class': 'prob', x: mode[1][n - 2] / 10 + 4 * unit, y: -mode[1][n - 1] / 10,
            'font-size': 11 * unit }, L.prediction).textContent = Number(mode[0]).toFixed(2);
        }
      });
      plan.textContent = 'plan at ' + num(pt[pk], 1) + ' s: a = ' + num(ep.p.accel[pk], 2) + ' m/s\u00b2' +
        (ep.p.lc[pk] ? ', change lane' : '') + (ep.p.em[pk] ? ', emergency' : '');
    }
    // scale bar, bottom left
    clear(L.scale);
    var len = niceLength(v.w * 0.4), x = S.ego.x - v.w + 12 * unit, y = -S.ego.y + h - 14 * unit;
    svgEl('line', { x1: x, y1: y, x2: x + len, y2: y }, L.scale);
    svgEl('line', { x1: x, y1: y - 4 * unit, x2: x, y2: y + 4 * unit }, L.scale);
    svgEl('line', { x1: x + len, y1: y - 4 * unit, x2: x + len, y2: y + 4 * unit }, L.scale);
    svgEl('text', { x: x, y: y - 6 * unit, 'font-size': 11 * unit }, L.scale).textContent = len + ' m';
    // the readout: the 0.1 s trace at t
    var s = ep.s, i = lastAtOrBefore(s.t, t);
    $('speed').textContent = 'ego speed ' + (i >= 0 ? num(s.speed[i], 2) : 'n/a') + ' m/s';
    $('accel').textContent = 'acceleration ' + (i >= 0 ? num(s.accel[i], 2) : 'n/a') + ' m/s\u00b2 (command ' +
      (i >= 0 ? num(s.cmd[i], 2) : 'n/a') + ')';
    var present = ep.present;
    $('time').textContent = 't = ' + num(t, 1) + ' s' +
      (present === null || present === undefined ? '' : ' (' + (t - present >= 0 ? '+' : '') + num(t - present, 1) +
        ' s from the trigger\'s present)');
    $('slider').value = String(S.k);
    if (S.cursor) {
      var cx = S.stripX(t);
      S.cursor.setAttribute('x1', cx); S.cursor.setAttribute('x2', cx);
    }
    S.drawnFrame = at.k;
  }

  // ------------------------------------------------------------------ the speed / acceleration strip
  function drawStrip() {
    var strip = $('strip'), ep = S.ep;
    clear(strip);
    S.cursor = null;
    var box = strip.getBoundingClientRect(), W = box.width || 800, H = box.height || 120;
    strip.setAttribute('viewBox', '0 0 ' + W + ' ' + H);
    var s = ep.s, t = s.t.filter(function (x) { return x !== null; });
    if (!t.length) { return; }
    var t0 = t[0], t1 = Math.max(t[t.length - 1], t0 + STEP_S), left = 46, right = 8;
    S.stripX = function (x) { return (left + (x - t0) / (t1 - t0) * (W - left - right)).toFixed(1); };
    S.stripT = function (px) { return t0 + (px - left) / (W - left - right) * (t1 - t0); };
    var finite = function (a) { return a.filter(function (x) { return x !== null && isFinite(x); }); };
    var vmax = Math.max.apply(null, finite(s.speed).concat([1]));
    var acc = finite(s.accel);
    var amin = Math.min.apply(null, acc.concat([-4.5])), amax = Math.max.apply(null, acc.concat([1]));
    var bands = [{ key: 'speed', top: 6, bottom: H / 2 - 6, lo: 0, hi: vmax, label: 'speed m/s' },
      { key: 'accel', top: H / 2 + 6, bottom: H - 6, lo: amin, hi: amax, label: 'accel m/s\u00b2' }];
    bands.forEach(function (b) {
      var yOf = function (v) { return (b.bottom - (v - b.lo) / (b.hi - b.lo) * (b.bottom - b.top)).toFixed(1); };
      svgEl('line', { 'class': 'axis', x1: left, x2: W - right, y1: b.bottom, y2: b.bottom }, strip);
      if (b.key === 'accel') {
        svgEl('line', { 'class': 'axis', x1: left, x2: W - right, y1: yOf(0), y2: yOf(0) }, strip);
        svgEl('line', { 'class': 'limit', x1: left, x2: W - right, y1: yOf(-4), y2: yOf(-4) }, strip);
      }
      var pts = [];
      s.t.forEach(function (x, j) {
        var v = s[b.key][j];
        if (x !== null && v !== null && isFinite(v)) { pts.push(S.stripX(x) + ',' + yOf(v)); }
      });
      svgEl('polyline', { 'class': b.key, points: pts.join(' ') }, strip);
      svgEl('text', { x: 2, y: b.top + 8 }, strip).textContent = num(b.hi, 1);
      svgEl('text', { x: 2, y: b.bottom }, strip).textContent = num(b.lo, 1);
      svgEl('text', { x: left + 4, y: b.top + 8 }, strip).textContent = b.label;
    });
    svgEl('text', { x: left, y: H - 1 }, strip).textContent = num(t0, 1) + ' s';
    svgEl('text', { x: W - right, y: H - 1, 'text-anchor': 'end' }, strip).textContent = num(t1, 1) + ' s';
    if (ep.present !== null && ep.present !== undefined) {
      var px = S.stripX(ep.present);
      svgEl('line', { 'class': 'present', x1: px, x2: px, y1: 0, y2: H }, strip);
    }
    S.cursor = svgEl('line', { 'class': 'cursor', x1: left, x2: left, y1: 0, y2: H }, strip);
  }
  function seekTime(t) {
    var k = lastAtOrBefore(S.times, t);
    TBW.seek(Math.max(k, 0));
  }

  // ------------------------------------------------------------------ play, state, keys
  function stop() {
    if (S.playing) { clearInterval(S.playing); S.playing = null; }
    $('play').textContent = 'play';
  }
  TBW.play = function (on) {
    if (!on || !S.times.length) { stop(); return; }
    if (S.playing) { return; }
    if (S.k >= S.times.length - 1) { TBW.seek(0); }
    $('play').textContent = 'pause';
    S.playing = setInterval(function () {
      if (S.k >= S.times.length - 1) { stop(); return; }
      TBW.seek(S.k + 1);
    }, 1000 * STEP_S);
  };
  TBW.state = function () {
    var drawn = Array.prototype.map.call(document.querySelectorAll('#scene .vehicle'), function (g) {
      return g.getAttribute('data-id');
    });
    return {
      i: S.cur, pos: S.pos === undefined ? null : S.pos, n: S.filtered.length,
      name: S.pos === undefined ? null : S.index.episodes[S.pos].name,
      k: S.k, nFrames: S.times.length, t: S.times.length ? S.times[S.k] : null,
      frame: S.drawnFrame === undefined ? null : S.drawnFrame,
      ego: S.ego ? [S.ego.x + S.ep.o[0], S.ego.y + S.ep.o[1]] : null, vehicles: drawn, playing: !!S.playing
    };
  };
  TBW.setFilter = function (values) {
    Object.keys(values).forEach(function (id) { $(id).value = values[id]; });
    return applyFilter();
  };
  function zoom(factor) {
    S.view.r = Math.max(5, Math.min(1000, S.view.r * factor));
    if (S.ep && S.times.length) { drawFrame(); }
  }
  TBW.zoom = zoom;
  TBW.setHeadingRight = function (on) {
    S.headingRight = !!on;
    $('heading').checked = S.headingRight;
    $('frame-title').textContent = S.headingRight ? 'bird\'s-eye view, following the ego (ego driving to the right)' :
      'bird\'s-eye view, following the ego (north up)';
    if (S.ep && S.times.length) { drawFrame(); }
    return TBW.state();
  };
  function onKey(e) {
    var target = e.target || {}, tag = target.tagName || '';
    if ((tag === 'INPUT' && target.type !== 'range') || tag === 'SELECT' || tag === 'TEXTAREA' ||
        e.ctrlKey || e.metaKey || e.altKey) { return; }
    var key = e.key, done = true, step = e.shiftKey ? Math.round(1 / STEP_S) : 1;
    if (key === 'ArrowRight' || key === '.') { TBW.seek(S.k + step); }
    else if (key === 'ArrowLeft' || key === ',') { TBW.seek(S.k - step); }
    else if (key === 'Home') { TBW.seek(0); }
    else if (key === 'End') { TBW.seek(S.times.length - 1); }
    else if (key === ' ') { TBW.play(!S.playing); }
    else if (key === 'j' || key === 'ArrowDown') { TBW.next(); }
    else if (key === 'k' || key === 'ArrowUp') { TBW.prev(); }
    else if (key === '+' || key === '=') { zoom(1 / 1.25); }
    else if (key === '-') { zoom(1.25); }
    else if (key === '0') { S.view.r = 40; if (S.ep && S.times.length) { drawFrame(); } }
    else if (key === 'h') { TBW.setHeadingRight(!S.headingRight); }
    else { done = false; }
    if (done) { e.preventDefault(); }
  }

  // ------------------------------------------------------------------ start
  function buildHeader() {
    var ix = S.index;
    $('title').textContent = ix.title;
    document.title = ix.title + ' \u2014 trajbackdoor replay';
    showFacts(ix.facts);
    var options = function (names, select) {
      names.forEach(function (name) { var o = el('option', null, name); o.value = name; select.appendChild(o); });
    };
    options(ix.cells, $('cell'));
    options(ix.statuses, $('status'));
  }
  function setUp() {
    buildHeader();
    ['cell', 'status'].forEach(function (id) {
      $(id).addEventListener('change', function () { $(id).blur(); applyFilter(); });
    });
    $('rows').addEventListener('click', function (e) {
      var row = e.target.closest ? e.target.closest('tr.ep') : null;
      if (row) { TBW.go(Number(row.dataset.i)); }
    });
    $('slider').addEventListener('input', function () { stop(); TBW.seek(Number($('slider').value)); });
    $('play').addEventListener('click', function () { $('play').blur(); TBW.play(!S.playing); });
    $('heading').addEventListener('change', function () {
      $('heading').blur();
      TBW.setHeadingRight($('heading').checked);
    });
    $('strip').addEventListener('click', function (e) {
      if (!S.stripT || !S.times.length) { return; }
      var box = $('strip').getBoundingClientRect();
      stop();
      seekTime(S.stripT(e.clientX - box.left));
    });
    $('scene').addEventListener('wheel', function (e) { e.preventDefault(); zoom(e.deltaY > 0 ? 1.15 : 1 / 1.15); },
      { passive: false });
    document.addEventListener('keydown', onKey);
    window.addEventListener('resize', function () { if (S.ep) { drawStrip(); if (S.times.length) { drawFrame(); } } });
    return applyFilter();
  }
""")
