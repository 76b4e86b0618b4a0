// picar-slam dashboard: polls the REST API twice a second, sends actions with the bearer token.
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
if (params.get("token")) {
  localStorage.setItem("picar-token", params.get("token"));
  history.replaceState(null, "", location.pathname);  // keep the token out of the address bar
}
$("token").value = localStorage.getItem("picar-token") || "";

let config = null;
let route = [];

function token() { return $("token").value.trim(); }

function authHeaders() {
  const t = token();
  return t ? { Authorization: "Bearer " + t } : {};
}

function withToken(path) {
  const t = token();
  return config && config.auth_read && t ? path + "?token=" + encodeURIComponent(t) : path;
}

function notice(text, bad = false) {
  const n = $("notice");
  n.textContent = text;
  n.className = "notice" + (bad ? " bad" : "");
  n.hidden = false;
  clearTimeout(notice.timer);
  notice.timer = setTimeout(() => { n.hidden = true; }, bad ? 10000 : 5000);
}

async function api(method, path, body) {
  const opts = { method, headers: { ...authHeaders() } };
  if (body !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = typeof body === "string" ? body : JSON.stringify(body);
  }
  const res = await fetch(path, opts);
  let data = null;
  try { data = await res.json(); } catch (e) { data = null; }
  if (!res.ok) {
    let msg = data && data.detail ? data.detail : res.status + " " + res.statusText;
    if (res.status === 401) msg = "Needs the API token: type it in the Access box (it is printed at start-up).";
    throw new Error(msg);
  }
  return data;
}

async function act(method, path, body, ok, refused = null) {
  try {
    const data = await api(method, path, body);
    notice(ok ? ok(data) : (data && data.message) || "done");
    poll();
    return data;
  } catch (e) {
    notice(e.message, true);
    if (refused) refused(e.message);
    return null;
  }
}

const fmt = (v, d = 2) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));
const deg = (r) => (r * 180) / Math.PI;

function goalFromForm() {
  const x = $("goal-x").valueAsNumber, y = $("goal-y").valueAsNumber;
  const h = $("goal-h").value === "" ? null : ($("goal-h").valueAsNumber * Math.PI) / 180;
  return { x, y, heading: h };
}

function formGoalOrComplain() {
  const g = goalFromForm();
  if (!Number.isFinite(g.x) || !Number.isFinite(g.y)) { notice("Give the goal's x and y in metres.", true); return null; }
  if (g.heading !== null && !Number.isFinite(g.heading)) { notice("The heading is in degrees (or leave it empty).", true); return null; }
  return g;
}

$("token").addEventListener("change", () => {
  localStorage.setItem("picar-token", token());
  renderTokenState();
});
$("token-form").onsubmit = (ev) => { ev.preventDefault(); $("token").blur(); };
$("stop").onclick = () => act("POST", "/api/stop");
$("clear-fault").onclick = () => act("POST", "/api/fault/clear");
$("start-circle").onclick = () => act("POST", "/api/start", { mode: "circle" });
$("cancel-route").onclick = () => act("DELETE", "/api/route");
$("map-reset").onclick = () => { if (confirm("Forget all landmarks?")) act("POST", "/api/map/reset"); };
// A goal or route the API refuses: its reason stays under the form (the notice goes after 10 s)
// until the next goal is accepted.
async function goalAct(path, body, ok) {
  const el = $("goal-refusal");
  el.hidden = true;
  return act("POST", path, body, ok, (why) => { el.textContent = "Refused: " + why; el.hidden = false; });
}
$("goal-form").onsubmit = (ev) => {
  ev.preventDefault();
  const g = formGoalOrComplain();
  if (!g) return;
  goalAct("/api/goal", { ...g, planner: $("planner").value },
          (d) => `Planned ${fmt(d.length_m)} m (${d.legs[0].planner}); driving to (${fmt(g.x)}, ${fmt(g.y)}) m.`);
};
function renderRouteDraft() {
  $("route-n").textContent = route.length;
  $("go-route").hidden = route.length === 0;
  $("clear-route").hidden = route.length === 0;
}
$("add-waypoint").onclick = () => {
  const g = formGoalOrComplain();
  if (!g) return;
  route.push(g);
  renderRouteDraft();
  notice(`Waypoint ${route.length} at (${fmt(g.x)}, ${fmt(g.y)}) m added.`);
};
$("clear-route").onclick = () => { route = []; renderRouteDraft(); };
$("go-route").onclick = async () => {
  const r = await goalAct("/api/route", { goals: route, planner: $("planner").value },
                          (d) => `Route of ${d.legs.length} legs, ${fmt(d.length_m)} m; driving.`);
  if (r) { route = []; renderRouteDraft(); }
};
$("map-load").onchange = async (ev) => {
  const f = ev.target.files[0];
  if (!f) return;
  await act("POST", "/api/map/load", await f.text());
  ev.target.value = "";
};
$("map-save").onclick = async (ev) => {
  if (!config || !config.auth_read) return;  // open reading: the plain link works
  ev.preventDefault();
  const res = await fetch("/api/map", { headers: authHeaders() });
  if (!res.ok) { notice("Saving the map needs the API token.", true); return; }
  const url = URL.createObjectURL(await res.blob());
  const a = document.createElement("a");
  a.href = url; a.download = "picar-map.json"; a.click();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
};

function renderTokenState() {
  $("token-state").textContent = token()
    ? "Token set: acting is allowed from this browser. STOP never needs it."
    : "No token: you can watch and STOP; starting, goals and the map need the token.";
  $("map-figure").href = withToken("/api/map/figure.svg");
  $("map-png").href = withToken("/api/map/figure.png");
}

// the "degraded" badge: the loop runs below its configured work (perception sheds frames, or
// steps run long); made here beside the simulated-car badge, hidden until the health says so
const degradedBadge = document.createElement("span");
degradedBadge.id = "degraded";
degradedBadge.className = "badge degraded";
degradedBadge.hidden = true;
$("sim").after(degradedBadge);

function renderDegraded(reason, fault) {
  degradedBadge.hidden = !reason || Boolean(fault);  // a fault says more; its banner shows
  degradedBadge.textContent = reason ? "degraded: " + reason : "";
  degradedBadge.title = reason ? "degraded: " + reason : "";
}

function renderStatus(s) {
  const mode = s.fault ? "fault" : s.mode;
  $("mode").textContent = { idle: "idle", circle: "driving circle", goal: "driving to goal", manual: "manual drive", fault: "FAULT" }[mode] || mode;
  $("mode").className = "badge mode-" + mode;
  $("sim").hidden = !s.simulated;
  $("fault").hidden = !s.fault;
  $("fault-text").textContent = s.fault || "";
  $("message").textContent = s.message || "";
  for (const b of document.querySelectorAll("button.act")) b.disabled = Boolean(s.fault);
  const h = s.health;
  renderDegraded(h.degraded, s.fault);
  const p = h.perception || {};
  const stale = h.camera_staleness_s === null ? "–" : fmt(h.camera_staleness_s, 2) + " s";
  $("health").textContent =
    `period ${fmt(h.period_s)} s · steps ${h.steps} · overruns ${h.overruns}\n` +
    `start lateness p50 ${fmt(h.jitter_p50_ms, 1)} ms · p99 ${fmt(h.jitter_p99_ms, 1)} ms\n` +
    `step ${fmt(h.step_ms_mean, 0)} ms mean · ${fmt(h.step_ms_max, 0)} ms max\n` +
    `frames ${h.frames_used} · observations ${h.observations_accepted} ok, ${h.observations_gated} gated, ${h.observations_new} new\n` +
    `perception ${fmt(p.cpu_ms, 0)} ms of ${p.budget_ms == null ? "no" : fmt(p.budget_ms, 0) + " ms"} budget · frames ${p.frames_decoded ?? 0} decoded, ${p.frames_tracked ?? 0} tracked\n` +
    `camera staleness ${stale} · drive faults ${h.drive_faults} · CPU holds ${h.cpu_holds ?? 0}` +
    (h.degraded ? `\ndegraded: ${h.degraded}` : "");
  drawChart(h.chart || []);
}

function drawChart(points) {
  const c = $("chart"), g = c.getContext("2d");
  const W = c.width, H = c.height, top = 22;
  g.clearRect(0, 0, W, H);
  const period = (config ? config.period_s : 0.5) * 1000;
  const max = Math.max(period, ...points.map((p) => p.step_ms + p.late_ms));
  const y = (ms) => H - (ms / max) * (H - top);
  g.strokeStyle = "#c62828"; g.setLineDash([6, 4]); g.lineWidth = 2;
  g.beginPath(); g.moveTo(0, y(period)); g.lineTo(W, y(period)); g.stroke(); g.setLineDash([]);
  const bw = W / 60;
  points.forEach((p, i) => {
    const hs = H - y(p.step_ms), hl = H - y(p.late_ms);
    g.fillStyle = "#1e64e6"; g.fillRect(i * bw, H - hs, bw - 2, hs);
    g.fillStyle = "#f08c1e"; g.fillRect(i * bw, H - hs - hl, bw - 2, hl);
  });
  g.fillStyle = "#445"; g.font = "20px system-ui, sans-serif";
  g.fillText(`top ${max.toFixed(0)} ms · red: the ${period.toFixed(0)} ms period`, 4, 18);
}

// the odometry calibration the filter estimates (speed and yaw-rate scale, steering offset)
function odometryLine(o) {
  if (!o) return "";
  const part = (key, label) => o[key] ? `${label} ×${fmt(o[key].value, 3)} ± ${fmt(o[key].sigma, 3)}` : null;
  const off = o.steering_offset ? `steering ${fmt(deg(o.steering_offset.value), 2)}° ± ${fmt(deg(o.steering_offset.sigma), 2)}°` : null;
  return "\nodometry: " + [part("speed_scale", "speed"), part("yaw_rate_scale", "yaw rate"), off].filter(Boolean).join(" · ");
}

// The map's convergence: the mean 95 % semi-major axis of the landmark ellipses at the end of
// each lap (server/laps.py: a lap is a full turn of the car's heading), one bar per lap.
function drawLapChart(laps) {
  const c = $("lap-chart"), g = c.getContext("2d");
  const W = c.width, H = c.height, top = 22, bottom = 18;
  g.clearRect(0, 0, W, H);
  const marks = (laps && laps.marks || []).filter((m) => m.semi_major_mean_m !== null);
  const driven = laps ? laps.laps : 0;
  if (!marks.length) {
    $("lap-text").textContent = `Mean 95 % semi-major axis at the end of each lap: no lap ended yet (${fmt(driven, 2)} laps).`;
    return;
  }
  const shown = marks.slice(-30);
  const max = Math.max(...shown.map((m) => m.semi_major_mean_m));
  const y = (v) => H - bottom - (v / max) * (H - top - bottom);
  const bw = W / Math.max(shown.length, 10);
  g.font = "16px system-ui, sans-serif";
  shown.forEach((m, i) => {
    g.fillStyle = "#2e7d32"; g.fillRect(i * bw + 2, y(m.semi_major_mean_m), bw - 4, H - bottom - y(m.semi_major_mean_m));
    g.fillStyle = "#445"; g.fillText(String(m.lap), i * bw + 4, H - 2);
  });
  g.font = "20px system-ui, sans-serif";
  g.fillText(`top ${(max * 100).toFixed(1)} cm · laps along the bottom`, 4, 18);
  const first = marks[0], last = marks[marks.length - 1];
  $("lap-text").textContent =
    `Mean 95 % semi-major axis: lap ${first.lap} ${fmt(first.semi_major_mean_m * 100, 1)} cm → ` +
    `lap ${last.lap} ${fmt(last.semi_major_mean_m * 100, 1)} cm (${fmt(driven, 2)} laps driven).`;
}

function renderState(s) {
  const p = s.pose;
  const sx = Math.sqrt(p.cov[0][0]), sy = Math.sqrt(p.cov[1][1]), st = Math.sqrt(p.cov[2][2]);
  $("pose").textContent =
    `x ${fmt(p.x)} ± ${fmt(sx, 3)} m    y ${fmt(p.y)} ± ${fmt(sy, 3)} m\n` +
    `θ ${fmt(deg(p.theta), 1)}° ± ${fmt(deg(st), 1)}°\n` +
    `command: speed ${fmt(s.command[0])} m/s, steering ${fmt(deg(s.command[1]), 1)}°` +
    odometryLine(s.odometry);
  const body = $("landmarks").querySelector("tbody");
  body.replaceChildren();
  for (const lm of s.landmarks) {
    const tr = document.createElement("tr");
    for (const v of [lm.tag_id ?? lm.id, lm.family ?? "–", fmt(lm.x), fmt(lm.y), fmt(lm.ellipse.semi_major, 3), lm.error_m === null ? "–" : fmt(lm.error_m, 3)]) {
      const td = document.createElement("td"); td.textContent = v; tr.appendChild(td);
    }
    body.appendChild(tr);
  }
  $("lm-count").textContent = `(${s.landmarks.length})`;
  $("lm-empty").hidden = s.landmarks.length > 0;
  $("landmarks").hidden = s.landmarks.length === 0;
  drawLapChart(s.laps);
  const r = s.route;
  $("route").textContent = r
    ? `Route: goal ${r.leg + 1} of ${r.goals.length} · ${r.state}` +
      (r.distance_remaining_m !== null ? ` · ${fmt(r.distance_remaining_m)} m to go` : "") +
      (r.reason ? ` · ${r.reason}` : "")
    : "No route.";
}

async function getJson(path) {
  const res = await fetch(path, { headers: authHeaders() });
  if (res.status === 401) throw Object.assign(new Error("token"), { auth: true });
  return res.json();
}

// One poll at a time (on a slow link they would pile up and land out of order); a poll asked for
// meanwhile (after an action) runs as soon as the current one is done.
let polling = false, pollAgain = false;

async function poll() {
  if (polling) { pollAgain = true; return; }
  polling = true;
  try {
    const [status, state] = await Promise.all([getJson("/api/status"), getJson("/api/state")]);
    $("conn").hidden = true;
    renderStatus(status);
    renderState(state);
  } catch (e) {
    if (e.auth) {
      $("conn").hidden = true;
      notice("Reading this car needs the API token: type it in the Access box.", true);
    } else {
      $("conn").hidden = false;
    }
  } finally {
    polling = false;
    if (pollAgain) { pollAgain = false; poll(); }
  }
}

// The goal form's limits and hint: where the API takes a goal (the arena less the car's body
// at each wall), the numbers it enforces; a goal outside is sent all the same and the API's
// refusal shown (the form does not block it with the browser's tooltip: novalidate).
function setupArena() {
  const [xmin, ymin, xmax, ymax] = config.goal_area;
  for (const [id, lo, hi] of [["goal-x", xmin, xmax], ["goal-y", ymin, ymax]]) {
    $(id).min = lo; $(id).max = hi;
  }
  $("arena").textContent = `A goal lies within x ${fmt(xmin)} … ${fmt(xmax)} m, y ${fmt(ymin)} … ${fmt(ymax)} m. ` +
    "Or click the ground in the 3D view (with the token in its box).";
  $("lifetime").textContent = `${fmt(config.manual.lifetime_s, 1)} s`;
}

async function init() {
  try {
    const res = await fetch("/api/config", { headers: authHeaders() });
    if (res.status === 401) {
      notice("Reading this car needs the API token: type it in the Access box, then reload.", true);
      $("token").addEventListener("change", () => location.reload(), { once: true });
      return;
    }
    config = await res.json();
  } catch (e) {
    $("conn").hidden = false;
    setTimeout(init, 2000);
    return;
  }
  const host = location.hostname || "127.0.0.1";
  $("viser").src = `${location.protocol}//${host}:${config.viser_port}/`;
  $("planner").value = config.default_planner;
  setupArena();
  renderTokenState();
  if (config.camera) {
    $("camera").src = withToken("/api/camera.mjpeg");
  } else {
    $("camera-card").hidden = true;
  }
  poll();
  setInterval(poll, 500);
}
init();
