// kvd console page: live view, teleoperation (keyboard, gamepad), trials. No build step.
"use strict";

const TOKEN = new URLSearchParams(location.search).get("token") || "";
// Out of the address bar (history, screen shares, screenshots): the page keeps it in memory,
// and a reload carries the console's cookie.
if (TOKEN && window.history && history.replaceState) {
  const clean = new URL(location.href);
  clean.searchParams.delete("token");
  history.replaceState(null, "", clean.pathname + clean.search + clean.hash);
}
const HEARTBEAT_MS = 500;   // the server stops the robot when the control link goes silent
const JOG_REPEAT_MS = 100;  // held input is re-sent this often (the server's hold timeout is longer)
const DEADZONE = 0.15;      // gamepad sticks
const $ = (id) => document.getElementById(id);

// What the page knows; window.kvd is read by the browser tests and the benchmark.
const kvd = window.kvd = {
  state: null, frames: 0, frameTimes: [], latencies: [], control: false, results: {},
};

function wsUrl(path) {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  return `${proto}://${location.host}${path}?token=${encodeURIComponent(TOKEN)}`;
}

// ------------------------------------------------------------------ live view (any page)
let viewSocket = null;
let lastUrl = null;
function connectView() {
  viewSocket = new WebSocket(wsUrl("/ws/view"));
  viewSocket.binaryType = "blob";
  viewSocket.onopen = () => sendOverlays();
  viewSocket.onmessage = (ev) => {
    if (typeof ev.data === "string") { onState(JSON.parse(ev.data)); return; }
    const url = URL.createObjectURL(ev.data);
    const img = $("frame");
    img.onload = () => { if (lastUrl) URL.revokeObjectURL(lastUrl); lastUrl = url; };
    img.src = url;
    kvd.frames += 1;
    const now = performance.now();
    kvd.frameTimes.push(now);
    while (kvd.frameTimes.length && now - kvd.frameTimes[0] > 2000) kvd.frameTimes.shift();
  };
  viewSocket.onclose = () => setTimeout(connectView, 1000);
}

function sendOverlays() {
  const on = [...document.querySelectorAll("[data-overlay]")]
    .filter((b) => b.checked).map((b) => b.dataset.overlay);
  if (viewSocket && viewSocket.readyState === WebSocket.OPEN) {
    viewSocket.send(JSON.stringify({ type: "overlays", on }));
  }
}

const fmt = (v, digits, unit) => (v === null || v === undefined ? "-" : `${v.toFixed(digits)} ${unit}`);

function onState(s) {
  const prev = kvd.state;
  kvd.state = s;
  if (!prev) $("speed").value = Math.round(s.jog.default_speed * 100);
  const r = s.readouts;
  $("platform").textContent = `${s.info.platform || "?"}${s.info.phantom ? " · " + s.info.phantom : ""}`;
  $("session").textContent = `session ${s.session} · ${s.trials_done} trials saved`;
  $("r-inserted").textContent = fmt(r.inserted_mm, 1, "mm");
  $("r-rotation").textContent = fmt(r.rotation_deg, 0, "deg");
  $("r-distance").textContent = r.distance_to_target_mm === null ? "-"
    : `${r.distance_to_target_mm.toFixed(1)} mm (${r.distance_to_target_px.toFixed(0)} px)`;
  $("r-elapsed").textContent = fmt(r.elapsed_s, 1, "s");
  $("r-motor").textContent = fmt(r.motor_s, 1, "s");
  fillSelect($("target"), s.targets, s.selected_target);
  fillSelect($("policy"), s.policies, null);
  const t = s.trial;
  const running = t && t.active;
  $("trial-status").textContent = !t ? "none yet" : `#${t.number} ${t.mode} ${t.target}` +
    (running ? ` · running · ${t.steps} steps` : ` · ${t.reached ? "reached" : "not reached"} · ${t.end_reason}`);
  $("start").disabled = !kvd.control || running || !!s.busy || !!s.fault;
  $("retract").disabled = !kvd.control || running || !!s.busy || !!s.fault;
  $("takeover").hidden = !(running && t.mode === "autonomous");
  $("busy").textContent = s.busy || "";
  const f = $("fault");
  f.hidden = !s.fault;
  f.textContent = s.fault ? `FAULT: ${s.fault}. Motors stopped; restart the console.` : "";
  updateIncrement();
  const ls = s.last_step;
  $("last-step").textContent = !ls ? "-" :
    `step ${ls.step} (${ls.actor}): action [${ls.action.map((a) => a.toFixed(2)).join(", ")}]\n` +
    `executed ${ls.translation_mm.toFixed(1)} mm, ${ls.rotation_deg.toFixed(0)} deg` +
    `${ls.stalled ? " (stalled)" : ""}\nreward ${ls.reward.toFixed(3)}`;
  renderEvents(s.events, prev);
  // Key press -> move executed: the state that reports the press done.
  if (pressTimes.has(s.last_press)) {
    kvd.latencies.push(performance.now() - pressTimes.get(s.last_press));
    for (const p of pressTimes.keys()) if (p <= s.last_press) pressTimes.delete(p);
    const l = kvd.latencies.slice(-20).sort((a, b) => a - b);
    $("r-latency").textContent = `${l[Math.floor(l.length / 2)].toFixed(0)} ms`;
  }
  const ft = kvd.frameTimes;
  $("fps").textContent = ft.length > 1
    ? `${((ft.length - 1) * 1000 / (ft[ft.length - 1] - ft[0])).toFixed(1)} frames/s` : "";
}

function fillSelect(sel, values, selected) {
  const want = values.join("|");
  if (sel.dataset.values !== want) {
    sel.innerHTML = "";
    for (const v of values) sel.add(new Option(v, v));
    sel.dataset.values = want;
  }
  if (selected && document.activeElement !== sel && !sel.dataset.touched) sel.value = selected;
}

let shownEvent = 0;
function renderEvents(events, prev) {
  const list = $("events");
  for (const e of events) {
    if (e.id <= shownEvent) continue;
    shownEvent = e.id;
    const li = document.createElement("li");
    li.className = e.level;
    li.textContent = e.text;
    list.prepend(li);
    if (e.level === "refused") flash(list.parentElement);
  }
  while (list.children.length > 50) list.removeChild(list.lastChild);
}

function flash(el) { el.classList.remove("flash"); void el.offsetWidth; el.classList.add("flash"); }

// ------------------------------------------------------------------ control link (one page)
let controlSocket = null;
let nextId = 1;
function connectControl() {
  const ws = new WebSocket(wsUrl("/ws/control"));
  controlSocket = ws;
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "control") setControl(m.granted, m.reason);
    else if (m.type === "result") {
      kvd.results[m.id] = m;
      if (!m.ok) addLocalEvent("warning", m.error);
    }
  };
  ws.onclose = () => { if (controlSocket === ws) { controlSocket = null; setControl(false); } };
}

function setControl(granted, reason) {
  kvd.control = !!granted;
  const link = $("link");
  link.textContent = granted ? "controlling" : `watching${reason ? ": " + reason : ""}`;
  link.className = `tag ${granted ? "control" : "watch"}`;
  $("take-control").hidden = granted;
  if (kvd.state) onState(kvd.state);
}

function send(msg) {
  if (controlSocket && controlSocket.readyState === WebSocket.OPEN && kvd.control) {
    controlSocket.send(JSON.stringify(msg));
    return true;
  }
  return false;
}

function command(msg) {
  const id = nextId++;
  if (!send({ ...msg, id })) addLocalEvent("warning", "this page does not control the robot");
  return id;
}

function addLocalEvent(level, text) {
  const li = document.createElement("li");
  li.className = level;
  li.textContent = text;
  $("events").prepend(li);
}

function stopNow() {
  // STOP is everyone's: through the control link if this page has it, else the view link.
  const msg = JSON.stringify({ type: "stop" });
  if (controlSocket && controlSocket.readyState === WebSocket.OPEN) controlSocket.send(msg);
  else if (viewSocket && viewSocket.readyState === WebSocket.OPEN) viewSocket.send(msg);
  held.clear();
  press += 1;
}

// ------------------------------------------------------------------ teleoperation
const KEYS = {
  KeyW: ["push", 1], ArrowUp: ["push", 1], KeyS: ["push", -1], ArrowDown: ["push", -1],
  KeyA: ["rotate", 1], ArrowLeft: ["rotate", 1], KeyD: ["rotate", -1], ArrowRight: ["rotate", -1],
};
const held = new Set();
const pressTimes = new Map();
let press = 0;
let pad = { push: 0, rotate: 0 };
let lastAxes = { push: 0, rotate: 0 };

function speed() { return Number($("speed").value) / 100; }

function updateIncrement() {
  const j = kvd.state && kvd.state.jog;
  $("speed-text").textContent = `${$("speed").value} %`;
  if (j) {
    $("increment").textContent = `one increment: ${(j.translation_mm * speed()).toFixed(1)} mm, ` +
      `${(j.rotation_deg * speed()).toFixed(0)} deg (held: repeats after ${j.repeat_delay_s * 1000} ms)`;
  }
}

function axes() {
  let push = pad.push, rotate = pad.rotate;
  for (const code of held) { const [axis, sign] = KEYS[code]; if (axis === "push") push += sign; else rotate += sign; }
  return { push: Math.max(-1, Math.min(1, push)), rotate: Math.max(-1, Math.min(1, rotate)) };
}

function sendJog(newPress) {
  const a = axes();
  if (newPress) { press += 1; pressTimes.set(press, performance.now()); }
  if (a.push || a.rotate || lastAxes.push || lastAxes.rotate) {
    send({ type: "jog", push: a.push, rotate: a.rotate, speed: speed(), press });
  }
  lastAxes = a;
}

function typing(ev) { return ["INPUT", "SELECT", "TEXTAREA"].includes(ev.target.tagName); }

document.addEventListener("keydown", (ev) => {
  if (ev.code === "Escape") { ev.preventDefault(); stopNow(); return; }
  if (typing(ev) && ev.target.type !== "range" && ev.target.type !== "checkbox") return;
  if (ev.code === "BracketRight" || ev.code === "BracketLeft") {
    const s = $("speed");
    s.value = Number(s.value) + (ev.code === "BracketRight" ? 5 : -5);
    updateIncrement();
    return;
  }
  if (!(ev.code in KEYS)) return;
  ev.preventDefault();
  if (ev.repeat || held.has(ev.code)) return;
  held.add(ev.code);
  sendJog(true);
});
document.addEventListener("keyup", (ev) => {
  if (held.delete(ev.code)) sendJog(false);
});
window.addEventListener("blur", () => { if (held.size) { held.clear(); sendJog(false); } });

function pollGamepad() {
  const pads = navigator.getGamepads ? [...navigator.getGamepads()].filter(Boolean) : [];
  const gp = pads[0];
  if (gp) {
    const dz = (v) => (Math.abs(v) < DEADZONE ? 0 : v);
    const was = pad.push || pad.rotate;
    pad = { push: -dz(gp.axes[1] || 0), rotate: -dz(gp.axes[2] || 0) };
    $("gamepad").textContent = `gamepad: ${gp.id.slice(0, 40)}`;
    if (gp.buttons[1] && gp.buttons[1].pressed) stopNow();
    const now = pad.push || pad.rotate;
    if (now && !was) sendJog(true);
    else if (!now && was) sendJog(false);
  }
  requestAnimationFrame(pollGamepad);
}

setInterval(() => {
  send({ type: "heartbeat" });
}, HEARTBEAT_MS);
setInterval(() => {
  const a = axes();
  if (a.push || a.rotate) sendJog(false);  // held: keep the server's hold alive
}, JOG_REPEAT_MS);

// ------------------------------------------------------------------ buttons
$("stop").addEventListener("pointerdown", (ev) => { ev.preventDefault(); stopNow(); });
$("stop").addEventListener("click", (ev) => ev.preventDefault());
$("start").addEventListener("click", () => {
  const mode = $("mode").value;
  command({ type: "start", mode, target: $("target").value,
    policy: mode === "autonomous" ? $("policy").value : null });
});
$("takeover").addEventListener("click", () => command({ type: "takeover" }));
$("retract").addEventListener("click", () => command({ type: "retract" }));
$("take-control").addEventListener("click", () => { if (!controlSocket) connectControl(); });
$("mode").addEventListener("change", () => { $("policy-row").hidden = $("mode").value !== "autonomous"; });
$("target").addEventListener("change", () => {
  $("target").dataset.touched = "1";
  send({ type: "select_target", target: $("target").value });
});
$("speed").addEventListener("input", updateIncrement);
for (const box of document.querySelectorAll("[data-overlay]")) box.addEventListener("change", sendOverlays);
// Keys go to the page, not to the last button clicked.
for (const b of document.querySelectorAll("button")) b.addEventListener("keydown", (ev) => {
  if (ev.code === "Space" || ev.code === "Enter") return;
  b.blur();
});

connectView();
connectControl();
requestAnimationFrame(pollGamepad);
