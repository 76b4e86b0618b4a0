// picar-slam dashboard: polls the REST API twice a second, sends actions with the bearer token.
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
if (params.get("token")) {
  localStorage.setItem("picar-token", params.get("token"));
  history.replaceState(null, "", location.pathname);
}
$("token").value = localStorage.getItem("picar-token") || "";
$("token").addEventListener("change", () => localStorage.setItem("picar-token", $("token").value.trim()));

let config = null;
let route = [];
const history_ = [];

function authHeaders() {
  const t = $("token").value.trim();
  return t ? { Authorization: "Bearer " + t } : {};
}

function notice(text, bad = false) {
  const n = $("notice");
  n.textContent = text;
  n.style.background = bad ? "#fde7e7" : "#e8f0fe";
  n.hidden = false;
  clearTimeout(notice.timer);
  notice.timer = setTimeout(() => { n.hidden = true; }, 6000);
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
    const msg = data && data.detail ? data.detail : res.status + " " + res.statusText;
    throw new Error(msg);
  }
  return data;
}

async function act(method, path, body, ok) {
  try {
    const data = await api(method, path, body);
    notice(ok ? ok(data) : (data && data.message) || "done");
    return data;
  } catch (e) {
    notice(e.message, true);
    return null;
  }
}

const fmt = (v, d = 2) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));

function goalFromForm() {
  const x = parseFloat($("goal-x").value), y = parseFloat($("goal-y").value);
  const h = $("goal-h").value === "" ? null : (parseFloat($("goal-h").value) * Math.PI) / 180;
  return { x, y, heading: h };
}

$("stop").onclick = () => act("POST", "/api/stop");
$("clear-fault").onclick = () => act("POST", "/api/fault/clear");
$("start-circle").onclick = () => act("POST", "/api/start", { mode: "circle" });
$("cancel-route").onclick = () => act("DELETE", "/api/route");
$("map-reset").onclick = () => { if (confirm("Forget all landmarks?")) act("POST", "/api/map/reset"); };
$("goal-form").onsubmit = (ev) => {
  ev.preventDefault();
  act("POST", "/api/goal", { ...goalFromForm(), planner: $("planner").value },
      (d) => `planned ${fmt(d.length_m)} m with ${d.legs[0].planner}; driving`);
};
$("add-waypoint").onclick = () => {
  const g = goalFromForm();
  if (Number.isNaN(g.x) || Number.isNaN(g.y)) { notice("give x and y first", true); return; }
  route.push(g);
  $("route-n").textContent = route.length;
  $("go-route").hidden = false;
};
$("go-route").onclick = async () => {
  const r = await act("POST", "/api/route", { goals: route, planner: $("planner").value },
                      (d) => `route of ${d.legs.length} legs, ${fmt(d.length_m)} m`);
  if (r) { route = []; $("go-route").hidden = true; }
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
  const url = URL.createObjectURL(await res.blob());
  const a = document.createElement("a");
  a.href = url; a.download = "picar-map.json"; a.click();
};

function renderStatus(s) {
  $("mode").textContent = s.fault ? "fault" : s.mode;
  $("mode").className = "badge" + (s.fault ? " fault" : "");
  $("sim").hidden = !s.simulated;
  $("fault").hidden = !s.fault;
  $("fault-text").textContent = s.fault || "";
  const h = s.health;
  history_.push({ late: h.jitter_p50_ms, step: h.step_ms_mean });
  $("health").textContent =
    `period ${fmt(h.period_s)} s · steps ${h.steps} · jitter p50/p99 ${fmt(h.jitter_p50_ms, 1)}/${fmt(h.jitter_p99_ms, 1)} ms\n` +
    `step ${fmt(h.step_ms_mean, 1)} ms (max ${fmt(h.step_ms_max, 1)}) · overruns ${h.overruns}\n` +
    `frames ${h.frames_used} · obs ok ${h.observations_accepted} / gated ${h.observations_gated} / new ${h.observations_new}\n` +
    `camera stale ${h.camera_staleness_s === null ? "–" : fmt(h.camera_staleness_s, 2) + " s"} · drive faults ${h.drive_faults}`;
  $("health").style.whiteSpace = "pre-line";
  drawChart(h.chart || []);
}

function drawChart(points) {
  const c = $("chart"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  if (!points.length) return;
  const period = (config ? config.period_s : 0.5) * 1000;
  const max = Math.max(period * 0.25, ...points.map((p) => p.step_ms + p.late_ms));
  const bw = c.width / 60;
  points.forEach((p, i) => {
    const hs = (p.step_ms / max) * (c.height - 10), hl = (p.late_ms / max) * (c.height - 10);
    g.fillStyle = "#1e64e6"; g.fillRect(i * bw, c.height - hs, bw - 1, hs);
    g.fillStyle = "#f08c1e"; g.fillRect(i * bw, c.height - hs - hl, bw - 1, hl);
  });
  g.fillStyle = "#667"; g.font = "10px sans-serif";
  g.fillText(`step ms (blue), start lateness (orange); top = ${max.toFixed(0)} ms`, 4, 10);
}

function renderState(s) {
  const p = s.pose;
  const sx = Math.sqrt(p.cov[0][0]), sy = Math.sqrt(p.cov[1][1]), st = Math.sqrt(p.cov[2][2]);
  $("pose").textContent =
    `x ${fmt(p.x)} ± ${fmt(sx, 3)} m   y ${fmt(p.y)} ± ${fmt(sy, 3)} m\n` +
    `θ ${fmt((p.theta * 180) / Math.PI, 1)} ± ${fmt((st * 180) / Math.PI, 1)}°   cmd v ${fmt(s.command[0])} m/s, γ ${fmt((s.command[1] * 180) / Math.PI, 1)}°`;
  $("pose").style.whiteSpace = "pre-line";
  const body = $("landmarks").querySelector("tbody");
  body.innerHTML = "";
  for (const lm of s.landmarks) {
    const tr = document.createElement("tr");
    for (const v of [lm.id, fmt(lm.x), fmt(lm.y), fmt(lm.ellipse.semi_major, 3), lm.error_m === null ? "–" : fmt(lm.error_m, 3)]) {
      const td = document.createElement("td"); td.textContent = v; tr.appendChild(td);
    }
    body.appendChild(tr);
  }
  $("lm-count").textContent = `(${s.landmarks.length})`;
  const r = s.route;
  $("route").textContent = r
    ? `route: goal ${r.leg + 1} of ${r.goals.length} · ${r.state}` +
      (r.distance_remaining_m !== null ? ` · ${fmt(r.distance_remaining_m)} m to go` : "") +
      (r.reason ? ` · ${r.reason}` : "")
    : "no route";
}

async function poll() {
  try {
    const [status, state] = await Promise.all([
      fetch("/api/status", { headers: authHeaders() }).then((r) => r.json()),
      fetch("/api/state", { headers: authHeaders() }).then((r) => r.json()),
    ]);
    $("conn").hidden = true;
    if (status.mode !== undefined) renderStatus(status);
    if (state.pose !== undefined) renderState(state);
  } catch (e) {
    $("conn").hidden = false;
  }
}

async function init() {
  try {
    config = await fetch("/api/config", { headers: authHeaders() }).then((r) => r.json());
  } catch (e) {
    $("conn").hidden = false;
    setTimeout(init, 2000);
    return;
  }
  const host = location.hostname || "127.0.0.1";
  $("viser").src = `${location.protocol}//${host}:${config.viser_port}/`;
  $("planner").value = config.default_planner;
  if (config.camera) {
    const t = $("token").value.trim();
    $("camera").src = "/api/camera.mjpeg" + (config.auth_read && t ? "?token=" + encodeURIComponent(t) : "");
  } else {
    $("camera-card").hidden = true;
  }
  poll();
  setInterval(poll, 500);
}
init();
