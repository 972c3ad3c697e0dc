// The clinic page: state from the server's websocket (10 a second), actions by POST.
"use strict";

const $ = (id) => document.getElementById(id);
const live = [];            // telemetry rows: t, p_open, p_open2, cmd, mode, faults, x, F, e1..e8
const LIVE_S = 10;
let state = null;
const CHANNEL_COLOURS = ["#1565c0", "#c62828", "#2e7d32", "#6a1b9a", "#ef6c00", "#00838f",
                         "#5d4037", "#ad1457"];

async function post(action, body) {
  const r = await fetch("/api/" + action, {method: "POST",
    headers: {"Content-Type": "application/json"}, body: JSON.stringify(body || {})});
  const j = await r.json();
  if (!j.ok) say(j.error, "error");
  return j;
}

async function get(what) {
  const r = await fetch("/api/" + what);
  const j = await r.json();
  if (!j.ok) say(j.error, "error");
  return j;
}

const local = [];           // the page's own messages (errors of its requests)
function say(text, level) {
  local.push({t: new Date().toTimeString().slice(0, 8), at: Date.now(),
              level: level || "info", text});
  renderMessages();
}

// The server's messages and the page's own, one list in the order they happened (oldest
// first, the newest last), whoever said them.
function renderMessages() {
  const all = ((state && state.messages) || []).concat(local.slice(-6));
  all.sort((a, b) => a.at - b.at);
  $("messages").innerHTML = all.slice(-6).map(
    (m) => `<div class="${m.level}" data-at="${m.at}">${m.t} ${escapeHtml(m.text)}</div>`
  ).join("");
}

function escapeHtml(s) {
  return String(s).replace(/[&<>"]/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;",
                                              '"': "&quot;"}[c]));
}

// ---------------------------------------------------------------------------- tabs

document.querySelectorAll(".tab").forEach((b) => b.addEventListener("click", () => {
  document.querySelectorAll(".tab").forEach((x) => x.classList.remove("active"));
  b.classList.add("active");
  document.querySelectorAll(".panel").forEach((p) => p.classList.add("hidden"));
  $("tab-" + b.dataset.tab).classList.remove("hidden");
  if (b.dataset.tab === "history") loadHistory();
}));

// ------------------------------------------------------------------------- actions

$("btn-connect").onclick = async () => {
  $("conn").textContent = "connecting...";
  const j = await post("connect", {port: $("port").value, ble: $("ble").value});
  if (!j.ok) $("conn").textContent = "not connected";  // the server says "connected to ..."
};
$("btn-record").onclick = () => post("record", {
  protocol: document.querySelector("input[name=protocol]:checked").value});
$("btn-pause").onclick = () => post("pause");
$("btn-resume").onclick = () => post("resume");
$("btn-redo").onclick = () => post("redo");
$("btn-stop").onclick = () => post("stop");
$("btn-check-stop").onclick = () => post("stop");
$("btn-train").onclick = () => post("train");
$("btn-deploy").onclick = () => post("deploy");
$("btn-check").onclick = () => post("check", {cycles: 2});
$("btn-review").onclick = loadReview;
$("btn-history").onclick = loadHistory;
$("btn-log").onclick = loadLog;

async function loadReview() {
  const j = await get("review");
  if (!j.ok) return;
  const r = j.review;
  const per = Object.entries(r.seconds_per_instruction).map(([k, v]) => `${k} ${v} s`)
    .join(", ");
  $("review-text").innerHTML = `<p><b>${escapeHtml(r.name)}</b>: subject ${escapeHtml(r.subject)},
    ${r.duration_s} s, ${r.rows} rows, ${r.with_device ? "with the device" : "cues only"};
    ${per}; ${r.labelled_frames} of ${r.frames} frames labelled, ${r.open_frames} open.</p>`;
  drawReview(r);
}

async function loadHistory() {
  const j = await get("history");
  if (!j.ok) return;
  const h = j.history;
  const table = (rows, cols) => rows.length ? "<table><tr>" + cols.map((c) => `<th>${c[0]}</th>`)
    .join("") + "</tr>" + rows.map((r) => "<tr>" + cols.map((c) =>
      `<td>${escapeHtml(c[1](r))}</td>`).join("") + "</tr>").join("") + "</table>"
    : "<p>none yet</p>";
  $("history").innerHTML =
    "<h3>Sessions</h3>" + table(h.sessions, [["file", (r) => r.name], ["recorded", (r) => r.date],
                                             ["bytes", (r) => r.bytes]]) +
    "<h3>Models</h3>" + table(h.models, [["model", (r) => r.model_id],
      ["L_O", (r) => r.l_open.toFixed(2)], ["L_C", (r) => r.l_close.toFixed(2)],
      ["cross-validated correct events", (r) => r.cv]]) +
    "<h3>Checks</h3>" + table(h.checks, [["check", (r) => r.name], ["model", (r) => r.model_id],
      ["correct events", (r) => r.correct],
      ["accuracy", (r) => (100 * r.accuracy).toFixed(0) + " %"]]);
}

async function loadLog() {
  const j = await get("log");
  if (!j.ok) return;
  $("log").innerHTML = "<table><tr><th>boot</th><th>uptime s</th><th>level</th><th>code</th>" +
    "<th>text</th></tr>" + j.log.slice().reverse().map((r) =>
      `<tr class="lvl-${r.level}"><td>${r.boot}</td><td>${r.t_s.toFixed(3)}</td>` +
      `<td>${r.level}</td><td>${escapeHtml(r.code)}</td><td>${escapeHtml(r.text)}</td></tr>`)
      .join("") + "</table>";
}

// ------------------------------------------------------------------------- drawing

function drawEmg() {
  const c = $("emg"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const left = 46, w = c.width - left - 8, lane = (c.height - 22) / 8;
  if (!live.length) return;
  const tEnd = live[live.length - 1][0], t0 = tEnd - LIVE_S;
  g.font = "11px sans-serif";
  // one fixed scale for every channel (so channels compare): the largest value seen
  let peak = 1;
  for (const r of live) for (let ch = 0; ch < 8; ch++) peak = Math.max(peak, r[8 + ch]);
  for (let ch = 0; ch < 8; ch++) {
    const base = 4 + (ch + 1) * lane;
    g.fillStyle = "#3b4b5a";
    g.fillText("ch " + (ch + 1), 4, base - lane / 2 + 4);
    g.strokeStyle = "#e0e6eb";
    g.beginPath(); g.moveTo(left, base); g.lineTo(left + w, base); g.stroke();
    g.strokeStyle = CHANNEL_COLOURS[ch];
    g.beginPath();
    let first = true;
    for (const r of live) {
      if (r[0] < t0) continue;
      const x = left + (r[0] - t0) / LIVE_S * w, y = base - r[8 + ch] / peak * (lane - 2);
      if (first) { g.moveTo(x, y); first = false; } else g.lineTo(x, y);
    }
    g.stroke();
  }
  g.fillStyle = "#3b4b5a";
  g.fillText(`full lane = ${peak} (envelope units: sum of |x| over 40 samples)`, left,
             c.height - 4);
  g.fillText("-10 s", left, c.height - 12 > 0 ? c.height - 14 : 0);
  g.fillText("now", left + w - 20, c.height - 14);
}

function drawPopen() {
  const c = $("pop"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const left = 46, w = c.width - left - 8, top = 8, h = c.height - 30;
  const y = (v) => top + (1 - v) * h;
  g.font = "11px sans-serif"; g.fillStyle = "#3b4b5a";
  for (const v of [0, 0.5, 1]) {
    g.fillText(v.toFixed(1), 8, y(v) + 4);
    g.strokeStyle = "#eef1f4"; g.beginPath(); g.moveTo(left, y(v)); g.lineTo(left + w, y(v));
    g.stroke();
  }
  const th = (state && state.thresholds) || {};
  g.setLineDash([6, 4]);
  if (th.l_open != null) {
    g.strokeStyle = "#2e7d32"; g.beginPath();
    g.moveTo(left, y(th.l_open / 1000)); g.lineTo(left + w, y(th.l_open / 1000)); g.stroke();
  }
  if (th.l_close != null) {
    g.strokeStyle = "#607d8b"; g.beginPath();
    g.moveTo(left, y(1 - th.l_close / 1000)); g.lineTo(left + w, y(1 - th.l_close / 1000));
    g.stroke();
  }
  g.setLineDash([]);
  if (!live.length) return;
  const tEnd = live[live.length - 1][0], t0 = tEnd - LIVE_S;
  const trace = (idx, scale, colour, width) => {
    g.strokeStyle = colour; g.lineWidth = width; g.beginPath();
    let first = true;
    for (const r of live) {
      if (r[0] < t0) continue;
      let v = r[idx] * scale;
      if (idx === 3) v = r[3] === 1 ? 0.98 : (r[3] === 0 ? 0.02 : NaN);
      if (Number.isNaN(v)) { first = true; continue; }
      const x = left + (r[0] - t0) / LIVE_S * w;
      if (first) { g.moveTo(x, y(v)); first = false; } else g.lineTo(x, y(v));
    }
    g.stroke(); g.lineWidth = 1;
  };
  trace(3, 1, "#1565c0", 2);
  trace(2, 1 / 2000, "#ef6c00", 2);   // p_open2 is twice the median, in permille
  g.fillText("time: last 10 s", left, c.height - 6);
}

function drawReview(r) {
  const c = $("review-plot"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const left = 46, w = c.width - left - 8, lane = (c.height - 40) / 8;
  const n = r.t.length, t0 = r.t[0], t1 = r.t[n - 1];
  const X = (t) => left + (t - t0) / Math.max(1e-6, t1 - t0) * w;
  g.font = "11px sans-serif";
  for (let i = 0; i < n; i++) {
    const lab = r.labels[i];
    g.fillStyle = lab === 1 ? "#a5d6a7" : (lab === 0 ? "#cfd8dc" : "#ffffff");
    g.fillRect(X(r.t[i]), c.height - 30, Math.max(1, w / n + 1), 10);
  }
  for (let ch = 0; ch < 8; ch++) {
    const vals = r.emg[ch].slice().sort((a, b) => a - b);
    const p99 = Math.max(1, vals[Math.floor(vals.length * 0.99)]);
    const base = 4 + (ch + 1) * lane;
    g.fillStyle = "#3b4b5a"; g.fillText("ch " + (ch + 1), 4, base - lane / 2 + 4);
    g.strokeStyle = CHANNEL_COLOURS[ch]; g.beginPath();
    for (let i = 0; i < n; i++) {
      const yv = base - Math.min(1, r.emg[ch][i] / p99) * (lane - 2);
      if (i === 0) g.moveTo(X(r.t[i]), yv); else g.lineTo(X(r.t[i]), yv);
    }
    g.stroke();
  }
  g.fillStyle = "#3b4b5a";
  g.fillText(`0 s`, left, c.height - 6);
  g.fillText(`${(t1 - t0).toFixed(0)} s`, left + w - 24, c.height - 6);
}

// ---------------------------------------------------------------------- the state

let filled = false;
function render(s) {
  state = s;
  if (!filled && s.defaults) {  // the port the clinic was started with
    if (s.defaults.port && !$("port").value) $("port").value = s.defaults.port;
    if (s.defaults.ble && !$("ble").value) $("ble").value = s.defaults.ble;
    filled = true;
  }
  for (const f of s.frames) live.push(f);
  if (live.length) {
    const tEnd = live[live.length - 1][0];
    while (live.length && (live[0][0] < tEnd - LIVE_S - 1 || live[0][0] > tEnd)) live.shift();
  }
  $("conn").textContent = s.connected ? "connected" : (s.status && s.status.lost ?
    "device lost: reconnect" : "not connected");
  $("conn").className = "chip " + (s.connected ? "on" : "off");
  const st = s.status || {};
  $("st-mode").textContent = s.live_mode || st.mode || "-";
  const fl = s.live_faults && s.live_faults.length ? s.live_faults : (st.faults || []);
  $("st-faults").textContent = fl.length ? fl.join(", ") : (s.connected ? "none" : "-");
  $("st-faults").style.color = fl.length ? "#b71c1c" : "";
  $("st-model").textContent = st.model ? (st.model.model_id || "none") : "-";
  $("st-armband").textContent = s.connected ? (st.emg_streaming || s.frames.length ?
    "streaming" : (st.armband || "no EMG")) : "-";
  $("st-battery").textContent = st.armband_battery != null ? st.armband_battery + " %" :
    (s.connected ? "not reported yet" : "-");
  $("st-device").textContent = st.device_id || "-";

  const sc = s.screen;
  const cue = $("cue");
  if (sc.status === "paused") {
    cue.textContent = "PAUSED"; cue.className = "cue paused";
    $("cue-note").textContent = "Resume starts this phase again";
  } else if (sc.status === "lead") {
    cue.textContent = "GET READY"; cue.className = "cue relax";
    $("cue-note").textContent = "next: " + (sc.next || "").toUpperCase();
  } else {
    cue.textContent = sc.cue.toUpperCase(); cue.className = "cue " + sc.cue;
    $("cue-note").innerHTML = sc.note ? escapeHtml(sc.note) : "&nbsp;";
  }
  cue.dataset.cue = sc.status === "running" ? sc.cue : sc.status;
  $("countdown").textContent = sc.status === "idle" ? "" : sc.seconds_left.toFixed(1) + " s";
  $("phase").textContent = sc.phases ? `phase ${sc.phase + 1} of ${sc.phases}` : "";
  $("progress-bar").style.width = (100 * sc.progress).toFixed(1) + "%";

  const t = s.task;
  $("task-text").textContent = t ? `${t.kind}: ${t.status}${t.message ? " - " + t.message : ""}`
    + ` (${t.seconds} s)` : "No step running.";
  $("task").dataset.kind = t ? t.kind : "";
  $("task").dataset.status = t ? t.status : "";
  const busy = t && t.status === "running";
  for (const id of ["btn-record", "btn-train", "btn-deploy", "btn-check", "btn-connect"])
    $(id).disabled = busy || (!s.connected && id !== "btn-connect");
  if (t && t.kind === "train" && t.status === "done" && t.result.figures) {
    $("train-text").textContent = t.message;
    const want = t.result.figures.map((f) => `<img class="fig" src="/files/${f}">`).join("");
    if ($("train-figs").dataset.model !== t.result.model) {
      $("train-figs").innerHTML = want; $("train-figs").dataset.model = t.result.model;
    }
  }
  if (t && t.kind === "deploy") $("deploy-text").textContent = t.message;
  if (s.score && s.score.n_events === 0) {
    $("check-score").textContent = "scored from the first cue change";
  } else if (s.score) {
    $("check-score").textContent = `${s.score.n_correct}/${s.score.n_events} correct events, ` +
      `accuracy ${(100 * s.score.accuracy).toFixed(0)} %`;
  }
  renderMessages();
  drawEmg();
  drawPopen();
}

function connectSocket() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onmessage = (e) => render(JSON.parse(e.data));
  ws.onclose = () => setTimeout(connectSocket, 1000);
}
connectSocket();
