// exogate live dashboard: draws what /v1/events pushes (Server-Sent Events); no page reloads,
// no external libraries. Every value goes in through textContent (device ids are untrusted).
// Devices are grouped by the box (server id) they stream to: this box only, or with the fleet
// view (`exogate serve --dashboard-fleet`) every box on the Zenoh bus.
"use strict";

const TRACE_POINTS = 400;
const state = {
  server: "",
  fleet: null, // the boxes, with the fleet view on
  devices: new Map(), // box + "\n" + device id -> {info, trace: [], el}
  models: new Map(), // "model/version" -> stats
  updates: 0,
  connected: false,
};
window.exogateDashboard = state;

const $ = (sel) => document.querySelector(sel);

function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = text;
  return e;
}

function fmt(x, digits) {
  return x === null || x === undefined || Number.isNaN(x) ? "–" : Number(x).toFixed(digits);
}

function setConn(cls, text) {
  const c = $("#conn");
  c.className = "conn " + cls;
  c.textContent = text;
}

// ---- devices ----

// The group of a box's devices (this box first, the others by name).
function boxGroup(box) {
  const devices = $("#devices");
  for (const g of devices.children) if (g.dataset.box === box) return g.querySelector(".box-devices");
  const g = el("div", "box-group");
  g.dataset.box = box;
  g.append(el("h3", "", box), el("div", "box-devices"));
  const after = [...devices.children].find((o) => o.dataset.box !== state.server && (box === state.server || o.dataset.box > box));
  devices.insertBefore(g, after || null);
  return g.querySelector(".box-devices");
}

function deviceCard(id, box) {
  const card = el("div", "device");
  card.dataset.device = id;
  card.dataset.box = box;
  const top = el("div", "top");
  const who = el("span");
  who.append(el("span", "name", id), el("span", "box", box));
  top.append(who, el("span", "decision", "–"));
  const row1 = el("div", "row");
  row1.append(el("span", "model"), el("span", "reason"), el("span", "seq"));
  const row2 = el("div", "row");
  row2.append(el("span", "score"), el("span", "filtered"), el("span", "torque"), el("span", "count"));
  const bar = el("div", "bar");
  bar.append(el("div"));
  const canvas = el("canvas", "score-trace");
  canvas.width = 720;
  canvas.height = 180;
  // The controller's commanded torque per leg (streams that opened a torque profile).
  const nm = el("canvas", "torque-trace");
  nm.width = 720;
  nm.height = 120;
  nm.hidden = true;
  card.append(top, row1, row2, bar, canvas, nm);
  return card;
}

function deviceKey(d) {
  return (d.server || state.server) + "\n" + d.device;
}

function applyDevice(d) {
  const key = deviceKey(d);
  let dev = state.devices.get(key);
  if (!dev) {
    const box = d.server || state.server;
    dev = { info: d, trace: [], el: deviceCard(d.device, box) };
    state.devices.set(key, dev);
    boxGroup(box).append(dev.el);
  }
  dev.info = d;
  if (d.full) {
    dev.trace = d.trace.slice();
  } else {
    const lastSeq = dev.trace.length ? dev.trace[dev.trace.length - 1].seq : -1;
    for (const p of d.trace) if (p.seq > lastSeq || p.seq < lastSeq - 1e6) dev.trace.push(p);
  }
  if (dev.trace.length > TRACE_POINTS) dev.trace.splice(0, dev.trace.length - TRACE_POINTS);
  renderDevice(dev);
}

function renderDevice(dev) {
  const d = dev.info;
  const card = dev.el;
  const last = d.last;
  card.classList.toggle("closed", !d.streaming);
  card.querySelector(".model").textContent = d.model + " v" + d.version;
  card.querySelector(".count").textContent = d.decisions + " decisions";
  const decision = card.querySelector(".decision");
  if (last) {
    decision.textContent = last.assist ? "ASSIST" : "DISENGAGED";
    decision.className = "decision " + (last.assist ? "assist" : "disengage");
    card.querySelector(".reason").textContent = last.reason;
    card.querySelector(".seq").textContent = "seq " + last.seq;
    card.querySelector(".score").textContent = "score " + fmt(last.score, 3);
    card.querySelector(".filtered").textContent = "filtered " + fmt(last.filtered_score, 3) + " / thr " + fmt(last.threshold, 3);
    const cmd = last.command;
    card.querySelector(".torque").textContent = cmd
      ? "torque L " + fmt(cmd.left.torque_nm, 1) + " / R " + fmt(cmd.right.torque_nm, 1) + " N·m (" +
        cmd.left.limit + " / " + cmd.right.limit + ") ×" + fmt(last.torque_scale, 2) + " · " +
        cmd.profile + " v" + cmd.profile_version +
        (cmd.fading_from_version != null ? " fading from v" + cmd.fading_from_version + " " + Math.round(100 * cmd.blend) + "%" : "")
      : "torque ×" + fmt(last.torque_scale, 2);
    card.querySelector(".bar > div").style.width = Math.round(100 * Math.max(0, Math.min(1, last.torque_scale))) + "%";
  }
  if (!d.streaming) decision.textContent += " (closed)";
  drawTrace(card.querySelector("canvas.score-trace"), dev.trace);
  drawTorque(card.querySelector("canvas.torque-trace"), dev.trace);
}

// Left (blue) and right (green) commanded torque, 0 at the bottom; disengaged spans shaded.
function drawTorque(canvas, trace) {
  const has = trace.some((p) => p.nm);
  canvas.hidden = !has;
  if (!has) return;
  const ctx = canvas.getContext("2d");
  const w = canvas.width;
  const h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  let hi = 1;
  for (const p of trace) if (p.nm) hi = Math.max(hi, p.nm[0], p.nm[1]);
  hi *= 1.1;
  const n = trace.length;
  const x = (i) => (n === 1 ? w / 2 : (i / (n - 1)) * (w - 4) + 2);
  const y = (v) => h - (v / hi) * (h - 4) - 2;
  ctx.fillStyle = "rgba(209, 36, 47, 0.18)";
  trace.forEach((p, i) => { if (!p.assist) ctx.fillRect(x(i) - w / n / 2, 0, w / n + 1, h); });
  for (const [leg, color] of [[0, "#58a6ff"], [1, "#2ea043"]]) {
    ctx.strokeStyle = color;
    ctx.lineWidth = 2;
    ctx.beginPath();
    let pen = false;
    trace.forEach((p, i) => {
      if (!p.nm) { pen = false; return; }
      if (pen) ctx.lineTo(x(i), y(p.nm[leg])); else ctx.moveTo(x(i), y(p.nm[leg]));
      pen = true;
    });
    ctx.stroke();
  }
  ctx.fillStyle = "#7d8896";
  ctx.font = "20px system-ui";
  ctx.fillText(fmt(hi / 1.1, 1) + " N·m", 6, 22);
  canvas.dataset.peak = String(hi / 1.1);
}

function drawTrace(canvas, trace) {
  const ctx = canvas.getContext("2d");
  const w = canvas.width;
  const h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  if (!trace.length) return;
  let lo = Infinity;
  let hi = -Infinity;
  for (const p of trace) {
    for (const v of [p.score, p.filtered, p.threshold]) {
      if (v !== null && v !== undefined && Number.isFinite(v)) {
        lo = Math.min(lo, v);
        hi = Math.max(hi, v);
      }
    }
  }
  if (!Number.isFinite(lo)) return;
  if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
  const pad = (hi - lo) * 0.08;
  lo -= pad;
  hi += pad;
  const n = trace.length;
  const x = (i) => (n === 1 ? w / 2 : (i / (n - 1)) * (w - 4) + 2);
  const y = (v) => h - ((v - lo) / (hi - lo)) * h;
  // disengaged spans
  ctx.fillStyle = "rgba(209, 36, 47, 0.18)";
  trace.forEach((p, i) => { if (!p.assist) ctx.fillRect(x(i) - w / n / 2, 0, w / n + 1, h); });
  const line = (key, color, width) => {
    ctx.strokeStyle = color;
    ctx.lineWidth = width;
    ctx.beginPath();
    let pen = false;
    trace.forEach((p, i) => {
      const v = p[key];
      if (v === null || v === undefined || !Number.isFinite(v)) { pen = false; return; }
      if (pen) ctx.lineTo(x(i), y(v)); else ctx.moveTo(x(i), y(v));
      pen = true;
    });
    ctx.stroke();
  };
  line("score", "#7d8896", 1.5);
  line("filtered", "#58a6ff", 2.5);
  ctx.setLineDash([8, 6]);
  line("threshold", "#d29922", 2);
  ctx.setLineDash([]);
}

// ---- models ----

function applyStats(list) {
  for (const s of list) {
    if (!s || !s.model) continue;
    state.models.set(s.model + "/" + s.version, s);
  }
  renderModels();
}

function renderModels() {
  const body = $("#models tbody");
  $("#no-models").hidden = state.models.size > 0;
  for (const [key, s] of state.models) {
    let row = body.querySelector('tr[data-model="' + CSS.escape(key) + '"]');
    if (!row) {
      row = el("tr");
      row.dataset.model = key;
      for (let i = 0; i < 10; i++) row.append(el("td"));
      body.append(row);
    }
    const lat = s.latency_ms || {};
    const dec = s.decisions || {};
    const cells = [
      s.model + " v" + s.version,
      s.architecture || "",
      String(s.active_streams),
      fmt(s.windows_per_s, 1),
      s.ood_rate === null ? "–" : (100 * s.ood_rate).toFixed(1) + " %",
      fmt(lat.p50, 3),
      fmt(lat.p90, 3),
      fmt(lat.p99, 3),
      String(dec.assist ?? 0),
      String(dec.disengage ?? 0),
    ];
    cells.forEach((t, i) => { row.children[i].textContent = t; });
  }
  renderCompare();
}

function pct(x) {
  return x === null || x === undefined ? "–" : (100 * x).toFixed(1) + " %";
}

// Side by side: each primary with each of its shadows, on the same windows.
function renderCompare() {
  const body = $("#compare tbody");
  let n = 0;
  for (const [, s] of state.models) {
    for (const c of s.shadows || []) {
      n++;
      const key = s.model + "@" + s.version + "|" + c.shadow;
      let row = body.querySelector('tr[data-pair="' + CSS.escape(key) + '"]');
      if (!row) {
        row = el("tr");
        row.dataset.pair = key;
        for (let i = 0; i < 9; i++) row.append(el("td"));
        body.append(row);
      }
      const lat = s.latency_ms || {};
      const clat = c.latency_ms || {};
      const cells = [
        s.model + " v" + s.version,
        c.shadow.replace("@", " v"),
        pct(c.agreement),
        pct(s.ood_rate),
        pct(c.ood_rate),
        fmt(lat.p99, 3),
        fmt(clat.p99, 3),
        String(c.results ?? 0),
        String(c.skipped ?? 0),
      ];
      cells.forEach((t, i) => { row.children[i].textContent = t; });
    }
  }
  $("#no-compare").hidden = n > 0;
}

// ---- the fleet ----

function applyFleet(f) {
  state.fleet = f || null;
  $("#fleet").hidden = !f;
  if (!f) return;
  const body = $("#boxes tbody");
  const seen = new Set();
  for (const b of f.boxes) {
    seen.add(b.server);
    let row = [...body.children].find((r) => r.dataset.box === b.server);
    if (!row) {
      row = el("tr");
      row.dataset.box = b.server;
      for (let i = 0; i < 8; i++) row.append(el("td"));
      body.append(row);
    }
    row.classList.toggle("local", !!b.local);
    row.classList.toggle("quiet", b.heard_ms_ago > 5000);
    const models = b.models || [];
    let rate = 0, judged = 0, ood = 0, p99 = null;
    for (const s of models) {
      rate += s.windows_per_s || 0;
      if (s.ood_rate !== null && s.ood_rate !== undefined) { judged += s.judged || 0; ood += (s.judged || 0) * s.ood_rate; }
      const q = s.latency_ms && s.latency_ms.p99;
      if (q !== null && q !== undefined) p99 = p99 === null ? q : Math.max(p99, q);
    }
    const cells = [
      b.server,
      String(b.devices),
      String(b.streaming),
      String(models.length),
      fmt(rate, 1),
      judged > 0 ? pct(ood / judged) : "–",
      fmt(p99, 3),
      b.local ? "now" : fmt(b.heard_ms_ago / 1000, 1) + " s ago",
    ];
    cells.forEach((t, i) => { row.children[i].textContent = t; });
  }
  for (const r of [...body.children]) if (!seen.has(r.dataset.box)) r.remove();
  $("#untracked").textContent = f.untracked > 0
    ? f.untracked + " samples past the caps (" + f.limits.boxes + " boxes, " + f.limits.devices + " devices) not shown"
    : "";
}

// ---- events ----

function applyEvent(ev) {
  const list = $("#events");
  const when = new Date(ev.time_ms).toLocaleTimeString();
  const what = [ev.kind, ev.device, ev.model && ev.model + (ev.version ? " v" + ev.version : ""), ev.reason]
    .filter(Boolean)
    .join(" · ");
  list.prepend(el("li", "", when + "  " + what));
  while (list.children.length > 50) list.lastChild.remove();
}

function refreshEmpty() {
  $("#no-devices").hidden = state.devices.size > 0;
  $("#device-count").textContent = String(state.devices.size);
  for (const g of [...$("#devices").children]) {
    const n = g.querySelector(".box-devices").children.length;
    if (n === 0) { g.remove(); continue; }
    g.querySelector("h3").textContent = g.dataset.box + " · " + n + (n === 1 ? " device" : " devices");
  }
}

// ---- the feed ----

function connect() {
  const source = new EventSource("/v1/events");
  source.addEventListener("open", () => { state.connected = true; setConn("live", "live"); });
  source.addEventListener("error", () => {
    state.connected = false;
    setConn(source.readyState === EventSource.CLOSED ? "down" : "connecting",
      source.readyState === EventSource.CLOSED ? "disconnected" : "reconnecting");
  });
  source.addEventListener("snapshot", (m) => {
    const snap = JSON.parse(m.data);
    state.server = snap.server;
    $("#server").textContent = snap.server;
    const seen = new Set();
    for (const d of snap.devices) { applyDevice(d); seen.add(deviceKey(d)); }
    for (const [id, dev] of state.devices) {
      if (!seen.has(id)) { dev.el.remove(); state.devices.delete(id); }
    }
    applyStats(snap.models);
    applyFleet(snap.fleet);
    $("#events").replaceChildren();
    for (const ev of snap.events || []) applyEvent(ev);
    refreshEmpty();
    state.updates++;
  });
  source.addEventListener("devices", (m) => {
    const msg = JSON.parse(m.data);
    for (const d of msg.devices) applyDevice(d);
    refreshEmpty();
    $("#clock").textContent = new Date(msg.time_ms).toLocaleTimeString();
    state.updates++;
  });
  source.addEventListener("stats", (m) => { applyStats(JSON.parse(m.data)); state.updates++; });
  source.addEventListener("event", (m) => { applyEvent(JSON.parse(m.data)); });
  source.addEventListener("fleet", (m) => { applyFleet(JSON.parse(m.data)); state.updates++; });
}

refreshEmpty();
renderModels();
connect();
