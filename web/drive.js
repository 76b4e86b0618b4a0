// picar-slam dashboard: manual drive. An on-screen joystick (pointer events: touch, mouse, pen)
// and the keyboard (arrows and WASD) send POST /api/drive every config.manual.send_period_s while
// held. Letting go, hiding the tab, leaving the window or losing the connection stops the car (a
// zero command); the server stops it anyway when no command came for its lifetime (the dead-man
// rule, config.manual.lifetime_s). Uses app.js's api(), notice() and config.
"use strict";

const DRIVE_KEYS = {
  ArrowUp: "up", KeyW: "up", ArrowDown: "down", KeyS: "down",
  ArrowLeft: "left", KeyA: "left", ArrowRight: "right", KeyD: "right",
};

const drive = {
  stick: null,        // {throttle, steering} from the joystick while it is held, else null
  keys: new Set(),    // the drive directions held on the keyboard
  timer: null,        // the resend interval while driving
  inflight: false,    // one request at a time: on a slow link they would pile up
  sent: false,        // a command was sent since the last stop (so a release sends the stop)
  stopAfter: false,   // a release came while a request was in flight: stop after it
};

function driveInput() {
  if (drive.stick) return drive.stick;
  if (drive.keys.size === 0) return null;
  const k = (d) => (drive.keys.has(d) ? 1 : 0);
  return { throttle: k("up") - k("down"), steering: k("left") - k("right") };
}

function driveShow(text, bad = false) {
  const el = $("drive-state");
  el.textContent = text;
  el.classList.toggle("bad", bad);
}

async function driveSend(cmd) {
  if (drive.inflight) return;
  drive.inflight = true;
  drive.sent = true;
  try {
    const d = await api("POST", "/api/drive", cmd);
    const what = `speed ${fmt(d.speed)} m/s, steering ${fmt(deg(d.steering), 0)}°`;
    driveShow(d.guard === "clear" ? what : `${what} · ${d.guard}: ${d.reason}`, d.guard !== "clear");
  } catch (e) {
    // refused (no token, in fault) or the connection is gone: stop sending; the server's
    // dead-man stops the car within its lifetime if it was driving
    driveHalt(false);
    const lost = e instanceof TypeError;
    driveShow(lost ? "No connection: the car stops by itself (dead-man rule)." : e.message, true);
    notice(lost ? "Manual drive: the connection is lost; the car stops by itself." : e.message, true);
  } finally {
    drive.inflight = false;
    if (drive.stopAfter) { drive.stopAfter = false; sendStop(); }
  }
}

function driveTick() {
  const cmd = driveInput();
  if (!cmd) { driveHalt(true); return; }
  if (!drive.stick) {  // the keys, shown on the stick
    const n = Math.max(1, Math.hypot(cmd.steering, cmd.throttle));
    knobAt(-cmd.steering / n, -cmd.throttle / n);
  }
  driveSend(cmd);
}

function driveStart() {
  if (!config) { notice("Manual drive: not connected to the car yet.", true); return; }
  if (drive.timer === null) drive.timer = setInterval(driveTick, config.manual.send_period_s * 1000);
  driveTick();
}

// A zero command: the car stops at once rather than at the dead-man's expiry. keepalive, so
// that it leaves even as the tab is hidden or closed.
function sendStop() {
  fetch("/api/drive", {
    method: "POST", keepalive: true,
    headers: { ...authHeaders(), "Content-Type": "application/json" },
    body: JSON.stringify({ throttle: 0, steering: 0 }),
  }).catch(() => {});
  driveShow("Stopped.");
}

// Stop sending; with ``send`` (and a command sent since the last stop) stop the car, after the
// request in flight if there is one (so that it cannot overtake the stop).
function driveHalt(send) {
  if (drive.timer !== null) { clearInterval(drive.timer); drive.timer = null; }
  drive.stick = null;
  drive.keys.clear();
  knobAt(0, 0);
  if (!send || !drive.sent) return;
  drive.sent = false;
  if (drive.inflight) drive.stopAfter = true;
  else sendStop();
}

// -- the joystick -----------------------------------------------------------------------------
const pad = $("joystick");

function knobAt(x, y) {  // x, y in [-1, 1]: right and down positive (screen)
  const r = pad.clientWidth / 2 - $("joystick-knob").offsetWidth / 2;
  $("joystick-knob").style.transform = `translate(${x * r}px, ${y * r}px)`;
}

function stickFrom(ev) {
  const box = pad.getBoundingClientRect();
  const r = box.width / 2;
  let x = (ev.clientX - box.left - r) / r, y = (ev.clientY - box.top - r) / r;
  const n = Math.hypot(x, y);
  if (n > 1) { x /= n; y /= n; }
  knobAt(x, y);
  const round = (v) => Math.round(v * 100) / 100;
  return { throttle: round(-y), steering: round(-x) };  // up: forward; left: steering left (+)
}

pad.addEventListener("pointerdown", (ev) => {
  ev.preventDefault();
  pad.setPointerCapture(ev.pointerId);
  drive.keys.clear();
  drive.stick = stickFrom(ev);
  driveStart();
});
pad.addEventListener("pointermove", (ev) => {
  if (drive.stick && pad.hasPointerCapture(ev.pointerId)) drive.stick = stickFrom(ev);
});
for (const type of ["pointerup", "pointercancel", "lostpointercapture"]) {
  pad.addEventListener(type, () => { if (drive.stick) driveHalt(true); });
}

// -- the keyboard -----------------------------------------------------------------------------
function typing(ev) {
  const t = ev.target;
  return t instanceof HTMLElement && (t.isContentEditable || ["INPUT", "SELECT", "TEXTAREA"].includes(t.tagName));
}

window.addEventListener("keydown", (ev) => {
  const dir = DRIVE_KEYS[ev.code];
  if (!dir || typing(ev) || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  ev.preventDefault();  // the arrows would scroll the page
  if (drive.keys.has(dir)) return;  // the key's auto-repeat: the interval resends already
  drive.stick = null;
  drive.keys.add(dir);
  driveStart();
});
window.addEventListener("keyup", (ev) => {
  const dir = DRIVE_KEYS[ev.code];
  if (!dir || !drive.keys.has(dir)) return;
  drive.keys.delete(dir);
  if (drive.keys.size === 0) driveHalt(true);
  else driveTick();
});

// -- whatever takes the driver away stops the car ---------------------------------------------
document.addEventListener("visibilitychange", () => { if (document.hidden) driveHalt(true); });
window.addEventListener("blur", () => driveHalt(true));
window.addEventListener("pagehide", () => driveHalt(true));
