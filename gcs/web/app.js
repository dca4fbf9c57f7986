// The operator dashboard: video, telemetry, plots, commands, the 3D view. Plain ES modules, no
// build step, nothing from the network but the station itself.

import { Keyboard } from "./keys.js";
import { api, CommandLine, ReconnectingSocket } from "./net.js";
import { LinePlot } from "./plot.js";

const TELEMETRY_STALE_MS = 1000;  // no telemetry for this long: the link is lost
const VIDEO_STALE_MS = 1000;
const STATUS_POLL_MS = 1000;
const TOAST_MS = 4000;
const DEG_PER_RAD = 180 / Math.PI;

const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------------------------------------
// Messages for the operator

let toastTimer = null;
function toast(text) {
  const el = $("toast");
  el.textContent = text;
  el.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { el.hidden = true; }, TOAST_MS);
}

function report(result, what) {
  if (!result.ok) toast(`${what}: ${result.error}`);
  return result;
}

// ---------------------------------------------------------------------------------------------
// Video: JPEG blobs drawn on a canvas, latest wins (a frame that arrives while one is being
// decoded replaces the waiting one, so a slow page shows the newest frame, not a backlog).

const video = {
  canvas: $("video"),
  ctx: $("video").getContext("2d"),
  pending: null,
  decoding: false,
  frames: 0,
  lastFrameMs: 0,
  socket: null,
  frameTimes: [],
};

async function drawFrames() {
  if (video.decoding) return;
  video.decoding = true;
  while (video.pending !== null) {
    const blob = video.pending;
    video.pending = null;
    let bitmap;
    try {
      bitmap = await createImageBitmap(blob);
    } catch {
      continue;  // a corrupt JPEG: skip it, the next one will come
    }
    const { canvas, ctx } = video;
    if (canvas.width !== bitmap.width || canvas.height !== bitmap.height) {
      canvas.width = bitmap.width;
      canvas.height = bitmap.height;
    }
    ctx.drawImage(bitmap, 0, 0);
    bitmap.close();
    video.frames += 1;
    video.lastFrameMs = performance.now();
    video.frameTimes.push(video.lastFrameMs);
    canvas.dataset.frames = String(video.frames);
  }
  video.decoding = false;
}

function selectedLayers() {
  return [...document.querySelectorAll('input[name="layer"]:checked')].map((el) => el.value);
}

function sendLayers() {
  video.socket.send(JSON.stringify({ layers: selectedLayers() }));
}

function onVideoMessage(event) {
  if (event.data instanceof Blob) {
    video.pending = event.data;
    drawFrames();
    return;
  }
  const message = JSON.parse(event.data);
  if (message.error) toast(`overlay: ${message.error}`);
  // the layers the station now draws for this page (the tests wait for it)
  else if (message.layers) video.canvas.dataset.layers = message.layers.join(",");
}

// ---------------------------------------------------------------------------------------------
// Telemetry: status bar, readouts, plots

const plots = {
  flow: new LinePlot($("plot-flow"), {
    series: [
      { name: "ΣL", colour: "#ff9a2e" },
      { name: "ΣR", colour: "#2ed8ff" },
      { name: "Ω", colour: "#e8e8e8", axis: "right" },
    ],
    rightRange: [-1, 1],
    minTop: 10,
  }),
  range: new LinePlot($("plot-range"), { series: [{ name: "range", colour: "#4be37a" }], minTop: 1 }),
  alt: new LinePlot($("plot-alt"), { series: [{ name: "altitude", colour: "#b48cff" }], minTop: 1 }),
};

// refused: why the station turned the page away (a missing or wrong token), from /api/status
const link = { telemetry: null, lastMs: 0, last: null, refused: null };

function fixed(v, digits, unit = "") {
  return Number.isFinite(v) ? `${v.toFixed(digits)}${unit}` : "—";
}

function setPill(el, text, level) {
  el.textContent = text;
  el.className = `pill ${level}`;
}

const FLIGHT_LEVEL = {
  hovering: "ok", flying: "ok", taking_off: "warn", landing: "warn", landed: "",
  emergency: "bad", unknown: "bad", init: "warn",
};

// Every telemetry field this page reads; checked against the station's schema of the message
// (GET /api/telemetry/schema) at start-up, so that a renamed field is an error, not a blank.
const TELEMETRY_FIELDS = [
  "flight_state", "mode", "nav.state", "nav.reason", "nav.state_s", "battery_percent", "fps", "latency_ms", "altitude_m",
  "attitude.roll_rad", "attitude.pitch_rad", "attitude.yaw_rad",
  "laser.valid", "laser.range_m", "laser.reason", "laser.ttc_s",
  "flow.ttc_s", "flow.omega", "flow.confidence", "flow.features", "flow.sum_left", "flow.sum_right",
  "ekf_phase.phase", "ekf_phase.reason",
  "pose.ekf.p_B_in_W_m", "pose.ekf.position_sigma_m", "pose.ekf.vision_ok", "pose.ekf.target_acquired",
  "pose.ekf.matched", "pose.ekf.in_view", "pose.ekf.features",
  "link.connected", "link.navdata_age_s", "link.video_age_s",
];

/** The fields of TELEMETRY_FIELDS that the schema does not have. */
function missingFields(schema) {
  const resolve = (node) => {
    if (node && node.$ref) return resolve(schema.$defs[node.$ref.split("/").pop()]);
    const object = node && node.anyOf ? node.anyOf.find((n) => n.$ref || n.properties) : node;
    return object && object.$ref ? resolve(object) : object;
  };
  return TELEMETRY_FIELDS.filter((path) => {
    let node = schema;
    for (const key of path.split(".")) {
      node = resolve(node);
      node = node && node.properties ? node.properties[key] : undefined;
      if (!node) return true;
    }
    return false;
  });
}

async function checkTelemetrySchema() {
  const result = await api("GET", "/api/telemetry/schema");
  if (!result.ok) return;  // the station is not there yet: the link banner says so
  const missing = missingFields(result.data);
  document.body.dataset.telemetrySchema = missing.length ? "missing" : "ok";
  if (missing.length) console.error(`telemetry fields this page reads are not in the station's schema: ${missing}`);
}

function onTelemetry(event) {
  const m = JSON.parse(event.data);
  link.last = m;
  link.lastMs = performance.now();
  const tS = link.lastMs / 1000;

  setPill($("st-flight"), m.flight_state, FLIGHT_LEVEL[m.flight_state] ?? "");
  document.body.dataset.flightState = m.flight_state;
  $("st-mode").textContent = m.mode;
  const nav = m.nav;
  $("st-nav").textContent = nav ? `${nav.state.replace("_", " ")} (${fixed(nav.state_s, 0, " s")})` : "—";
  $("st-nav").title = nav ? nav.reason : "";
  $("nav-reason").textContent = nav && m.mode === "autonomous" ? nav.reason : "";
  if (!modeRequest) $("autonomous").checked = m.mode === "autonomous";
  const battery = m.battery_percent;
  $("st-battery").textContent = fixed(battery, 0, " %");
  $("st-battery").className = battery < 15 ? "bad-text" : battery < 30 ? "warn-text" : "";
  const viewFps = video.frameTimes.length / 2;
  $("st-fps").textContent = `${fixed(m.fps, 1)} (view ${viewFps.toFixed(1)})`;
  $("st-latency").textContent = fixed(m.latency_ms, 1, " ms");

  const att = m.attitude || {};
  for (const axis of ["roll", "pitch", "yaw"]) {
    const rad = att[`${axis}_rad`];  // null when the source does not report it (a dataset)
    $(`ro-${axis}`).textContent = rad == null ? "—" : fixed(rad * DEG_PER_RAD, 1, "°");
  }
  $("ro-alt").textContent = fixed(m.altitude_m, 2, " m");
  const laser = m.laser, flow = m.flow;
  $("ro-range").textContent = laser ? (laser.valid ? fixed(laser.range_m, 2, " m") : laser.reason || "invalid") : "—";
  $("ro-ttc-laser").textContent = fixed(laser?.ttc_s, 1, " s");
  $("ro-ttc-flow").textContent = fixed(flow?.ttc_s, 1, " s");
  $("ro-omega").textContent = fixed(flow?.omega, 2);
  $("ro-conf").textContent = fixed(flow?.confidence, 2);
  $("ro-features").textContent = flow ? String(flow.features) : "—";
  showEkf(m.ekf_phase, m.pose?.ekf);

  plots.flow.push(tS, [flow?.sum_left, flow?.sum_right, flow?.omega]);
  plots.range.push(tS, [laser?.valid ? laser.range_m : null]);
  plots.alt.push(tS, [m.altitude_m]);
}

// The EKF's lifecycle, and why it is where it is: on the ground it does not run, "recovering"
// means it lost its way (or was reset) and restarted at its last estimate.
const EKF_PHASE_LEVEL = { on_ground: "", acquiring: "warn", tracking: "ok", recovering: "bad" };
const EKF_PHASE_TEXT = { on_ground: "on the ground", acquiring: "acquiring target", tracking: "tracking",
  recovering: "RECOVERING" };

function showEkf(phase, ekf) {
  document.body.dataset.ekf = phase ? phase.phase : "off";
  const pill = $("ro-ekf");
  if (!phase) {
    setPill(pill, "off", "");
    return;
  }
  let text = EKF_PHASE_TEXT[phase.phase] ?? phase.phase, level = EKF_PHASE_LEVEL[phase.phase] ?? "";
  if (phase.phase === "tracking" && ekf && !ekf.vision_ok) [text, level] = ["tracking, no match", "warn"];
  if (phase.phase === "tracking" && ekf && !ekf.target_acquired) text += " (no target scale)";
  setPill(pill, text, level);
  pill.title = phase.reason;
  $("ro-ekf-reason").textContent = phase.reason;
  if (!ekf) return;
  const p = ekf.p_B_in_W_m, sigma = ekf.position_sigma_m;
  $("ro-ekf-pos").textContent = p.map((v) => fixed(v, 2)).join(" ") + " m";
  $("ro-ekf-sigma").textContent = sigma.map((v) => fixed(v, 2)).join(" ") + " m";
  $("ro-ekf-map").textContent = `${ekf.matched}/${ekf.in_view} matched, ${ekf.features} mapped`;
}

/** Whether the operator has a live drone, and if not, why. Checked 4 times a second. */
function checkLink() {
  const now = performance.now();
  video.frameTimes = video.frameTimes.filter((t) => now - t < 2000);
  const m = link.last;
  let reason = null;
  if (!link.telemetry.open) {
    reason = link.refused ? `the station refused this page: ${link.refused}`
      : "station unreachable: telemetry WebSocket closed, reconnecting";
  }
  else if (m === null || now - link.lastMs > TELEMETRY_STALE_MS) {
    reason = `no telemetry for ${((now - link.lastMs) / 1000).toFixed(1)} s`;
  } else if (!m.link.connected) {
    reason = `no navdata from the drone for ${fixed(m.link.navdata_age_s, 1, " s")}`;
  }
  const lost = reason !== null;
  $("lost-link").hidden = !lost;
  $("lost-link-reason").textContent = reason ?? "";
  document.body.dataset.link = lost ? "lost" : "ok";
  document.body.classList.toggle("link-lost", lost);
  if (lost) setPill($("st-link"), "LOST", "bad");
  else {
    const ms = (s) => (s === null ? "—" : fixed(s * 1000, 0, " ms"));
    setPill($("st-link"), `connected · nav ${ms(m.link.navdata_age_s)} · video ${ms(m.link.video_age_s)}`, "ok");
  }
  const videoStale = lost || now - video.lastFrameMs > VIDEO_STALE_MS;
  $("video-box").classList.toggle("stale", videoStale);
  $("video-none").hidden = video.frames > 0;
}

async function pollStatus() {
  const result = await api("GET", "/api/status");
  link.refused = result.status === 401 || result.status === 403 ? result.error : null;
  if (!result.ok) return;
  const s = result.data;
  $("st-camera").textContent = s.camera;
  showLosses(s.link);
  // A seed's real-drone plant (gcs serve --plant SEED, or a replay of its recording) is said as such.
  const plant = s.world && s.world.world === "real" ? `, real-drone plant seed ${s.world.seed}` : "";
  $("st-source").textContent = (s.replay ? `replay of ${s.source.split("/").pop()}` : s.simulated ? "simulated drone" : s.source) + plant;
  showRecording(s);
  showReplay(s.replay);
  if (!cameraRequest) {
    const radio = document.querySelector(`input[name="camera"][value="${s.camera}"]`);
    if (radio) radio.checked = true;
  }
  const scene = $("scene");
  const sceneUrl = `http://${location.hostname}:${s.viser_port}/`;
  if (scene.dataset.src !== sceneUrl) {
    scene.dataset.src = sceneUrl;
    scene.src = sceneUrl;
    $("scene-link").href = sceneUrl;
  }
}

/** What the link lost, from the status's counters; a fault-injecting relay's doings in the tooltip. */
function showLosses(l) {
  const parts = [`nav ${l.navdata_lost}`];
  if (l.navdata_gaps > 0) parts.push(`${l.navdata_gaps} gaps ≤ ${(l.navdata_longest_gap_s * 1000).toFixed(0)} ms`);
  if (l.navdata_wakes > 0) parts.push(`${l.navdata_wakes} silent`);
  if (l.video_reconnects > 0) parts.push(`video ↻${l.video_reconnects}`);
  if (l.failsafe_hovers > 0) parts.push(`${l.failsafe_hovers} failsafe hover`);
  const lost = $("st-lost");
  lost.textContent = parts.join(" · ");
  lost.classList.toggle("warn-text", l.navdata_gaps > 0 || l.video_reconnects > 0 || l.failsafe_hovers > 0);
  const i = l.injected;
  lost.dataset.injected = i ? "yes" : "no";
  if (i) {
    lost.textContent += " · faults injected";
    lost.title = `a fault-injecting relay is in the link: navdata ${i.navdata_dropped} dropped, ${i.navdata_duplicated} `
      + `duplicated, ${i.navdata_reordered} reordered; AT ${i.at_dropped} dropped; video ${i.video_cuts} cuts, `
      + `${i.video_stalls} stalls; ${i.drone_reboots} reboots`;
  }
}

// A live session is recorded; a replay has play, pause, speed and a seek bar in the flight's time.
let recording = null;
function showRecording(s) {
  recording = s.recording;
  const rec = $("st-rec");
  if (s.replay) {
    setPill(rec, "replay", "");
  } else if (s.recording) {
    setPill(rec, s.recording.error ? "ERROR" : `● ${(s.recording.bytes_in / 1e6).toFixed(1)} MB`, s.recording.error ? "bad" : "ok");
    rec.title = s.recording.error ?? `${s.recording.directory}/${s.recording.file}`;
  } else {
    setPill(rec, "off", "warn");
  }
  const button = $("btn-record");
  button.hidden = Boolean(s.replay);
  button.textContent = s.recording ? "Stop recording" : "Start recording";
}

let seeking = false;
function showReplay(replay) {
  $("replay").hidden = !replay;
  document.body.dataset.replay = replay ? (replay.finished ? "finished" : replay.playing ? "playing" : "paused") : "";
  if (!replay) return;
  const seek = $("replay-seek");
  seek.max = String(replay.duration_s);
  if (!seeking) seek.value = String(replay.position_s);
  $("replay-time").textContent = `${replay.position_s.toFixed(1)} / ${replay.duration_s.toFixed(1)} s`;
  $("btn-replay-play").textContent = replay.playing ? "pause" : "play";
  const select = $("replay-speed");
  if (document.activeElement !== select) select.value = String(replay.speed);
  const slow = replay.playing && replay.achieved_speed > 0 && replay.achieved_speed < 0.9 * replay.speed;
  $("replay-note").textContent = replay.finished ? "finished" :
    slow ? `running at ${replay.achieved_speed.toFixed(2)}× (every frame is processed)` : replay.note;
}

async function replayControl(path, body, what) {
  const result = report(await api("POST", `/api/replay/${path}`, body), what);
  if (result.ok) showReplay(result.data);
}

// ---------------------------------------------------------------------------------------------
// Commands

const commands = new CommandLine((result, path) => report(result, path.split("/").pop().replace("_", " ")));

function command(name) {
  if (name === "emergency") {
    // straight out, never behind a queued move
    commands.clear();
    api("POST", "/api/commands/emergency").then((r) => report(r, "EMERGENCY"));
    return;
  }
  commands.send(`/api/commands/${name}`);
}

let modeRequest = false;
async function setMode(event) {
  const want = event.target.checked ? "autonomous" : "manual";
  modeRequest = true;
  const result = report(await api("POST", "/api/mode", { mode: want }), `mode ${want}`);
  modeRequest = false;
  $("mode-reason").textContent = result.ok ? "" : result.error;
  if (!result.ok) event.target.checked = !event.target.checked;
}

let cameraRequest = false;
async function setCamera(event) {
  cameraRequest = true;
  report(await api("POST", "/api/camera", { camera: event.target.value }), `camera ${event.target.value}`);
  cameraRequest = false;
  pollStatus();
}

function bindButtons() {
  const buttons = {
    "btn-emergency": "emergency", "btn-takeoff": "takeoff", "btn-land": "land",
    "btn-hover": "hover", "btn-flat-trim": "flat_trim",
  };
  for (const [id, name] of Object.entries(buttons)) {
    $(id).addEventListener("click", (e) => {
      command(name);
      e.currentTarget.blur();  // keep the keyboard for flying
    });
  }
  document.querySelectorAll('input[name="layer"]').forEach((el) => el.addEventListener("change", sendLayers));
  document.querySelectorAll('input[name="camera"]').forEach((el) => el.addEventListener("change", setCamera));
  $("autonomous").addEventListener("change", setMode);
  $("btn-ekf-reset").addEventListener("click", async (e) => {
    e.currentTarget.blur();
    report(await api("POST", "/api/ekf/reset"), "EKF reset");
  });
  $("gain").addEventListener("input", () => { $("gain-value").textContent = Number($("gain").value).toFixed(2); });
  $("btn-record").addEventListener("click", async (e) => {
    e.currentTarget.blur();
    const what = recording ? "stop" : "start";
    report(await api("POST", `/api/recording/${what}`), `recording ${what}`);
    pollStatus();
  });
  $("btn-replay-play").addEventListener("click", (e) => {
    e.currentTarget.blur();
    replayControl(e.currentTarget.textContent === "pause" ? "pause" : "play", undefined, "replay");
  });
  const seek = $("replay-seek");
  seek.addEventListener("input", () => {
    seeking = true;
    $("replay-time").textContent = `${Number(seek.value).toFixed(1)} / ${Number(seek.max).toFixed(1)} s`;
  });
  seek.addEventListener("change", async () => {
    await replayControl("seek", { t_s: Number(seek.value) }, "seek");
    seeking = false;
    seek.blur();
  });
  $("replay-speed").addEventListener("change", (e) => {
    replayControl("speed", { speed: Number(e.target.value) }, "speed");
    e.target.blur();
  });
}

function showKey(key, down) {
  document.querySelectorAll(`kbd[data-key="${CSS.escape(key)}"]`).forEach((el) => el.classList.toggle("down", down));
}

// ---------------------------------------------------------------------------------------------

function start() {
  bindButtons();
  new Keyboard({
    move: (sticks) => commands.send("/api/commands/move", sticks),
    action: command,
    gain: () => Number($("gain").value),
    show: showKey,
  });
  video.socket = new ReconnectingSocket("/ws/video", { onOpen: sendLayers, onMessage: onVideoMessage });
  link.telemetry = new ReconnectingSocket("/ws/telemetry", { onMessage: onTelemetry });
  setInterval(checkLink, 250);
  setInterval(pollStatus, STATUS_POLL_MS);
  pollStatus();
  checkTelemetrySchema();
  const drawPlots = () => {
    for (const plot of Object.values(plots)) plot.draw();
    requestAnimationFrame(drawPlots);
  };
  requestAnimationFrame(drawPlots);
}

start();
