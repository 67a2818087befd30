// The CCTNet map viewer: plain JavaScript, no libraries, no build step. It talks only to the service that
// served it (the v1 API under /v1), sending the API key in the X-API-Key header. Everything it shows that
// came from the API is written with textContent or as SVG attributes, never as HTML.
"use strict";

const KEY_HEADER = "X-API-Key";
const KEY_STORAGE = "cctnet.viewer.apiKey";
const PAGE = 500; // the service's largest page (CCTNET_MAX_PAGE's default)
const SVG_NS = "http://www.w3.org/2000/svg";
const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                 "#bcbd22", "#17becf"];
const QUOTA_RETRIES = 5; // answers 429 (quota) waited out before giving up
const MARGIN = 0.06; // of the map's extent, around the keyframes
const ZOOM_STEP = 1.15;
const GRID_LINES = 8; // about this many grid steps across the visible map
const MIN_ASPECT = 6; // a range image is shown at most this many times wider than tall

const $ = (id) => document.getElementById(id);

const view = {
  key: "",
  map: null, // MapPublic
  keyframes: [], // KeyframePublic, id order
  byId: new Map(),
  closures: [], // ClosurePublic
  hits: [], // Hit of the last query
  selected: null, // keyframe id
  box: null, // the SVG viewBox [x, y, w, h]; y is -north (north up on screen)
  fitBox: null,
  radius: 1,
  ticket: 0, // counts map selections
};

// ------------------------------------------------------------------ the API
class ApiFailure extends Error {
  constructor(status, code, detail) {
    super(`${status} ${code}: ${detail}`);
    this.status = status;
    this.code = code;
  }
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

async function api(path, options = {}) {
  const headers = new Headers(options.headers || {});
  if (view.key) headers.set(KEY_HEADER, view.key);
  let response = await fetch(path, { ...options, headers });
  // a large map takes many pages: past the key's quota, wait as the service says and go on
  for (let tries = 0; response.status === 429 && tries < QUOTA_RETRIES; tries += 1) {
    const wait = Number(response.headers.get("Retry-After")) || 1;
    setStatus(`over this key's request quota: waiting ${wait} s ...`);
    await sleep(wait * 1000);
    response = await fetch(path, { ...options, headers });
  }
  if (!response.ok) {
    let code = "http_error";
    let detail = response.statusText;
    try {
      const body = await response.json();
      code = body.code || code;
      detail = body.detail || detail;
    } catch (_) { /* not the error envelope */ }
    throw new ApiFailure(response.status, code, detail);
  }
  return response;
}

async function apiJson(path, options) {
  return (await api(path, options)).json();
}

async function allPages(path) {
  const items = [];
  let cursor = null;
  do {
    const sep = path.includes("?") ? "&" : "?";
    const url = `${path}${sep}limit=${PAGE}` + (cursor ? `&cursor=${encodeURIComponent(cursor)}` : "");
    const page = await apiJson(url);
    items.push(...page.items);
    cursor = page.next_cursor;
  } while (cursor);
  return items;
}

const mapPath = (name) => `/v1/maps/${encodeURIComponent(name)}`;

// ------------------------------------------------------------------ status line
function setStatus(text, kind = "info") {
  const el = $("status");
  el.textContent = text;
  el.dataset.kind = kind;
}

function report(error) {
  if (error instanceof ApiFailure && error.status === 401) {
    setStatus(`${error.message} (enter a key above)`, "error");
  } else {
    setStatus(String(error.message || error), "error");
  }
  document.body.dataset.state = "error";
}

// ------------------------------------------------------------------ the key
function loadKey() {
  view.key = sessionStorage.getItem(KEY_STORAGE) || localStorage.getItem(KEY_STORAGE) || "";
  $("api-key").value = view.key;
  $("remember-key").checked = localStorage.getItem(KEY_STORAGE) !== null;
}

function saveKey(event) {
  event.preventDefault();
  view.key = $("api-key").value.trim();
  sessionStorage.setItem(KEY_STORAGE, view.key);
  if ($("remember-key").checked) localStorage.setItem(KEY_STORAGE, view.key);
  else localStorage.removeItem(KEY_STORAGE);
  loadMaps();
}

function forgetKey() {
  view.key = "";
  sessionStorage.removeItem(KEY_STORAGE);
  localStorage.removeItem(KEY_STORAGE);
  $("api-key").value = "";
  $("remember-key").checked = false;
  setStatus("key forgotten");
}

// ------------------------------------------------------------------ maps
async function loadMaps() {
  document.body.dataset.state = "loading";
  setStatus("loading maps ...");
  try {
    const maps = await allPages("/v1/maps");
    const list = $("map-list");
    list.replaceChildren();
    for (const m of maps) {
      const item = document.createElement("li");
      const button = document.createElement("button");
      button.type = "button";
      button.className = "map-button";
      button.dataset.map = m.name;
      const name = document.createElement("span");
      name.className = "map-name";
      name.textContent = m.name;
      const count = document.createElement("span");
      count.className = "muted";
      count.textContent = `${m.stats.keyframes} keyframes` + (m.needs_reembed ? " (needs re-embed)" : "");
      button.append(name, count);
      button.title = m.description || m.name;
      button.addEventListener("click", () => selectMap(m.name));
      item.append(button);
      list.append(item);
    }
    setStatus(maps.length ? `${maps.length} map(s)` : "no maps yet");
    document.body.dataset.state = "maps";
  } catch (error) {
    report(error);
  }
}

async function selectMap(name) {
  const ticket = ++view.ticket; // a later click wins over a slower earlier load
  document.body.dataset.state = "loading";
  setStatus(`loading ${name} ...`);
  try {
    const path = mapPath(name);
    const [map, keyframes, closures] = await Promise.all([
      apiJson(path), allPages(`${path}/keyframes`), allPages(`${path}/closures`)]);
    if (ticket !== view.ticket) return;
    view.map = map;
    view.keyframes = keyframes;
    view.byId = new Map(keyframes.map((k) => [k.id, k]));
    view.closures = closures;
    view.hits = [];
    view.selected = null;
    for (const b of document.querySelectorAll(".map-button")) {
      b.classList.toggle("active", b.dataset.map === name);
    }
    $("map-title").textContent = name;
    $("hit-list").replaceChildren();
    $("query-summary").textContent = "A scan file (KITTI .bin, PCD, PLY, npy) against the selected map.";
    clearKeyframe();
    fit();
    draw();
    setStatus(`${name}: ${keyframes.length} keyframes, ${closures.length} loop closures`);
    document.body.dataset.state = "map";
  } catch (error) {
    if (ticket === view.ticket) report(error);
  }
}

// ------------------------------------------------------------------ geometry
const xy = (kf) => [kf.pose.position[0], -kf.pose.position[1]]; // SVG y grows down: north is -y

function fit() {
  const pts = view.keyframes.map(xy);
  if (!pts.length) {
    view.fitBox = [-10, -10, 20, 20];
  } else {
    let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
    for (const [x, y] of pts) { // a loop, not Math.min(...xs): a large map would overflow the call stack
      x0 = Math.min(x0, x);
      x1 = Math.max(x1, x);
      y0 = Math.min(y0, y);
      y1 = Math.max(y1, y);
    }
    const extent = Math.max(x1 - x0, y1 - y0, 1);
    const pad = extent * MARGIN;
    view.fitBox = [x0 - pad, y0 - pad, x1 - x0 + 2 * pad, y1 - y0 + 2 * pad];
  }
  view.box = [...view.fitBox];
}

function matmul(a, b) {
  return a.map((row) => b[0].map((_, j) => row.reduce((sum, v, k) => sum + v * b[k][j], 0)));
}

// ------------------------------------------------------------------ drawing
function svgEl(tag, attrs, parent) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  if (parent) parent.append(el);
  return el;
}

function titled(el, text) {
  svgEl("title", {}, el).textContent = text;
  return el;
}

function colours() {
  const field = $("colour-by").value;
  const groups = [...new Set(view.keyframes.map((k) => k[field]))].sort();
  const of = new Map(groups.map((g, i) => [g, PALETTE[i % PALETTE.length]]));
  return { field, groups, of };
}

function niceStep(span) {
  // 1, 2 or 5 times a power of ten, at least GRID_LINES steps across the span
  const raw = span / GRID_LINES;
  const power = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5].map((m) => m * power).filter((s) => s <= raw).pop();
}

function drawGrid() {
  const layer = $("layer-grid");
  layer.replaceChildren();
  if (!view.map) return;
  const svg = $("trajectory");
  const r = svg.getBoundingClientRect();
  // the visible area: the viewBox grown to the element's aspect ("xMidYMid meet")
  const s = Math.max(view.box[2] / Math.max(r.width, 1), view.box[3] / Math.max(r.height, 1));
  const w = r.width * s;
  const h = r.height * s;
  const x0 = view.box[0] + view.box[2] / 2 - w / 2;
  const y0 = view.box[1] + view.box[3] / 2 - h / 2;
  const step = niceStep(Math.max(w, h));
  if (!(step > 0) || !Number.isFinite(step)) return; // the map is not on screen (no size)
  for (let x = Math.ceil(x0 / step) * step; x <= x0 + w; x += step) {
    svgEl("line", { class: "grid", x1: x, y1: y0, x2: x, y2: y0 + h }, layer);
  }
  for (let y = Math.ceil(y0 / step) * step; y <= y0 + h; y += step) {
    svgEl("line", { class: "grid", x1: x0, y1: y, x2: x0 + w, y2: y }, layer);
  }
  $("grid-label").textContent = `grid ${step >= 1 ? step : step.toPrecision(1)} m`;
}

function applyBox(rescale = true) {
  const svg = $("trajectory");
  svg.setAttribute("viewBox", view.box.join(" "));
  drawGrid();
  if (!rescale) return; // a pan keeps the scale: nothing to resize
  // marks keep their size on screen: the radius follows the zoom
  const scale = view.box[2] / Math.max(svg.clientWidth || 800, 1);
  view.radius = 5 * scale;
  for (const c of svg.querySelectorAll("circle.keyframe")) {
    c.setAttribute("r", c.classList.contains("selected") ? 2 * view.radius : view.radius);
  }
  for (const c of svg.querySelectorAll("circle.hit")) c.setAttribute("r", 2.6 * view.radius);
  for (const t of svg.querySelectorAll("text.hit-rank")) t.setAttribute("font-size", 12 * scale);
  for (const m of svg.querySelectorAll("path.query-mark")) m.setAttribute("d", cross(m.dataset.x, m.dataset.y));
}

function cross(x, y) {
  const s = 3 * view.radius;
  x = Number(x);
  y = Number(y);
  return `M${x - s},${y - s}L${x + s},${y + s}M${x - s},${y + s}L${x + s},${y - s}`;
}

function draw() {
  const svg = $("trajectory");
  const { field, groups, of } = colours();
  const paths = $("layer-paths");
  const marks = $("layer-keyframes");
  const links = $("layer-closures");
  paths.replaceChildren();
  marks.replaceChildren();
  links.replaceChildren();
  applyBox();

  // one polyline per group, in keyframe order (insertion order is the driving order of a session)
  for (const g of groups) {
    const pts = view.keyframes.filter((k) => k[field] === g).map((k) => xy(k).join(","));
    if (pts.length > 1) {
      svgEl("polyline", { class: "path", points: pts.join(" "), stroke: of.get(g), "data-group": g }, paths);
    }
  }
  for (const k of view.keyframes) {
    const [x, y] = xy(k);
    const c = svgEl("circle", { class: "keyframe", cx: x, cy: y, r: view.radius, fill: of.get(k[field]),
                                "data-id": k.id }, marks);
    titled(c, `keyframe ${k.id}  session ${k.session_id || "-"}  robot ${k.robot_id || "-"}  t=${k.timestamp}`);
  }
  let drawnClosures = 0;
  if ($("show-closures").checked) {
    for (const lc of view.closures) {
      const a = view.byId.get(lc.keyframe_id);
      const b = view.byId.get(lc.matched_keyframe_id);
      if (!a || !b) continue;
      const [x1, y1] = xy(a);
      const [x2, y2] = xy(b);
      const line = svgEl("line", { class: "closure", x1, y1, x2, y2, "data-id": lc.id }, links);
      const rel = lc.relative_pose;
      titled(line, `loop closure ${lc.id}: keyframe ${lc.keyframe_id} -> ${lc.matched_keyframe_id}, ` +
                   `overlap ${rel.verified_overlap.toFixed(2)}, yaw ${rel.yaw_deg.toFixed(1)} deg`);
      drawnClosures += 1;
    }
  }
  svg.dataset.keyframes = String(view.keyframes.length);
  svg.dataset.closures = String(drawnClosures);
  drawLegend(field, groups, of);
  drawHits();
  markSelected();
  $("map-summary").textContent = view.map
    ? `${view.keyframes.length} keyframes in ${groups.length} ${field === "session_id" ? "session" : "robot"}(s), ` +
      `${view.closures.length} loop closures. Scroll to zoom, drag to pan, double-click to fit.`
    : "";
}

function drawLegend(field, groups, of) {
  const legend = $("legend");
  legend.replaceChildren();
  for (const g of groups) {
    const item = document.createElement("span");
    item.className = "legend-item";
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.background = of.get(g);
    const label = document.createElement("span");
    label.textContent = g || `(no ${field === "session_id" ? "session" : "robot"})`;
    item.append(swatch, label);
    legend.append(item);
  }
  if (view.closures.length) {
    const item = document.createElement("span");
    item.className = "legend-item";
    const swatch = document.createElement("span");
    swatch.className = "swatch closure-swatch";
    const label = document.createElement("span");
    label.textContent = "loop closure";
    item.append(swatch, label);
    legend.append(item);
  }
}

function drawHits() {
  const layer = $("layer-hits");
  const query = $("layer-query");
  layer.replaceChildren();
  query.replaceChildren();
  let placed = null;
  view.hits.forEach((h, rank) => {
    const kf = view.byId.get(h.keyframe_id);
    if (!kf) return;
    const [x, y] = xy(kf);
    const ring = svgEl("circle", { class: h.accepted ? "hit accepted" : "hit", cx: x, cy: y,
                                   r: 2.6 * view.radius, "data-id": h.keyframe_id, "data-rank": rank + 1 }, layer);
    titled(ring, `hit ${rank + 1}: keyframe ${h.keyframe_id}, similarity ${h.similarity.toFixed(3)}` +
                 (h.verified ? `, overlap ${h.overlap_estimate.toFixed(2)}` : "") + (h.accepted ? ", accepted" : ""));
    const label = svgEl("text", { class: "hit-rank", x: x + 2.8 * view.radius, y: y - 2.8 * view.radius }, layer);
    label.textContent = String(rank + 1);
    if (!placed && h.accepted && h.relative_pose) {
      // where the verified registration puts the query's sensor: keyframe pose @ keyframe_T_query
      const world = matmul(kf.pose.matrix, h.relative_pose.matrix);
      placed = { x: world[0][3], y: -world[1][3], from: [x, y] };
    }
  });
  if (placed) {
    svgEl("line", { class: "query-link", x1: placed.from[0], y1: placed.from[1], x2: placed.x, y2: placed.y }, query);
    titled(svgEl("path", { class: "query-mark", "data-x": placed.x, "data-y": placed.y,
                           d: cross(placed.x, placed.y) }, query), "the query, placed by its best accepted hit");
  }
  $("trajectory").dataset.hits = String(view.hits.length);
}

function markSelected() {
  for (const c of document.querySelectorAll("circle.keyframe")) {
    const on = Number(c.dataset.id) === view.selected;
    c.classList.toggle("selected", on);
    c.setAttribute("r", on ? 2 * view.radius : view.radius);
    if (on) c.parentNode.append(c); // on top
  }
}

// ------------------------------------------------------------------ one keyframe
function clearKeyframe() {
  const img = $("range-image");
  if (img.src) URL.revokeObjectURL(img.src);
  img.removeAttribute("src");
  img.hidden = true;
  delete img.dataset.keyframe;
  $("range-caption").textContent = "";
  $("keyframe-details").replaceChildren();
  $("keyframe-hint").hidden = false;
}

function detail(list, term, value) {
  const dt = document.createElement("dt");
  dt.textContent = term;
  const dd = document.createElement("dd");
  dd.textContent = value;
  list.append(dt, dd);
}

async function selectKeyframe(id) {
  const kf = view.byId.get(id);
  if (!kf || !view.map) return;
  view.selected = id;
  markSelected();
  clearKeyframe();
  $("keyframe-hint").hidden = true;
  const list = $("keyframe-details");
  const p = kf.pose.position;
  detail(list, "id", String(kf.id));
  detail(list, "session", kf.session_id || "-");
  detail(list, "robot", kf.robot_id || "-");
  detail(list, "time", String(kf.timestamp));
  detail(list, "position", p.map((v) => v.toFixed(2)).join(", ") + " m");
  detail(list, "yaw", `${kf.pose.yaw_deg.toFixed(1)} deg`);
  if (kf.tags.length) detail(list, "tags", kf.tags.join(", "));
  const closures = view.closures.filter((c) => c.keyframe_id === id || c.matched_keyframe_id === id);
  if (closures.length) {
    detail(list, "loop closures", closures.map((c) => `${c.keyframe_id} -> ${c.matched_keyframe_id}`).join("; "));
  }
  if (Object.keys(kf.metadata).length) detail(list, "metadata", JSON.stringify(kf.metadata));
  const caption = $("range-caption");
  if (!kf.has_range_image) {
    caption.textContent = "this map keeps no range images";
    return;
  }
  caption.textContent = "loading the range image ...";
  try {
    const blob = await (await api(`${mapPath(view.map.name)}/keyframes/${id}/range-image`)).blob();
    if (view.selected !== id) return; // another click won
    const img = $("range-image");
    img.onload = () => {
      // a wide image (900 columns of 64 beams) is stretched up to a sixth of its width in height
      const stretch = Math.max(1, img.naturalWidth / MIN_ASPECT / img.naturalHeight);
      img.style.aspectRatio = `${img.naturalWidth} / ${img.naturalHeight * stretch}`;
      img.dataset.keyframe = String(id);
      caption.textContent = `range image ${img.naturalWidth} x ${img.naturalHeight} (near is bright)`;
    };
    img.src = URL.createObjectURL(blob);
    img.alt = `range image of keyframe ${id}`;
    img.hidden = false;
  } catch (error) {
    caption.textContent = "";
    report(error);
  }
}

// ------------------------------------------------------------------ a query
async function runQuery(event) {
  event.preventDefault();
  if (!view.map) {
    setStatus("select a map first", "error");
    return;
  }
  const file = $("query-file").files[0];
  if (!file) {
    setStatus("choose a scan file first", "error");
    return;
  }
  const form = new FormData();
  form.append("meta", JSON.stringify({ k: Number($("query-k").value) || 5 }));
  form.append("scan", file, file.name);
  const ticket = view.ticket;
  setStatus(`querying ${view.map.name} with ${file.name} ...`);
  try {
    const result = await apiJson(`${mapPath(view.map.name)}/query`, { method: "POST", body: form });
    if (ticket !== view.ticket) return; // another map was picked meanwhile
    view.hits = result.hits;
    drawHits();
    applyBox();
    listHits(result);
    const accepted = result.hits.filter((h) => h.accepted).length;
    setStatus(`${result.hits.length} hits (${accepted} accepted) in ${result.timings.total_ms.toFixed(0)} ms`);
  } catch (error) {
    report(error);
  }
}

function listHits(result) {
  const list = $("hit-list");
  list.replaceChildren();
  for (const h of result.hits) {
    const item = document.createElement("li");
    item.className = h.accepted ? "accepted" : "";
    const button = document.createElement("button");
    button.type = "button";
    button.className = "hit-button";
    button.textContent = `keyframe ${h.keyframe_id} (${h.session_id || "-"}): similarity ${h.similarity.toFixed(3)}` +
      (h.verified ? `, overlap ${h.overlap_estimate.toFixed(2)}` : "") + (h.accepted ? ", accepted" : "");
    button.addEventListener("click", () => selectKeyframe(h.keyframe_id));
    item.append(button);
    list.append(item);
  }
  $("query-summary").textContent = `ranking: ${result.ranking}`;
}

// ------------------------------------------------------------------ zoom and pan
function toMap(svg, clientX, clientY) {
  const r = svg.getBoundingClientRect();
  // the viewBox is drawn with "xMidYMid meet": one scale for both axes, centred
  const s = Math.max(view.box[2] / r.width, view.box[3] / r.height);
  const cx = view.box[0] + view.box[2] / 2;
  const cy = view.box[1] + view.box[3] / 2;
  return [cx + (clientX - r.left - r.width / 2) * s, cy + (clientY - r.top - r.height / 2) * s, s];
}

function zoom(event) {
  if (!view.box) return;
  event.preventDefault();
  const svg = $("trajectory");
  const [mx, my] = toMap(svg, event.clientX, event.clientY);
  const f = event.deltaY < 0 ? 1 / ZOOM_STEP : ZOOM_STEP;
  const [x, y, w, h] = view.box;
  view.box = [mx - (mx - x) * f, my - (my - y) * f, w * f, h * f];
  applyBox();
}

function panner() {
  let start = null;
  const svg = $("trajectory");
  svg.addEventListener("pointerdown", (e) => {
    if (!view.box || e.target.closest("circle.keyframe")) return;
    start = { x: e.clientX, y: e.clientY, box: [...view.box], s: toMap(svg, e.clientX, e.clientY)[2] };
    svg.setPointerCapture(e.pointerId);
  });
  svg.addEventListener("pointermove", (e) => {
    if (!start) return;
    view.box = [start.box[0] - (e.clientX - start.x) * start.s, start.box[1] - (e.clientY - start.y) * start.s,
                start.box[2], start.box[3]];
    applyBox(false);
  });
  // one listener for every keyframe mark (a map can hold many thousands)
  svg.addEventListener("click", (e) => {
    const mark = e.target.closest("circle.keyframe");
    if (mark) selectKeyframe(Number(mark.dataset.id));
  });
  const stop = () => { start = null; };
  svg.addEventListener("pointerup", stop);
  svg.addEventListener("pointercancel", stop);
  svg.addEventListener("wheel", zoom, { passive: false });
  svg.addEventListener("dblclick", resetView);
}

function resetView() {
  if (!view.fitBox) return;
  view.box = [...view.fitBox];
  applyBox();
}

// ------------------------------------------------------------------ start
function start() {
  loadKey();
  $("key-form").addEventListener("submit", saveKey);
  $("forget-key").addEventListener("click", forgetKey);
  $("reload-maps").addEventListener("click", loadMaps);
  $("colour-by").addEventListener("change", () => view.map && draw());
  $("show-closures").addEventListener("change", () => view.map && draw());
  $("reset-view").addEventListener("click", resetView);
  $("query-form").addEventListener("submit", runQuery);
  window.addEventListener("resize", () => view.box && applyBox());
  panner();
  loadMaps();
}

start();
