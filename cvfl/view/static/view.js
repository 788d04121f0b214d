// cvfl's live view: the road and the round's roles (SVG), the curves, the fleet; follows /api/events.
// Everything drawn comes from the run directory through the app's fixed routes; text from it is set as
// textContent or an attribute, never parsed as HTML.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"];
const ROLE_TEXT = {
  head: "cluster-head", member: "member", direct: "direct upload", raw: "raw update (Step 5)",
  idle: "reported, no role", absent: "no report",
};
const state = { scene: null, rounds: new Map(), shown: 0, following: true, summary: null, generation: null, lastSeen: 0, ended: false };
const $ = (id) => document.getElementById(id);

function el(name, attrs, parent, text) {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, String(v));
  if (text !== undefined) node.textContent = text;
  if (parent) parent.appendChild(node);
  return node;
}
function colour(version) { return version >= 0 ? PALETTE[version % PALETTE.length] : "#ffffff"; }
function fmt(x, digits) { return x === null || x === undefined ? "—" : Number(x).toFixed(digits); }

// ---- the road: a fixed mapping from metres to the SVG's pixels ----
let map = null;
function layout(scene) {
  const xs = [scene.road_m[0], scene.road_m[2], ...scene.gnodebs_m.map((g) => g[0])];
  const ys = [scene.road_m[1], scene.road_m[3], ...scene.gnodebs_m.map((g) => g[1])];
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const W = 1000, pad = 18, minH = 300, maxH = 600;
  const bw = Math.max(x1 - x0, 1), bh = Math.max(y1 - y0, 1);
  let sx = (W - 2 * pad) / bw, sy = sx;
  if (bh * sy < minH - 2 * pad) sy = (minH - 2 * pad) / bh; // a thin road is stretched across
  if (bh * sy > maxH - 2 * pad) { sy = (maxH - 2 * pad) / bh; sx = sy; }
  const H = bh * sy + 2 * pad, left = (W - bw * sx) / 2;
  map = { W, H, sx, sy, px: (x) => left + (x - x0) * sx, py: (y) => H - pad - (y - y0) * sy };
  return map;
}

function drawScene(scene) {
  const svg = $("road");
  svg.replaceChildren();
  const m = layout(scene);
  svg.setAttribute("viewBox", `0 0 ${m.W} ${m.H}`);
  const ground = el("g", { class: "scene" }, svg);
  if (scene.lot_m) {
    const [a, b, c, d] = scene.lot_m;
    el("rect", { x: m.px(a), y: m.py(d), width: (c - a) * m.sx, height: (d - b) * m.sy, fill: "#ececec", stroke: "#999" }, ground);
  }
  const across = Math.abs(m.sy - m.sx) > 1e-9 ? m.sy : m.sx;
  for (const lane of scene.lanes) {
    const points = lane.points.map(([x, y]) => `${m.px(x).toFixed(1)},${m.py(y).toFixed(1)}`).join(" ");
    el("polyline", { class: "lane", points, fill: "none", stroke: "#dcdcdc", "stroke-width": Math.max(0.9 * lane.width_m * across, 1.2) }, ground);
  }
  for (const [cx, cy] of scene.gnodebs_m) {
    if (scene.cell_radius_m) {
      el("ellipse", { class: "coverage", cx: m.px(cx), cy: m.py(cy), rx: scene.cell_radius_m * m.sx, ry: scene.cell_radius_m * m.sy,
        fill: "none", stroke: "#9467bd", "stroke-dasharray": "6 4" }, ground);
    }
    const x = m.px(cx), y = m.py(cy);
    el("polygon", { class: "gnodeb", points: `${x},${y - 9} ${x - 8},${y + 6} ${x + 8},${y + 6}`, fill: "#9467bd", stroke: "#000" }, ground);
  }
  el("g", { id: "links" }, svg);
  el("g", { id: "vehicles" }, svg);
  el("text", { x: 6, y: m.H - 5, class: "note", "font-size": 11, fill: "#666" }, svg,
    scene.road_label + (Math.abs(m.sy - m.sx) > 1e-9 ? `; across stretched ×${(m.sy / m.sx).toFixed(0)}` : ""));
}

function nearestCell(x, y) {
  let best = null, bestD = Infinity;
  for (const g of state.scene.gnodebs_m) { const d = Math.hypot(g[0] - x, g[1] - y); if (d < bestD) { bestD = d; best = g; } }
  return best;
}

function mark(role, parent, x, y, fill) {
  if (role === "head") {
    const p = [];
    for (let i = 0; i < 10; i++) {
      const r = i % 2 ? 4.5 : 11, a = -Math.PI / 2 + (i * Math.PI) / 5;
      p.push(`${(x + r * Math.cos(a)).toFixed(1)},${(y + r * Math.sin(a)).toFixed(1)}`);
    }
    return el("polygon", { points: p.join(" "), fill, stroke: "#000", "stroke-width": 1 }, parent);
  }
  if (role === "direct" || role === "raw") {
    return el("rect", { x: x - 6, y: y - 6, width: 12, height: 12, transform: `rotate(45 ${x} ${y})`, fill, stroke: "#000" }, parent);
  }
  if (role === "member") return el("circle", { cx: x, cy: y, r: 6, fill, stroke: "#fff" }, parent);
  // not planned: an open dot, its rim the version it prefers (dashed grey: no Step 1 report at all)
  const absent = role === "absent";
  return el("circle", { cx: x, cy: y, r: 5, fill: absent ? "none" : "#fff", stroke: absent ? "#aaa" : fill,
    "stroke-width": 1.8, "stroke-dasharray": absent ? "2 2" : "" }, parent);
}

function drawRound(item) {
  const links = $("links"), vehicles = $("vehicles");
  links.replaceChildren();
  vehicles.replaceChildren();
  const s = item.state;
  if (!s || !map) return;
  const by = $("colour-by").value;
  const K = s.role.length;
  const at = (k) => (s.x_m[k] === null || s.y_m[k] === null ? null : [map.px(s.x_m[k]), map.py(s.y_m[k])]);
  for (let k = 0; k < K; k++) {
    const p = at(k);
    if (!p) continue;
    const role = s.role[k];
    if (role === "member" && s.head[k] >= 0 && at(s.head[k])) {
      const q = at(s.head[k]);
      const broken = s.outcome[k] === "lost";
      el("line", { class: "member-link" + (broken ? " broken" : ""), "data-member": k, "data-head": s.head[k],
        x1: p[0], y1: p[1], x2: q[0], y2: q[1], stroke: broken ? "#d62728" : "#2ca02c", "stroke-width": 2.2,
        "stroke-dasharray": broken ? "5 3" : "" }, links);
    } else if (role === "head" || role === "direct" || role === "raw") {
      const g = nearestCell(s.x_m[k], s.y_m[k]);
      if (g) el("line", { class: "uplink", "data-vehicle": k, x1: p[0], y1: p[1], x2: map.px(g[0]), y2: map.py(g[1]),
        stroke: "#17becf", "stroke-width": 0.8, "stroke-opacity": 0.5 }, links);
    }
  }
  for (let k = 0; k < K; k++) {
    const p = at(k);
    if (!p) continue;
    const role = s.role[k];
    const classes = ["vehicle", role];
    if (role === "direct" || role === "raw") classes.push("uploader");
    const g = el("g", { class: classes.join(" "), "data-id": k, "data-role": role, "data-version": s.version[k],
      "data-preferred": s.preferred[k], "data-outcome": s.outcome[k] }, vehicles);
    mark(role, g, p[0], p[1], colour(by === "version" ? s.version[k] : s.preferred[k]));
    const outcome = s.outcome[k];
    if (outcome === "lost" || outcome === "rejected" || outcome === "head_rejected") {
      el("circle", { class: outcome === "lost" ? "lost" : "rejected", "data-cause": s.cause[k], cx: p[0], cy: p[1], r: 14,
        fill: "none", stroke: outcome === "lost" ? "#d62728" : "#111", "stroke-width": 2,
        "stroke-dasharray": outcome === "lost" ? "" : "3 2" }, g);
      el("text", { class: "cause-label", x: p[0] + 12, y: p[1] - 12, "font-size": 11, fill: "#d62728" }, g, s.cause[k]);
    }
    const rbs = s.rbs[k].length ? `, RBs ${s.rbs[k].join(",")}` : "";
    const timing = s.arrival_s && s.arrival_s[k] !== null && s.arrival_s[k] !== undefined
      ? `, arrives ${fmt(s.arrival_s[k], 2)} s (deadline ${s.deadline_s[k] === null ? "∞" : fmt(s.deadline_s[k], 2) + " s"})` : "";
    el("title", {}, g, `vehicle ${k}: ${ROLE_TEXT[role] || role}` + (s.head[k] >= 0 ? ` of head ${s.head[k]}` : "") +
      `, trains v${s.version[k]}, prefers v${s.preferred[k]}${rbs}${timing}` + (outcome ? `: ${outcome}${s.cause[k] ? " (" + s.cause[k] + ")" : ""}` : ""));
  }
}

// ---- the panels beside the road ----
function count(list, wanted) { return list.filter((v) => wanted.includes(v)).length; }

function drawFleet(item) {
  const s = item.state, m = item.metrics || {};
  const rows = [];
  if (s) {
    const lost = {};
    s.outcome.forEach((o, k) => { if (o === "lost") lost[s.cause[k] || "?"] = (lost[s.cause[k] || "?"] || 0) + 1; });
    rows.push(["fleet (run.vehicles)", s.role.length],
      ["reporting (Step 1)", s.role.length - count(s.role, ["absent"])], ["no report", count(s.role, ["absent"])],
      ["cluster-heads", count(s.role, ["head"])], ["members", count(s.role, ["member"])],
      ["direct / raw uploaders", count(s.role, ["direct", "raw"])], ["updates received", count(s.outcome, ["received"])],
      ["updates lost", count(s.outcome, ["lost"])],
      ...Object.entries(lost).map(([c, n]) => [`  lost: ${c}`, n]),
      ["rejected as suspect", count(s.outcome, ["rejected", "head_rejected"])],
      ["model versions", s.n_model_versions]);
  } else if (item.metrics) {
    rows.push(["participants", m.n_participants], ["lost", m.n_lost], ["reporting", m.n_reporting], ["model versions", m.n_model_versions]);
  }
  if (item.metrics) rows.push(["test accuracy", fmt(100 * m.test_accuracy, 2) + " %"]);
  const body = $("fleet").tBodies[0];
  body.replaceChildren();
  for (const [name, value] of rows) {
    const tr = body.insertRow();
    tr.insertCell().textContent = name;
    const td = tr.insertCell();
    td.className = "n";
    td.textContent = String(value ?? "—");
  }
  $("fleet-round").textContent = String(item.round);
  const list = $("lost-list");
  list.replaceChildren();
  if (s) s.outcome.forEach((o, k) => {
    if (o === "lost" || o === "rejected" || o === "head_rejected") {
      const li = document.createElement("li");
      li.textContent = `vehicle ${k} (${ROLE_TEXT[s.role[k]] || s.role[k]}): ${o === "lost" ? "lost" : "rejected"}, ${s.cause[k]}`;
      list.appendChild(li);
    }
  });
}

function drawRbs(item) {
  const svg = $("rbs");
  svg.replaceChildren();
  const total = state.scene ? state.scene.run.resource_blocks : 0;
  const owners = new Map();
  const s = item.state;
  if (s) s.rbs.forEach((list, k) => list.forEach((rb) => owners.set(rb, [...(owners.get(rb) || []), k])));
  const n = Math.max(total, ...[...owners.keys()].map((rb) => rb + 1), 1);
  const w = 360 / n;
  svg.setAttribute("viewBox", "0 0 360 34");
  for (let rb = 0; rb < n; rb++) {
    const who = owners.get(rb) || [];
    const fill = who.length ? colour(s.version[who[0]] >= 0 ? s.version[who[0]] : 0) : "#f0f0f0";
    const box = el("rect", { class: "rb" + (who.length ? " used" : ""), x: rb * w + 1, y: 2, width: w - 2, height: 18, fill, stroke: "#999" }, svg);
    el("title", {}, box, `RB ${rb}: ` + (who.length ? `vehicle ${who.join(", ")}` : "free"));
    if (w > 14) el("text", { x: rb * w + w / 2, y: 31, "font-size": 9, "text-anchor": "middle", fill: "#555" }, svg, who.join(","));
  }
  const used = s ? owners.size : item.metrics ? item.metrics.rb_used : null;
  $("rb-count").textContent = used === null ? "—" : `${used} of ${total}`;
}

function drawChart(svg, series, yMax, scale) {
  svg.replaceChildren();
  const W = 360, H = 150, L = 34, R = 8, T = 8, B = 20;
  const rounds = Math.max(state.scene ? state.scene.run.rounds : 1, ...state.rounds.keys(), 2);
  const px = (r) => L + ((r - 1) / (rounds - 1)) * (W - L - R);
  const py = (v) => H - B - (v / yMax) * (H - T - B);
  el("line", { x1: L, y1: H - B, x2: W - R, y2: H - B, stroke: "#999" }, svg);
  el("line", { x1: L, y1: T, x2: L, y2: H - B, stroke: "#999" }, svg);
  el("text", { x: L - 4, y: T + 8, "font-size": 10, "text-anchor": "end" }, svg, String(Math.round(yMax * scale)));
  el("text", { x: L - 4, y: H - B, "font-size": 10, "text-anchor": "end" }, svg, "0");
  el("text", { x: L, y: H - 5, "font-size": 10 }, svg, "1");
  el("text", { x: W - R, y: H - 5, "font-size": 10, "text-anchor": "end" }, svg, `round ${rounds}`);
  for (const [r, item] of state.rounds) {
    if (item.metrics && item.metrics.clustering_round) {
      el("line", { class: "clustering", x1: px(r), y1: T, x2: px(r), y2: H - B, stroke: "#ff7f0e", "stroke-dasharray": "4 3" }, svg);
    }
  }
  if (state.shown) el("line", { class: "shown", x1: px(state.shown), y1: T, x2: px(state.shown), y2: H - B, stroke: "#000", "stroke-opacity": 0.35 }, svg);
  for (const [key, stroke] of series) {
    const points = [...state.rounds.values()].filter((i) => i.metrics && typeof i.metrics[key] === "number")
      .sort((a, b) => a.round - b.round).map((i) => `${px(i.round).toFixed(1)},${py(i.metrics[key]).toFixed(1)}`);
    if (points.length) el("polyline", { class: "series", "data-key": key, points: points.join(" "), fill: "none", stroke, "stroke-width": 1.8 }, svg);
  }
}

function drawCharts() {
  drawChart($("accuracy-chart"), [["test_accuracy", "#1f77b4"]], 1, 100);
  const most = Math.max(1, ...[...state.rounds.values()].map((i) => (i.metrics ? Math.max(i.metrics.n_reporting || 0, i.metrics.n_participants || 0) : 0)));
  drawChart($("participation-chart"), [["n_reporting", "#999"], ["n_participants", "#1f77b4"], ["n_lost", "#d62728"]], most, 1);
}

function drawLegend() {
  const legend = $("legend");
  legend.replaceChildren();
  const add = (role, text) => {
    const span = document.createElement("span");
    const svg = el("svg", { width: 26, height: 22 }, span);
    mark(role, svg, 13, 11, PALETTE[0]);
    span.appendChild(document.createTextNode(text));
    legend.appendChild(span);
  };
  for (const role of ["head", "member", "direct", "idle", "absent"]) add(role, ROLE_TEXT[role]);
  const versions = document.createElement("span");
  versions.appendChild(document.createTextNode("colour: model version"));
  for (let v = 0; v < 4; v++) {
    const svg = el("svg", { width: 30, height: 22 }, versions);
    el("circle", { cx: 8, cy: 11, r: 6, fill: colour(v) }, svg);
    el("text", { x: 16, y: 15, "font-size": 11 }, svg, `v${v}`);
  }
  legend.appendChild(versions);
  for (const [cls, text] of [["lost", "red ring: update lost (cause)"], ["rejected", "dashed ring: rejected as suspect"], ["link", "green: member → head link"]]) {
    const span = document.createElement("span");
    span.className = "key-" + cls;
    span.textContent = text;
    legend.appendChild(span);
  }
}

const STEPS = ["1 feedback", "2 heads and RBs", "3 clusters", "4 training and aggregation", "5 update clustering"];
function drawSteps(item) {
  const steps = $("steps");
  steps.replaceChildren();
  const clustering = !!(item.state ? item.state.clustering_round : item.metrics && item.metrics.clustering_round);
  STEPS.forEach((name, i) => {
    const span = document.createElement("span");
    span.textContent = "Step " + name;
    if (i < 4 || clustering) span.className = "ran";
    steps.appendChild(span);
  });
}

// ---- which round is shown ----
function latest() { return state.rounds.size ? Math.max(...state.rounds.keys()) : 0; }

function show(r) {
  const last = latest();
  if (!last) return;
  r = Math.max(1, Math.min(r, last));
  while (!state.rounds.has(r) && r > 1) r--;
  const item = state.rounds.get(r);
  if (!item) return;
  state.shown = r;
  $("road").setAttribute("data-round", String(r));
  document.body.dataset.shownRound = String(r);
  const total = state.scene ? state.scene.run.rounds : "?";
  $("round-label").textContent = `round ${r} of ${total}`;
  const clustering = !!(item.state ? item.state.clustering_round : item.metrics && item.metrics.clustering_round);
  $("step").hidden = !clustering;
  $("step").textContent = clustering ? "clustering round: Step 5, raw updates" : "";
  const slider = $("slider");
  slider.max = String(last);
  slider.value = String(r);
  drawRound(item);
  drawFleet(item);
  drawRbs(item);
  drawSteps(item);
  drawCharts();
}

function setFollowing(on) {
  state.following = on;
  $("live").classList.toggle("on", on);
  if (on) show(latest());
}

function drawStatus() {
  const status = $("status");
  const s = state.summary;
  if (s) {
    status.textContent = `finished (${s.status || "done"})`;
    status.className = "badge finished";
    const final = $("final-accuracy");
    final.textContent = fmt(100 * s.final_test_accuracy, 2) + " %";
    final.dataset.value = String(s.final_test_accuracy);
  } else if (state.ended) {
    status.textContent = "the view stopped before the run's summary";
    status.className = "badge";
  } else {
    const total = state.scene ? state.scene.run.rounds : 0;
    const ago = state.lastSeen ? ` (round ${latest()} came ${Math.round((Date.now() - state.lastSeen) / 1000)} s ago)` : "";
    status.textContent = latest() >= total && total
      ? "live: the last round is in, the summary not yet"
      : (state.following ? `live: waiting for round ${latest() + 1}` : "live (not following)") + ago;
    status.className = "badge live";
  }
}

function merge(item) {
  if (!state.rounds.has(item.round)) state.lastSeen = Date.now();
  state.rounds.set(item.round, item);
  if (state.following) show(latest());
  else drawCharts();
  $("slider").max = String(latest());
  drawStatus();
}

async function getJson(path) {
  const answer = await fetch(path, { credentials: "same-origin" });
  if (!answer.ok) throw new Error(`${path}: ${answer.status}`);
  return answer.json();
}

async function loadScene() {
  for (;;) {
    try { return await getJson("/api/scene"); } catch (e) { $("status").textContent = "waiting for the run's config"; }
    await new Promise((done) => setTimeout(done, 1000));
  }
}

async function loadRounds() {
  let from = 1;
  while (from !== null) {
    const page = await getJson(`/api/rounds?from=${from}`);
    state.generation = page.generation;
    for (const item of page.rounds) state.rounds.set(item.round, item);
    if (page.summary) state.summary = page.summary;
    from = page.next;
  }
}

let stream = null;
function follow() {
  // rounds complete so far need not come again; an incomplete last one does
  let from = 1;
  while (state.rounds.has(from) && state.rounds.get(from).state && state.rounds.get(from).metrics) from++;
  if (stream) stream.close();
  stream = new EventSource(`/api/events?from=${from}`);
  stream.addEventListener("round", (e) => merge(JSON.parse(e.data)));
  stream.addEventListener("summary", (e) => { state.summary = JSON.parse(e.data); drawStatus(); });
  stream.addEventListener("reset", () => { state.rounds.clear(); state.summary = null; stream.close(); start(); });
  stream.addEventListener("end", () => {  // the view stops (the run's process ends): nothing to reconnect to
    stream.close();
    state.ended = true;
    drawStatus();
  });
  stream.onerror = () => { if (!state.summary) $("status").textContent = "reconnecting"; };
}

async function start() {
  state.scene = await loadScene();
  const run = state.scene.run;
  $("run-name").textContent = run.name;
  $("run-info").textContent = `${run.algorithm}, ${run.scenario}, ${run.vehicles} vehicles, ${run.rounds} rounds` +
    (run.shift ? `, concept shift (Step 5 at round ${run.clustering_round})` : "");
  document.title = `cvfl — ${run.name}`;
  drawScene(state.scene);
  drawLegend();
  await loadRounds();
  show(state.following ? latest() : state.shown);
  drawCharts();
  drawStatus();
  follow();
}

function step(delta) {
  setFollowing(false);
  show((state.shown || latest()) + delta);
  drawStatus();
}

document.addEventListener("DOMContentLoaded", () => {
  $("first").addEventListener("click", () => { setFollowing(false); show(1); drawStatus(); });
  $("prev").addEventListener("click", () => step(-1));
  $("next").addEventListener("click", () => step(1));
  $("live").addEventListener("click", () => { setFollowing(true); drawStatus(); });
  $("slider").addEventListener("input", (e) => { setFollowing(false); show(Number(e.target.value)); drawStatus(); });
  $("colour-by").addEventListener("change", () => show(state.shown));
  document.addEventListener("keydown", (e) => {
    if (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") return;
    if (e.key === "ArrowLeft") step(-1);
    if (e.key === "ArrowRight") step(1);
  });
  start();
  setInterval(() => { if (state.scene && !state.summary) drawStatus(); }, 1000);
});
