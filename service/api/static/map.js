// The live map: reads the service's /live feed (Server-Sent Events through fetch(), so that the
// API key travels in the X-API-Key header, never in a URL) and draws every session on a canvas.
// Plain JavaScript, no dependencies: the page works offline.
"use strict";

const COLOURS = ["#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2", "#bcbd22"];
const REJECTED = "#d62728";
const CHI2_95 = 5.991; // chi-square, 2 degrees of freedom: the 95 % ellipse
const KEEP_POINTS = 3000; // per session, on the map
const KEEP_ENDED_MS = 120000; // an ended session stays (dimmed) this long
const RECENT = 20; // rows over which the table's rate and latency are taken

const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");
const statusEl = document.getElementById("status");
const tbody = document.querySelector("#sessions tbody");
const counters = document.getElementById("counters");
const keyForm = document.getElementById("key-form");
const fit = document.getElementById("fit");
const query = new URLSearchParams(location.search);
fit.checked = query.get("fit") === "1";

let world = null; // the "map" event: squares, models' antennas, trail field names
let F = null; // trail field name -> column
let FLAG = null;
const sessions = new Map(); // session_id -> entry
let nextColour = 0;
let updates = 0;
let scheduled = false;
let fresh = false; // a new feed: its first update names every live session

function setStatus(text, state) {
  statusEl.textContent = text;
  statusEl.dataset.state = state;
}

// --- the feed -------------------------------------------------------------------------------

async function connect() {
  const key = sessionStorage.getItem("hynn-api-key");
  const headers = key ? { "X-API-Key": key } : {};
  let response;
  try {
    const interval = query.get("interval"); // seconds between the feed's polls of the store
    response = await fetch(interval ? `live?interval=${encodeURIComponent(interval)}` : "live", { headers, cache: "no-store" });
  } catch (err) {
    setStatus(`offline (${err.message}): retrying`, "offline");
    return retry(2000);
  }
  if (response.status === 401) {
    setStatus(key ? "wrong API key" : "this server wants an API key", "key");
    keyForm.hidden = false;
    return;
  }
  if (!response.ok) { // 429: this key's feeds are all open; 503: the server's
    const body = await response.json().catch(() => ({}));
    const after = Number(response.headers.get("Retry-After"));
    setStatus(`feed refused: HTTP ${response.status} ${body.detail || ""}`, "error");
    return retry(after > 0 ? after * 1000 : 5000);
  }
  keyForm.hidden = true;
  setStatus("live", "live");
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  try {
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += value;
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        onEvent(buffer.slice(0, cut));
        buffer = buffer.slice(cut + 2);
      }
    }
  } catch (err) {
    // the connection broke: fall through and reconnect
  }
  setStatus("reconnecting…", "offline");
  retry(1000);
}

function retry(ms) {
  setTimeout(connect, ms);
}

function onEvent(block) {
  let name = "message";
  let data = "";
  for (const line of block.split("\n")) {
    if (line.startsWith("event: ")) name = line.slice(7);
    else if (line.startsWith("data: ")) data += line.slice(6);
  }
  if (!data) return; // a heartbeat comment
  const payload = JSON.parse(data);
  if (name === "map") onMap(payload);
  else if (name === "update") onUpdate(payload);
  else if (name === "error") setStatus(`session store: ${payload.detail}`, "error");
  else if (name === "end") setStatus("reconnecting…", "offline"); // the feed's lifetime is up
}

function onMap(payload) {
  world = payload;
  F = Object.fromEntries(payload.trail_fields.map((name, i) => [name, i]));
  FLAG = payload.trail_flags;
  fresh = true;
  setStatus("live", "live");
  render();
}

function onUpdate(payload) {
  updates += 1;
  if (fresh) { // sessions that ended while the page was reconnecting
    const live = new Set(payload.sessions.map((s) => s.session_id));
    for (const entry of sessions.values()) if (!live.has(entry.id) && !entry.endedAt) entry.endedAt = Date.now();
    fresh = false;
  }
  for (const s of payload.sessions) addRows(s);
  for (const id of payload.ended) {
    const entry = sessions.get(id);
    if (entry && !entry.endedAt) entry.endedAt = Date.now();
  }
  render();
}

function addRows(s) {
  let entry = sessions.get(s.session_id);
  if (!entry || entry.endedAt) {
    if (entry) sessions.delete(s.session_id);
    entry = {
      id: s.session_id, colour: COLOURS[nextColour++ % COLOURS.length], points: [],
      lastSeq: 0, rejections: 0, relocalisations: 0, reverts: 0, maxStep: 0, skipped: 0,
      endedAt: null,
    };
    sessions.set(s.session_id, entry);
  }
  entry.info = s;
  entry.skipped += s.skipped;
  for (const row of s.rows) {
    const seq = row[F.seq];
    if (seq <= entry.lastSeq) continue; // a reconnected feed sends the trail again
    entry.lastSeq = seq;
    const p = {
      seq, wall: row[F.wall], t: row[F.t], rx: row[F.raw_x], ry: row[F.raw_y],
      x: row[F.x], y: row[F.y], pxx: row[F.pxx], pxy: row[F.pxy], pyy: row[F.pyy],
      rejected: (row[F.flags] & FLAG.rejected) !== 0,
      reinit: (row[F.flags] & FLAG.reinitialised) !== 0 && seq > 1,
      reverted: (row[F.flags] & (FLAG.reverted ?? 0)) !== 0, // a server without the flag: never
      ms: row[F.inference_ms],
    };
    const prev = lastFiltered(entry);
    if (prev && p.x !== null) entry.maxStep = Math.max(entry.maxStep, Math.hypot(p.x - prev.x, p.y - prev.y));
    if (p.rejected) entry.rejections += 1;
    if (p.reinit) entry.relocalisations += 1;
    if (p.reverted) entry.reverts += 1;
    entry.points.push(p);
  }
  if (entry.points.length > KEEP_POINTS) entry.points.splice(0, entry.points.length - KEEP_POINTS);
}

function lastFiltered(entry) {
  for (let i = entry.points.length - 1; i >= 0; i--) if (entry.points[i].x !== null) return entry.points[i];
  return null;
}

// --- the table and the counters --------------------------------------------------------------

function median(values) {
  if (!values.length) return null;
  const v = [...values].sort((a, b) => a - b);
  const mid = v.length >> 1;
  return v.length % 2 ? v[mid] : (v[mid - 1] + v[mid]) / 2;
}

function rate(points) {
  const recent = points.slice(-RECENT);
  if (recent.length < 2) return null;
  const span = recent[recent.length - 1].wall - recent[0].wall;
  return span > 0 ? (recent.length - 1) / span : null;
}

function fmt(value, digits) {
  return value === null || value === undefined ? "–" : value.toFixed(digits);
}

function renderTable() {
  const now = Date.now();
  for (const [id, entry] of sessions) {
    if (entry.endedAt && now - entry.endedAt > KEEP_ENDED_MS) sessions.delete(id);
  }
  const rows = [];
  let live = 0, points = 0, rejections = 0, relocs = 0, reverts = 0;
  for (const entry of sessions.values()) {
    const s = entry.info;
    if (!entry.endedAt) live += 1;
    points += entry.points.length;
    rejections += entry.rejections;
    relocs += entry.relocalisations;
    reverts += entry.reverts;
    const tr = document.createElement("tr");
    Object.assign(tr.dataset, {
      sessionId: entry.id, state: entry.endedAt ? "ended" : "live", points: entry.points.length,
      rejected: entry.rejections, relocalised: entry.relocalisations, reverted: entry.reverts,
      maxStep: entry.maxStep.toFixed(3), frames: s.frames, cloud: (s.cloud || []).length,
    });
    const cells = [
      "", entry.id.slice(0, 8), s.model_id, s.frames, s.rejected, s.relocalisations,
      fmt(rate(entry.points), 1), fmt(median(entry.points.slice(-RECENT).map((p) => p.ms)), 2),
      entry.endedAt ? "ended" : (s.kalman ? "" : "no filter"),
    ];
    cells.forEach((text, i) => {
      const td = document.createElement("td");
      if (i === 0) {
        td.className = "swatch";
        const dot = document.createElement("span");
        dot.style.background = entry.colour;
        td.append(dot);
      } else td.textContent = String(text);
      if (i === 5) td.title = `${s.reverts ?? 0} taken back`;
      tr.append(td);
    });
    tr.title = entry.id;
    rows.push(tr);
  }
  tbody.replaceChildren(...rows);
  document.getElementById("empty").hidden = sessions.size > 0;
  Object.assign(counters.dataset, {
    sessions: live, points, rejections, relocalisations: relocs, reverts, updates,
  });
  document.getElementById("n-sessions").textContent = live;
  document.getElementById("n-points").textContent = points;
  document.getElementById("n-rejections").textContent = rejections;
  document.getElementById("n-relocalisations").textContent = relocs;
  document.getElementById("n-reverts").textContent = reverts;
}

// --- the canvas ------------------------------------------------------------------------------

function bounds() {
  const b = { x0: Infinity, y0: Infinity, x1: -Infinity, y1: -Infinity };
  const add = (x, y) => {
    b.x0 = Math.min(b.x0, x); b.x1 = Math.max(b.x1, x);
    b.y0 = Math.min(b.y0, y); b.y1 = Math.max(b.y1, y);
  };
  const live = [...sessions.values()].filter((entry) => !entry.endedAt && lastFiltered(entry));
  if (fit.checked && live.length) { // the robots' areas and filtered tracks only
    for (const entry of live) {
      for (const [x, y] of entry.info.area || []) add(x, y);
      for (const p of entry.points) if (p.x !== null) add(p.x, p.y);
    }
  } else { // the dataset's area and the antennas
    for (const [x0, y0, x1, y1] of world.squares) { add(x0, y0); add(x1, y1); }
    for (const entry of sessions.values()) {
      for (const [x, y] of antennasOf(entry)) add(x, y);
      for (const [x, y] of entry.info.area || []) add(x, y);
    }
  }
  const m = fit.checked ? 0.1 : 0.25;
  return { x0: b.x0 - m, y0: b.y0 - m, x1: b.x1 + m, y1: b.y1 + m };
}

function antennasOf(entry) {
  const model = world.models[entry.info.model_id];
  return model ? model.antennas : [];
}

function projection(b) {
  const pad = 30;
  const scale = Math.min((canvas.width - 2 * pad) / (b.x1 - b.x0), (canvas.height - 2 * pad) / (b.y1 - b.y0));
  const ox = pad + ((canvas.width - 2 * pad) - scale * (b.x1 - b.x0)) / 2;
  const oy = pad + ((canvas.height - 2 * pad) - scale * (b.y1 - b.y0)) / 2;
  // y grows away from the array: up on the screen
  return { scale, px: (x) => ox + (x - b.x0) * scale, py: (y) => canvas.height - oy - (y - b.y0) * scale };
}

function drawGrid(b, P) {
  ctx.strokeStyle = "#eee";
  ctx.fillStyle = "#888";
  ctx.lineWidth = 1;
  ctx.font = "11px sans-serif";
  const step = Math.max(b.x1 - b.x0, b.y1 - b.y0) < 2.5 ? 0.25 : 0.5; // m between grid lines
  for (let x = Math.ceil(b.x0 / step) * step; x <= b.x1; x += step) {
    ctx.beginPath(); ctx.moveTo(P.px(x), P.py(b.y0)); ctx.lineTo(P.px(x), P.py(b.y1)); ctx.stroke();
    ctx.fillText(`${x.toFixed(2)}`, P.px(x) + 2, P.py(b.y0) - 3);
  }
  for (let y = Math.ceil(b.y0 / step) * step; y <= b.y1; y += step) {
    ctx.beginPath(); ctx.moveTo(P.px(b.x0), P.py(y)); ctx.lineTo(P.px(b.x1), P.py(y)); ctx.stroke();
    ctx.fillText(`${y.toFixed(2)}`, P.px(b.x0) + 2, P.py(y) - 3);
  }
  ctx.fillText("x, y in m (dataset frame)", P.px(b.x1) - 140, P.py(b.y1) + 14);
}

function drawWorld(P) {
  ctx.fillStyle = "#e8edf5";
  ctx.strokeStyle = "#9aa8c0";
  for (const [x0, y0, x1, y1] of world.squares) {
    ctx.fillRect(P.px(x0), P.py(y1), (x1 - x0) * P.scale, (y1 - y0) * P.scale);
    ctx.strokeRect(P.px(x0), P.py(y1), (x1 - x0) * P.scale, (y1 - y0) * P.scale);
  }
  ctx.fillStyle = "#333";
  const drawn = new Set();
  for (const entry of sessions.values()) {
    for (const [x, y] of antennasOf(entry)) {
      const key = `${x},${y}`;
      if (drawn.has(key)) continue;
      drawn.add(key);
      ctx.beginPath();
      ctx.moveTo(P.px(x), P.py(y) - 5); ctx.lineTo(P.px(x) - 4, P.py(y) + 3); ctx.lineTo(P.px(x) + 4, P.py(y) + 3);
      ctx.fill();
    }
  }
}

function drawEllipse(P, p, colour) {
  // the eigen-decomposition of the 2 x 2 covariance: the ellipse's axes
  const a = p.pxx, b = p.pxy, c = p.pyy;
  const mean = (a + c) / 2, diff = Math.sqrt(((a - c) / 2) ** 2 + b * b);
  const l1 = Math.max(mean + diff, 0), l2 = Math.max(mean - diff, 0);
  const angle = Math.atan2(l1 - a, b || 1e-12);
  const angleOnScreen = b === 0 ? (a >= c ? 0 : Math.PI / 2) : angle;
  ctx.save();
  ctx.translate(P.px(p.x), P.py(p.y));
  ctx.rotate(-angleOnScreen); // the screen's y points down
  ctx.beginPath();
  ctx.ellipse(0, 0, Math.max(Math.sqrt(CHI2_95 * l1) * P.scale, 1), Math.max(Math.sqrt(CHI2_95 * l2) * P.scale, 1), 0, 0, 2 * Math.PI);
  ctx.globalAlpha = 0.15; ctx.fillStyle = colour; ctx.fill();
  ctx.globalAlpha = 1; ctx.strokeStyle = colour; ctx.lineWidth = 1.5; ctx.stroke();
  ctx.restore();
}

function drawSession(P, entry) {
  const colour = entry.colour;
  ctx.globalAlpha = entry.endedAt ? 0.35 : 1;
  const area = entry.info.area;
  if (area && area.length > 2) {
    ctx.setLineDash([6, 4]); ctx.strokeStyle = colour; ctx.lineWidth = 1;
    ctx.beginPath();
    area.forEach(([x, y], i) => (i ? ctx.lineTo(P.px(x), P.py(y)) : ctx.moveTo(P.px(x), P.py(y))));
    ctx.closePath(); ctx.stroke(); ctx.setLineDash([]);
  }
  for (const p of entry.points) { // raw fixes
    if (p.rejected) {
      ctx.strokeStyle = REJECTED; ctx.lineWidth = 2;
      const x = P.px(p.rx), y = P.py(p.ry);
      ctx.beginPath(); ctx.moveTo(x - 4, y - 4); ctx.lineTo(x + 4, y + 4); ctx.moveTo(x + 4, y - 4); ctx.lineTo(x - 4, y + 4); ctx.stroke();
    } else {
      ctx.fillStyle = colour; ctx.globalAlpha *= 0.45;
      ctx.beginPath(); ctx.arc(P.px(p.rx), P.py(p.ry), 2.5, 0, 2 * Math.PI); ctx.fill();
      ctx.globalAlpha = entry.endedAt ? 0.35 : 1;
    }
  }
  ctx.strokeStyle = colour; ctx.lineWidth = 2; // the filtered track, broken where it jumps
  let prev = null;
  for (const p of entry.points) {
    if (p.x === null) continue;
    if (prev && (p.reinit || p.reverted)) {
      ctx.setLineDash([2, 4]); ctx.strokeStyle = "#555"; ctx.lineWidth = 1;
      ctx.beginPath(); ctx.moveTo(P.px(prev.x), P.py(prev.y)); ctx.lineTo(P.px(p.x), P.py(p.y)); ctx.stroke();
      ctx.setLineDash([]); ctx.strokeStyle = colour; ctx.lineWidth = 2;
    } else if (prev) {
      ctx.beginPath(); ctx.moveTo(P.px(prev.x), P.py(prev.y)); ctx.lineTo(P.px(p.x), P.py(p.y)); ctx.stroke();
    }
    prev = p;
  }
  for (const p of entry.points) { // re-localisations (filled) and those taken back (hollow)
    if (!(p.reinit || p.reverted) || p.x === null) continue;
    const x = P.px(p.x), y = P.py(p.y);
    ctx.fillStyle = p.reverted ? "#fff" : "#000"; ctx.strokeStyle = p.reverted ? "#000" : "#fff";
    ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.moveTo(x, y - 8); ctx.lineTo(x + 6, y); ctx.lineTo(x, y + 8); ctx.lineTo(x - 6, y); ctx.closePath();
    ctx.fill(); ctx.stroke();
  }
  if (entry.info.cloud && !entry.endedAt) { // an mcl session: points of its particle cloud
    ctx.fillStyle = colour; ctx.globalAlpha = 0.3;
    for (const [x, y] of entry.info.cloud) ctx.fillRect(P.px(x) - 1, P.py(y) - 1, 2, 2);
    ctx.globalAlpha = 1;
  }
  const last = lastFiltered(entry);
  if (last) {
    if (last.pxx !== null) drawEllipse(P, last, colour);
    ctx.fillStyle = colour;
    ctx.beginPath(); ctx.arc(P.px(last.x), P.py(last.y), 5, 0, 2 * Math.PI); ctx.fill();
    ctx.fillStyle = "#222"; ctx.font = "12px sans-serif";
    ctx.fillText(entry.id.slice(0, 8), P.px(last.x) + 8, P.py(last.y) - 8);
  }
  ctx.globalAlpha = 1;
}

function drawMap() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!world) return;
  const b = bounds();
  const P = projection(b);
  drawGrid(b, P);
  drawWorld(P);
  for (const entry of sessions.values()) drawSession(P, entry);
}

function render() { // at most 20 redraws a second, however fast the updates come
  if (scheduled) return;
  scheduled = true;
  setTimeout(() => {
    scheduled = false;
    renderTable();
    drawMap();
  }, 50);
}

keyForm.addEventListener("submit", (ev) => {
  ev.preventDefault();
  sessionStorage.setItem("hynn-api-key", document.getElementById("api-key").value);
  setStatus("connecting…", "connecting");
  connect();
});
fit.addEventListener("change", render);
setInterval(render, 1000); // ended sessions fade out even when nothing new arrives
render();
connect();
