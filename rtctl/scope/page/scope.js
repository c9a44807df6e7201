// rtctl scope: the live page. One Server-Sent Events stream (/stream) brings the run's
// description ("run"), batches of samples ("samples": rows of the run's "fields"), every
// event ("event") and the scope's status ("status"); this script keeps the last seconds
// and draws them on one canvas, the modes as bands behind the traces.
"use strict";

const WINDOW_S = 10;        // the time window shown
const KEEP_S = 12;          // samples kept
const READOUT_MS = 100;     // readout refresh (a number changing at 100 Hz cannot be read)
const MODE_COLORS = {
  IDLE: "#9aa3ad", ARMED: "#e0a100", CATCHING: "#8e6cd6", RUNNING: "#2e9e48",
  STOPPED: "#5b7fa6", FAULT: "#d62828", CHECKING: "#2a9d8f", SWINGING: "#e76f51",
};
const COLORS = { actuated: "#1f5fbf", ref: "#222222", unactuated: "#7b2cbf", force: "#c05600",
  clamp: "#d62828", lateness: "#444444", sync: "#2a9d8f", grid: "#e6e9ee", axis: "#5e6878", fault: "#d62828" };

const state = {
  run: null, F: {}, samples: [], events: [], status: { state: "waiting", text: "waiting for the run" },
  connection: "connecting", refusal: "", dirty: true,
};

const $ = (id) => document.getElementById(id);

// -- the stream -------------------------------------------------------------------------
function connect() {
  const source = new EventSource("stream");
  source.addEventListener("run", (e) => onRun(JSON.parse(e.data)));
  source.addEventListener("samples", (e) => onSamples(JSON.parse(e.data)));
  source.addEventListener("event", (e) => onEvent(JSON.parse(e.data)));
  source.addEventListener("status", (e) => { state.status = JSON.parse(e.data); renderStatus(); state.dirty = true; });
  source.onopen = () => { state.connection = "connected"; state.refusal = ""; renderStatus(); };
  source.onerror = () => {
    if (source.readyState === EventSource.CLOSED) {  // answered, but not with a stream: refused?
      source.close();
      fetch("status.json", { cache: "no-store" }).then((r) => r.json()).then((s) => {
        state.connection = s.clients >= s.max_clients ? "refused" : "disconnected";
        state.refusal = s.clients >= s.max_clients
          ? `refused: ${s.max_clients} live streams already (--max-clients ${s.max_clients}); retrying` : "";
        renderStatus();
      }).catch(() => { state.connection = "disconnected"; renderStatus(); });
      setTimeout(connect, 3000);
    } else {
      state.connection = "disconnected";  // the browser retries by itself
    }
    renderStatus();
  };
}

function onRun(run) {
  state.run = run;
  state.F = Object.fromEntries(run.fields.map((name, i) => [name, i]));
  state.samples = [];
  state.events = [];
  $("run-name").textContent = run.name;
  $("run-plant").textContent = run.plant;
  $("run-controller").textContent = run.controller;
  $("run-rate").textContent = `${fmt(run.rate_hz, 0)} Hz · shown ${fmt(run.sample_rate_hz, 0)}/s`;
  $("run-clamp").textContent = run.input_limit == null ? "–" : `±${fmt(run.input_limit, 2)} ${run.units.force_cmd || ""}`;
  $("label-actuated").textContent = `${run.actuated} (${run.units[run.actuated] || ""})`;
  $("label-unactuated").textContent = `${run.unactuated} (${run.units[run.unactuated] || ""})`;
  $("readout-actuated").dataset.name = run.actuated;
  $("readout-unactuated").dataset.name = run.unactuated;
  renderLegend();
  renderEvents();
  state.dirty = true;
}

function onSamples(rows) {
  const s = state.samples;
  for (const row of rows) s.push(row);
  if (s.length) {
    const tLast = s[s.length - 1][state.F.t];
    let drop = 0;
    while (drop < s.length && s[drop][state.F.t] < tLast - KEEP_S) drop++;
    if (drop) s.splice(0, drop);
  }
  state.dirty = true;
}

function onEvent(event) {
  state.events.push(event);
  if (state.events.length > 500) state.events.splice(0, state.events.length - 500);
  renderEvents();
  state.dirty = true;
}

// -- text -------------------------------------------------------------------------------
function fmt(value, digits, signed = false) {
  if (value == null || !Number.isFinite(value)) return "–";
  const text = value.toFixed(digits);
  return signed && value >= 0 ? `+${text}` : text;
}

function renderStatus() {
  const el = $("status");
  let shown = state.connection;
  let text;
  if (state.connection === "connected") {
    shown = state.status.state;
    text = `connected · ${state.status.text}`;
  } else if (state.connection === "refused") {
    text = state.refusal;
  } else if (state.connection === "connecting") {
    text = "connecting…";
  } else {
    text = "disconnected from the scope · retrying";
  }
  el.dataset.state = shown;
  el.title = text;
  $("status-text").textContent = text;
}

function renderLegend() {
  const legend = $("legend");
  legend.textContent = "";
  const add = (html) => { const span = document.createElement("span"); span.innerHTML = html; legend.appendChild(span); };
  add("<b>modes</b>");
  for (const [name, color] of Object.entries(MODE_COLORS)) {
    add(`<span class="swatch" style="background:${color}"></span>${name}`);
  }
  legend.appendChild(Object.assign(document.createElement("span"), { className: "sep" }));
  const run = state.run || { actuated: "x", unactuated: "theta" };
  add(`<span class="trace" style="border-color:${COLORS.actuated}"></span>${run.actuated}`);
  add(`<span class="trace" style="border-color:${COLORS.ref};border-top-style:dashed"></span>reference`);
  add(`<span class="trace" style="border-color:${COLORS.unactuated}"></span>${run.unactuated}`);
  add(`<span class="trace" style="border-color:${COLORS.force}"></span>force sent`);
  add(`<span class="trace" style="border-color:${COLORS.clamp};border-top-style:dashed"></span>clamp`);
  add(`<span class="trace" style="border-color:${COLORS.lateness}"></span>lateness`);
  add(`<span class="trace" style="border-color:${COLORS.sync}"></span>SYNC → COMMAND`);
  add(`<span class="trace" style="border-color:${COLORS.fault};border-top-width:3px"></span>fault`);
}

function renderEvents() {
  const list = $("events");
  list.textContent = "";
  const rate = state.run ? state.run.rate_hz : 1000;
  for (const e of state.events.slice(-200).reverse()) {
    const li = document.createElement("li");
    li.className = e.kind || "note";
    const when = e.cycle == null ? "" : `cycle ${e.cycle} · ${fmt(e.cycle / rate, 3)} s`;
    const text = e.kind === "fault" && e.reason && !(e.text || "").includes(e.reason) ? `${e.text}: ${e.reason}` : e.text;
    li.innerHTML = `<span class="cyc"></span><span class="kind"></span><span class="text"></span>`;
    li.querySelector(".cyc").textContent = when;
    li.querySelector(".kind").textContent = e.kind || "";
    li.querySelector(".text").textContent = text || "";
    list.appendChild(li);
  }
}

function setValue(id, value, text) {
  const el = $(id);
  el.dataset.value = value == null ? "" : String(value);
  el.textContent = text;
}

function renderReadout() {
  const s = state.samples;
  const run = state.run;
  if (!run || !s.length) return;
  const F = state.F;
  const last = s[s.length - 1];
  const u = run.units;
  $("readout").dataset.cycle = String(last[F.cycle]);
  setValue("readout-cycle", last[F.cycle], String(last[F.cycle]));
  const a = last[F[run.actuated]], b = last[F[run.unactuated]], ref = last[F.ref], force = last[F.force_cmd];
  const withUnit = (v, digits, unit) => (v == null || !Number.isFinite(v) ? "no estimate" : `${fmt(v, digits, true)} ${unit || ""}`);
  setValue("readout-actuated", a, withUnit(a, 4, u[run.actuated]));
  setValue("readout-ref", ref, `${fmt(ref, 4, true)} ${u.ref || ""}`);
  setValue("readout-unactuated", b, withUnit(b, 4, u[run.unactuated]));
  const degrees = u[run.unactuated] === "rad" && Number.isFinite(b) ? ` · ${fmt(b * 180 / Math.PI, 1, true)}°` : "";
  $("label-unactuated").textContent = `${run.unactuated} (${u[run.unactuated] || ""})${degrees}`;
  setValue("readout-force", force, `${fmt(force, 2, true)} ${u.force_cmd || ""}`);
  const mode = run.modes[String(last[F.mode])] || "?";
  const chip = $("readout-mode");
  setValue("readout-mode", last[F.mode], mode);
  chip.dataset.name = mode;
  chip.style.background = MODE_COLORS[mode] || "#9aa3ad";
  const tLast = last[F.t];
  let late = null, overruns = 0, missed = 0;
  for (let i = s.length - 1; i >= 0 && s[i][F.t] > tLast - WINDOW_S; i--) {
    overruns += s[i][F.overruns] || 0;
    missed += s[i][F.missed_sensors] || 0;
    const l = s[i][F.lateness_max_us];
    if (s[i][F.t] > tLast - 1 && l != null && (late == null || l > late)) late = l;
  }
  setValue("readout-lateness", late, late == null ? "n/a (lockstep)" : `${fmt(late, 1)} us`);
  const counts = $("readout-counts");
  counts.dataset.overruns = String(overruns);
  counts.dataset.missed = String(missed);
  counts.textContent = `${overruns} · ${missed}`;
  counts.previousElementSibling.title = `overruns and cycles without a SENSOR in the last ${WINDOW_S} s`;
}

// -- the plot ---------------------------------------------------------------------------
const canvas = $("plot");
const ctx = canvas.getContext("2d");
const MARGIN = { left: 74, right: 16, top: 22, bottom: 28, gap: 14 };

function niceStep(span, target) {
  const raw = span / target;
  const pow = 10 ** Math.floor(Math.log10(raw));
  const m = raw / pow;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * pow;
}

function range(values, { minSpan, symmetric = false, zero = false, fixed = null }) {
  if (fixed) return fixed;
  let lo = Infinity, hi = -Infinity;
  for (const v of values) if (v != null && Number.isFinite(v)) { if (v < lo) lo = v; if (v > hi) hi = v; }
  if (!Number.isFinite(lo)) { lo = -minSpan / 2; hi = minSpan / 2; }
  if (zero) lo = Math.min(0, lo);
  if (symmetric) { const m = Math.max(Math.abs(lo), Math.abs(hi), minSpan / 2); lo = -m; hi = m; }
  if (hi - lo < minSpan) { const c = (hi + lo) / 2; lo = c - minSpan / 2; hi = c + minSpan / 2; }
  const pad = (hi - lo) * 0.08;
  return [zero && lo >= 0 ? 0 : lo - pad, hi + pad];
}

function panelsFor(run) {
  const u = run.units;
  const limit = run.input_limit;
  return [
    { title: `${run.actuated} (${u[run.actuated] || ""}) and its reference`, weight: 1.1,
      series: [{ field: "ref", color: COLORS.ref, dash: [6, 4] }, { field: run.actuated, color: COLORS.actuated }],
      scale: { minSpan: 0.02 } },
    { title: `${run.unactuated} (${u[run.unactuated] || ""})`, weight: 1,
      series: [{ field: run.unactuated, color: COLORS.unactuated }], scale: { minSpan: 0.01, symmetric: true } },
    { title: `force sent (${u.force_cmd || ""})${limit == null ? "" : `, clamp ±${fmt(limit, 2)} ${u.force_cmd || ""}`}`, weight: 1,
      series: [{ field: "force_cmd", color: COLORS.force }],
      scale: limit == null ? { minSpan: 1, symmetric: true } : { fixed: [-limit * 1.15, limit * 1.15] },
      lines: limit == null ? [] : [limit, -limit] },
    { title: "lateness, max per sample (us) · SYNC → COMMAND (us)", weight: 0.8,
      series: [{ field: "lateness_max_us", color: COLORS.lateness }, { field: "sync_to_command_us", color: COLORS.sync }],
      scale: { minSpan: 50, zero: true } },
  ];
}

function resize() {
  const ratio = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * ratio) || canvas.height !== Math.round(h * ratio)) {
    canvas.width = Math.round(w * ratio);
    canvas.height = Math.round(h * ratio);
  }
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  return [w, h];
}

function draw() {
  const [w, h] = resize();
  ctx.clearRect(0, 0, w, h);
  ctx.font = "12px system-ui, sans-serif";
  const run = state.run;
  const s = state.samples;
  if (!run || !s.length) {
    ctx.fillStyle = COLORS.axis;
    ctx.font = "16px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.fillText(run ? "the run has no cycles yet" : state.status.text || "waiting for the run", w / 2, h / 2);
    ctx.textAlign = "left";
    return;
  }
  const F = state.F;
  const tEnd = s[s.length - 1][F.t];
  // a young run grows from the left edge; then the window scrolls, now at the right edge
  const t0 = tEnd - s[0][F.t] < WINDOW_S ? s[0][F.t] : tEnd - WINDOW_S, tSpan = WINDOW_S;
  const x0 = MARGIN.left, x1 = w - MARGIN.right;
  const X = (t) => x0 + ((t - t0) / tSpan) * (x1 - x0);
  let first = 0;
  while (first < s.length - 1 && s[first][F.t] < t0) first++;
  const visible = s.slice(Math.max(0, first - 1));

  const panels = panelsFor(run);
  const total = panels.reduce((a, p) => a + p.weight, 0);
  const usable = h - MARGIN.top - MARGIN.bottom - MARGIN.gap * (panels.length - 1);
  let y = MARGIN.top;
  const tStep = niceStep(tSpan, 10);
  for (const panel of panels) {
    const ph = (usable * panel.weight) / total;
    const values = [];
    for (const series of panel.series) for (const row of visible) values.push(row[F[series.field]]);
    for (const l of panel.lines || []) values.push(l);
    const [lo, hi] = range(values, panel.scale);
    const Y = (v) => y + ph - ((v - lo) / (hi - lo)) * ph;
    // mode bands
    for (let i = 0; i < visible.length; ) {
      let j = i;
      while (j + 1 < visible.length && visible[j + 1][F.mode] === visible[i][F.mode]) j++;
      const name = run.modes[String(visible[i][F.mode])];
      const tA = Math.max(visible[i][F.t], t0);
      const tB = j + 1 < visible.length ? visible[j + 1][F.t] : visible[j][F.t];
      ctx.fillStyle = MODE_COLORS[name] || "#9aa3ad";
      ctx.globalAlpha = name === "FAULT" ? 0.22 : 0.13;
      ctx.fillRect(X(tA), y, Math.max(X(tB) - X(tA), 1), ph);
      ctx.globalAlpha = 1;
      i = j + 1;
    }
    // grid and axes
    ctx.strokeStyle = COLORS.grid;
    ctx.lineWidth = 1;
    ctx.fillStyle = COLORS.axis;
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    const vStep = niceStep(hi - lo, Math.max(2, Math.min(5, ph / 30)));  // a label every 30 px or more
    const digits = Math.max(0, -Math.floor(Math.log10(vStep)));
    for (let v = Math.ceil(lo / vStep) * vStep; v <= hi; v += vStep) {
      ctx.beginPath(); ctx.moveTo(x0, Y(v)); ctx.lineTo(x1, Y(v)); ctx.stroke();
      ctx.fillText(fmt(Math.abs(v) < vStep / 1e6 ? 0 : v, digits), x0 - 6, Y(v));
    }
    for (let t = Math.ceil(t0 / tStep) * tStep; t <= tEnd + 1e-9; t += tStep) {
      ctx.beginPath(); ctx.moveTo(X(t), y); ctx.lineTo(X(t), y + ph); ctx.stroke();
    }
    ctx.strokeStyle = "#c3c9d1";
    ctx.strokeRect(x0, y, x1 - x0, ph);
    // the clamp
    for (const l of panel.lines || []) {
      ctx.strokeStyle = COLORS.clamp; ctx.setLineDash([7, 5]); ctx.lineWidth = 1.5;
      ctx.beginPath(); ctx.moveTo(x0, Y(l)); ctx.lineTo(x1, Y(l)); ctx.stroke();
      ctx.setLineDash([]);
    }
    // traces
    ctx.save();
    ctx.beginPath(); ctx.rect(x0, y, x1 - x0, ph); ctx.clip();
    for (const series of panel.series) {
      const k = F[series.field];
      if (k == null) continue;
      ctx.strokeStyle = series.color; ctx.lineWidth = 1.6; ctx.setLineDash(series.dash || []);
      ctx.beginPath();
      let pen = false;
      for (const row of visible) {
        const v = row[k];
        if (v == null || !Number.isFinite(v)) { pen = false; continue; }
        if (pen) ctx.lineTo(X(row[F.t]), Y(v)); else { ctx.moveTo(X(row[F.t]), Y(v)); pen = true; }
      }
      ctx.stroke();
      ctx.setLineDash([]);
    }
    ctx.restore();
    // title
    ctx.textAlign = "left"; ctx.textBaseline = "top";
    ctx.font = "600 12px system-ui, sans-serif";
    const tw = ctx.measureText(panel.title).width;
    ctx.fillStyle = "rgba(255,255,255,0.85)";
    ctx.fillRect(x0 + 4, y + 3, tw + 8, 16);
    ctx.fillStyle = COLORS.axis;
    ctx.fillText(panel.title, x0 + 8, y + 5);
    ctx.font = "12px system-ui, sans-serif";
    y += ph + MARGIN.gap;
  }
  // time axis
  ctx.fillStyle = COLORS.axis; ctx.textAlign = "center"; ctx.textBaseline = "top";
  for (let t = Math.ceil(t0 / tStep) * tStep; t <= tEnd + 1e-9; t += tStep) {
    ctx.fillText(fmt(t, tStep < 1 ? 1 : 0), X(t), h - MARGIN.bottom + 6);
  }
  ctx.textAlign = "right";
  ctx.fillText("t (s)", x0 - 6, h - MARGIN.bottom + 6);
  // faults: a red line through every panel, the reason on top
  const rate = run.rate_hz;
  for (const e of state.events) {
    if (e.kind !== "fault" || e.cycle == null) continue;
    const t = e.cycle / rate;
    if (t < t0 || t > tEnd + 0.5) continue;
    const xf = Math.min(X(t), x1);
    ctx.strokeStyle = COLORS.fault; ctx.lineWidth = 2.5;
    ctx.beginPath(); ctx.moveTo(xf, MARGIN.top - 4); ctx.lineTo(xf, h - MARGIN.bottom); ctx.stroke();
    const label = `FAULT: ${e.reason || e.text}`;
    ctx.font = "600 12px system-ui, sans-serif";
    const lw = Math.min(ctx.measureText(label).width, x1 - x0 - 8);
    const lx = Math.max(x0, Math.min(xf - lw / 2, x1 - lw));
    ctx.fillStyle = "#fff0f0"; ctx.fillRect(lx - 3, 2, lw + 6, 16);
    ctx.fillStyle = COLORS.fault; ctx.textAlign = "left"; ctx.textBaseline = "top";
    ctx.fillText(label, lx, 4, lw);
    ctx.font = "12px system-ui, sans-serif";
  }
}

function frame() {
  if (state.dirty) { state.dirty = false; draw(); }
  requestAnimationFrame(frame);
}

window.addEventListener("resize", () => { state.dirty = true; });
fetch("status.json", { cache: "no-store" }).then((r) => r.json()).then((s) => {
  $("foxglove-url").textContent = s.urls && s.urls.foxglove ? s.urls.foxglove : "not served (--foxglove-port -1)";
}).catch(() => {});
renderLegend();
renderStatus();
setInterval(renderReadout, READOUT_MS);
connect();
requestAnimationFrame(frame);
