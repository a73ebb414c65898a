// panocal calibration wizard: polls /api/state, refreshes the live view, posts the buttons' actions.
// Plain JavaScript, no build step, nothing fetched from elsewhere.
"use strict";

const $ = (id) => document.getElementById(id);
// this run's token, put into the page by the server; every action sends it (the images use its cookie)
const TOKEN = document.querySelector('meta[name="panocal-token"]').content;
let state = null;
let coverageKey = "";
let resultKey = "";
let rigKey = "";
let liveCamera = null;
let controlsKey = "";
// what each plot of the calibration report shows
const PLOT_CAPTIONS = {
  "residuals.png": "Reprojection residuals of every corner (px), by position in the image and as a histogram",
  "coverage.png": "Where the kept views' corners fall in the mirror image",
  "view_rms.png": "RMS reprojection error of each view (px); views left out are marked",
};

function showError(msg) {
  const el = $("error");
  el.textContent = msg ? "Error: " + msg : "";
  el.title = msg || "";
  el.hidden = !msg;
}

function num(v, digits = 6) {
  if (v === null || v === undefined) return "\u2014";
  if (typeof v !== "number") return String(v);
  if (v === 0) return "0";
  return Math.abs(v) >= 1e-3 && Math.abs(v) < 1e6 ? String(Number(v.toPrecision(digits))) : v.toExponential(3);
}

function cell(tr, text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  tr.appendChild(td);
  return td;
}

async function post(path, body) {
  try {
    const r = await fetch(path, {method: "POST", headers: {"Content-Type": "application/json", "X-Panocal-Token": TOKEN},
                                 body: JSON.stringify(body || {})});
    const j = await r.json();
    showError(j.ok ? "" : j.error);
    if (j.ok && j.message) $("message").textContent = j.message;
  } catch (e) {
    showError("the wizard did not answer: " + e);
  }
  poll();
}

async function poll() {
  try {
    const r = await fetch("/api/state", {cache: "no-store", headers: {"X-Panocal-Token": TOKEN}});
    state = await r.json();
    render(state);
  } catch (e) {
    showError("lost the connection to the wizard: " + e);
  }
}

function activeCamera(s) {
  return s.cameras.find((c) => c.active) || s.cameras[0];
}

function render(s) {
  const cam = activeCamera(s);
  liveCamera = cam.name;
  $("mode").textContent = (s.mode === "rig" ? "rig " + s.layout : "single camera") + " \u00b7 board " + s.board +
    (s.synthetic ? " \u00b7 synthetic camera" : "");
  $("live-camera").textContent = s.mode === "rig" ? "(camera " + cam.name + ")" : "";
  showError(s.error);
  $("message").textContent = s.message || "";

  // camera tabs (rigs)
  const nav = $("cameras");
  nav.hidden = s.mode !== "rig";
  if (s.mode === "rig") {
    const want = s.cameras.map((c) => c.name + (c.saved ? "\u2713" : "") + (c.active ? "*" : "")).join(",");
    if (nav.dataset.key !== want) {
      nav.dataset.key = want;
      nav.textContent = "cameras: ";
      for (const c of s.cameras) {
        const b = document.createElement("button");
        b.type = "button";
        b.textContent = c.name + (c.saved ? " \u2713" : "");
        if (c.active) b.className = "active";
        b.onclick = () => post("/api/camera", {name: c.name});
        nav.appendChild(b);
      }
    }
  }

  // detection (of the active camera's latest frame: the one its live view shows)
  const d = s.detection || {};
  const who = s.mode === "rig" ? cam.name + ": " : "";
  let line = "waiting for " + (s.mode === "rig" ? "camera " + cam.name : "the camera") + " ...";
  if (d.camera === cam.name && d.sequence !== null && d.sequence !== undefined) {
    line = d.found ? `board found (${d.n_corners} corners)` + (d.steady ? ", steady" : ", moving") +
      (d.motion_px !== null ? `, motion ${d.motion_px.toFixed(2)} px` : "") : "no board in view";
    if (d.verdict) line += " \u2014 " + d.verdict;
    line = who + line;
  }
  $("detection").textContent = line;

  // buttons
  const auto = $("auto");
  auto.textContent = s.auto ? "Stop auto-capture" : "Start auto-capture";
  auto.classList.toggle("on", s.auto);
  auto.disabled = s.busy;
  $("capture").disabled = s.busy || !d.found;
  $("delete").disabled = s.busy || cam.n_views === 0;
  $("calibrate").disabled = !s.can_calibrate;
  $("save").disabled = !s.can_save;
  const rigBtn = $("rig-calibrate");
  rigBtn.hidden = s.mode !== "rig";
  rigBtn.disabled = !s.can_calibrate_rig;
  const job = $("job");
  job.hidden = !s.job;
  job.textContent = s.job ? s.job.name + " ... " + (s.job.progress || "") : "";

  // views and coverage
  $("n-views").textContent = cam.n_views;
  $("views-camera").textContent = s.mode === "rig" ? "(camera " + cam.name + ")" : "";
  const views = $("views");
  if (views.dataset.key !== cam.name + ":" + cam.version + ":" + s.busy) {
    views.dataset.key = cam.name + ":" + cam.version + ":" + s.busy;
    views.textContent = "";
    for (const v of cam.views) {   // every kept view, each with its own delete button
      const li = document.createElement("li");
      li.dataset.number = v.number;
      li.appendChild(document.createTextNode(`view ${v.number}: azimuth ${num(v.azimuth_deg, 3)}\u00b0, ` +
        `tilt ${num(v.tilt_deg, 2)}\u00b0` + (v.manual ? " (manual)" : "")));
      const del = document.createElement("button");
      del.type = "button";
      del.className = "delete-view";
      del.textContent = "delete";
      del.title = "delete view " + v.number;
      del.disabled = s.busy;
      del.onclick = () => post("/api/delete", {number: v.number});
      li.appendChild(del);
      views.appendChild(li);
    }
  }
  renderControls(s, cam);
  const cov = cam.coverage;
  $("hint").textContent = cov ? cov.hint : "waiting for the first frame ...";
  const missing = $("missing");
  missing.textContent = "";
  if (cov) {
    if (cov.missing.length === 0) {
      const li = document.createElement("li");
      li.className = "ok";
      li.textContent = "coverage suffices: calibrate";
      missing.appendChild(li);
    }
    for (const m of cov.missing) {
      const li = document.createElement("li");
      li.textContent = "missing: " + m;
      missing.appendChild(li);
    }
  }
  const key = cam.name + ":" + cam.version + ":" + (cov ? "1" : "0");
  if (key !== coverageKey && cov) {
    coverageKey = key;
    $("coverage").src = "/api/coverage.png?camera=" + encodeURIComponent(cam.name) + "&v=" + cam.version;
  }

  renderResult(cam);
  renderRig(s);
}

function renderResult(cam) {
  const res = cam.result;
  const section = $("results");
  const key = cam.name + ":" + cam.version;
  section.hidden = !res;
  if (!res) { resultKey = ""; return; }
  $("saved").textContent = cam.saved ? "saved to " + cam.saved : "";
  if (key === resultKey) return;
  resultKey = key;
  $("result-camera").textContent = cam.name;
  const msg = $("result-message");
  msg.textContent = res.message;
  msg.className = res.ok ? "ok" : "bad";
  const tbody = $("params").querySelector("tbody");
  tbody.textContent = "";
  for (const p of res.params || []) {
    const tr = document.createElement("tr");
    cell(tr, p.name);
    cell(tr, num(p.value), "num");
    cell(tr, p.sigma === null ? "\u2014" : "\u00b1 " + num(p.sigma, 3), "num");
    cell(tr, p.unit);
    cell(tr, p.status);
    tr.title = p.meaning || "";
    tbody.appendChild(tr);
  }
  const link = $("report-link");
  link.hidden = !res.report;
  if (res.report) link.href = res.report;
  const plots = $("plots");
  plots.textContent = "";
  for (const src of res.plots || []) {
    const file = src.split("/").pop();
    const fig = document.createElement("figure");
    const img = document.createElement("img");
    img.src = src + "?v=" + cam.version;
    img.alt = PLOT_CAPTIONS[file] || file;
    const cap = document.createElement("figcaption");
    cap.textContent = PLOT_CAPTIONS[file] || file;
    fig.appendChild(img);
    fig.appendChild(cap);
    plots.appendChild(fig);
  }
}

function renderControls(s, cam) {
  // the inputs show the camera's values; never overwrite what the operator is typing
  $("controls-camera").textContent = s.mode === "rig" ? "(camera " + cam.name + ")" : "";
  const c = cam.controls || {};
  const key = cam.name + ":" + JSON.stringify(c);
  if (key === controlsKey) return;
  controlsKey = key;
  for (const [id, k] of [["exposure", "exposure_us"], ["gain", "gain"], ["focus", "focus"]]) {
    const el = $(id);
    if (document.activeElement !== el) el.value = c[k] === null || c[k] === undefined ? "" : c[k];
  }
}

$("controls-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const body = {camera: liveCamera};
  for (const [id, k] of [["exposure", "exposure_us"], ["gain", "gain"], ["focus", "focus"]]) {
    const v = $(id).value.trim();
    if (v !== "") body[k] = Number(v);
  }
  controlsKey = "";
  post("/api/controls", body);
});

function renderRig(s) {
  const rig = s.rig;
  const section = $("rig");
  section.hidden = s.mode !== "rig" || !rig;
  if (!rig || rigKey === String(s.rig_version)) return;
  rigKey = String(s.rig_version);
  const m = $("rig-message");
  m.textContent = rig.message + ` (${rig.shared_sets} of ${rig.n_sets} sets seen by two or more cameras)`;
  m.className = rig.ok ? "ok" : "bad";
  const tb = $("rig-table").querySelector("tbody");
  tb.textContent = "";
  for (const c of rig.cameras) {
    const tr = document.createElement("tr");
    cell(tr, c.camera);
    cell(tr, c.placed ? "yes" : "no", c.placed ? "ok" : "bad");
    cell(tr, c.sets, "num");
    cell(tr, num(c.rms_px, 3), "num");
    cell(tr, c.sigma_rotation_deg.map((v) => num(v, 2)).join(", "), "num");
    cell(tr, c.sigma_position_mm.map((v) => num(v, 2)).join(", "), "num");
    tb.appendChild(tr);
  }
  const fig = $("rig-figure");
  fig.hidden = !rig.plot;
  if (rig.plot) {
    $("rig-plot").src = rig.plot + "?v=" + s.rig_version;
    $("rig-report").href = rig.report;
  }
  $("rig-files").textContent = rig.files && rig.files.length ?
    "rig calibration files (with each camera's pose in the rig): " + rig.files.join(", ") : "";
  const chk = rig.check;
  $("check-summary").textContent = chk ? chk.summary : "";
  $("check-summary").className = chk && chk.ok ? "ok" : "bad";
  const ct = $("check-table").querySelector("tbody");
  ct.textContent = "";
  for (const r of chk ? chk.rows : []) {
    const tr = document.createElement("tr");
    cell(tr, r.camera);
    cell(tr, r.status, r.status === "ok" ? "ok" : "bad");
    cell(tr, num(r.tilt_deg, 3), "num");
    cell(tr, num(r.tilt_tol_deg, 3), "num");
    cell(tr, num(r.offset_mm, 3), "num");
    cell(tr, num(r.offset_tol_mm, 3), "num");
    cell(tr, num(r.sigma_tilt_deg, 2), "num");
    cell(tr, num(r.sigma_offset_mm, 2), "num");
    cell(tr, r.note || "");
    ct.appendChild(tr);
  }
}

// the live view: the next frame as soon as the last one is shown
function nextLive() {
  const cam = liveCamera ? "camera=" + encodeURIComponent(liveCamera) + "&" : "";
  $("live").src = "/api/live.jpg?" + cam + "t=" + Date.now();
}
$("live").addEventListener("load", () => setTimeout(nextLive, 80));
$("live").addEventListener("error", () => setTimeout(nextLive, 400));

$("auto").onclick = () => post("/api/auto", {on: !(state && state.auto)});
$("capture").onclick = () => post("/api/capture");
$("delete").onclick = () => post("/api/delete");
$("calibrate").onclick = () => post("/api/calibrate");
$("save").onclick = () => post("/api/save");
$("rig-calibrate").onclick = () => post("/api/rig");

poll().then(nextLive);
setInterval(poll, 500);
