// egoavatar web page: upload with progress, job polling, player, live viewer (WebSocket, mouse orbit).
"use strict";
const $ = (id) => document.getElementById(id);
let token = sessionStorage.getItem("egoavatar-token") || "";
let liveSocket = null;

function headers() { return { Authorization: "Bearer " + token }; }

async function api(path, opts = {}) {
  const res = await fetch(path, { ...opts, headers: { ...headers(), ...(opts.headers || {}) } });
  if (!res.ok) {
    let detail = res.statusText;
    try { detail = (await res.json()).detail || detail; } catch (e) { /* not JSON */ }
    throw new Error(res.status + ": " + detail);
  }
  return res;
}

function setStatus(el, text, state) { el.textContent = text; el.dataset.state = state || ""; }

async function useToken(t) {
  token = t.trim();
  sessionStorage.setItem("egoavatar-token", token);
  try {
    const avatars = await (await api("/v1/avatars")).json();
    $("avatar").innerHTML = avatars.map((a) => `<option>${a.name}</option>`).join("");
    $("token-state").textContent = "ok";
    refreshJobs();
    refreshSessions();
  } catch (e) {
    $("token-state").textContent = e.message;
  }
}

// ------------------------------------------------------------------ upload
function upload(ev) {
  ev.preventDefault();
  const form = new FormData();
  const video = $("video").files[0];
  if (!video) return;
  form.append("video", video);
  if ($("head_pose").files[0]) form.append("head_pose", $("head_pose").files[0]);
  form.append("avatar", $("avatar").value);
  form.append("views", $("views").value);
  form.append("preset", $("preset").value);
  const xhr = new XMLHttpRequest();
  xhr.open("POST", "/v1/jobs");
  xhr.setRequestHeader("Authorization", "Bearer " + token);
  xhr.upload.onprogress = (e) => { if (e.lengthComputable) $("upload-progress").value = 100 * e.loaded / e.total; };
  xhr.onload = () => {
    let body = {};
    try { body = JSON.parse(xhr.responseText); } catch (e) { /* empty */ }
    if (xhr.status === 202) {
      $("upload-progress").value = 100;
      setStatus($("job-status"), `job ${body.id}: queued`, "queued");
      poll(body.id);
    } else {
      setStatus($("job-status"), `upload refused (${xhr.status}): ${body.detail || xhr.statusText}`, "failed");
    }
  };
  xhr.onerror = () => setStatus($("job-status"), "upload failed (connection closed: over the size limit?)", "failed");
  $("upload-progress").value = 0;
  $("job-progress").value = 0;
  setStatus($("job-status"), "uploading…", "uploading");
  xhr.send(form);
}

async function poll(id) {
  try {
    const job = await (await api(`/v1/jobs/${id}`)).json();
    $("job-progress").value = job.frames_total ? 100 * job.frames_done / job.frames_total : 0;
    // throughput since the job started, and the pipeline latency of a frame (queueing included)
    const end = job.finished || Date.now() / 1000;
    const fps = job.started && end > job.started ? `, ${(job.frames_done / (end - job.started)).toFixed(1)} frames/s` : "";
    const t = fps + (job.timings && job.timings.end_to_end ? `, latency ${(job.timings.end_to_end.p50_ms / 1000).toFixed(1)} s` : "");
    setStatus($("job-status"), `job ${id}: ${job.state} (${job.frames_done}/${job.frames_total} frames${t})` +
      (job.error ? ` — ${job.error}` : ""), job.state);
    if (job.state === "done") { play(id); refreshJobs(); return; }
    if (job.state === "failed") { refreshJobs(); return; }
  } catch (e) {
    setStatus($("job-status"), e.message, "failed");
    return;
  }
  setTimeout(() => poll(id), 500);
}

// ------------------------------------------------------------------ player and downloads
async function play(id) {
  const blob = await (await api(`/v1/jobs/${id}/video`)).blob();
  const player = $("player");
  if (player.src) URL.revokeObjectURL(player.src);
  player.src = URL.createObjectURL(blob);
  player.dataset.job = id;
  $("player-info").textContent = `job ${id} (${(blob.size / 1e6).toFixed(2)} MB)`;
  const links = [["motion.bvh", "BVH"], ["mesh/0.glb", "GLB (frame 0)"], ["gaussians/0.ply", "PLY (frame 0)"],
    ["video", "MP4"]];
  $("downloads").innerHTML = links.map(([p, n]) => `<a href="#" data-path="${p}">${n}</a>`).join(" · ");
  $("downloads").querySelectorAll("a").forEach((a) => a.addEventListener("click", async (e) => {
    e.preventDefault();
    const b = await (await api(`/v1/jobs/${id}/${a.dataset.path}`)).blob();
    const link = document.createElement("a");
    link.href = URL.createObjectURL(b);
    link.download = `${id}_${a.dataset.path.replace(/\//g, "_")}`;
    link.click();
  }));
}

async function refreshJobs() {
  try {
    const jobs = await (await api("/v1/jobs")).json();
    $("jobs").querySelector("tbody").innerHTML = jobs.map((j) =>
      `<tr><td>${j.id.slice(0, 8)}</td><td>${j.state}</td><td>${j.frames_done}/${j.frames_total}</td>` +
      `<td>${j.state === "done" ? `<button data-play="${j.id}">play</button>` : ""}` +
      `${j.state === "running" ? `<button data-watch="${j.id}">watch</button>` : ""}</td></tr>`).join("");
    $("jobs").querySelectorAll("[data-play]").forEach((b) => b.addEventListener("click", () => play(b.dataset.play)));
    $("jobs").querySelectorAll("[data-watch]").forEach((b) => b.addEventListener("click", () => watch(b.dataset.watch)));
  } catch (e) { /* token not set yet */ }
}

// ------------------------------------------------------------------ live viewer
const orbit = { azimuth: 0, elevation: 0.14, distance: 3.2 };
let lastSent = 0;

async function refreshSessions() {
  try {
    const sessions = await (await api("/v1/sessions")).json();
    $("sessions").querySelector("tbody").innerHTML = sessions.map((s) =>
      `<tr><td>${s.id.slice(0, 8)}</td><td>${s.avatar}</td><td>${s.frames_out}</td><td>${s.dropped}</td>` +
      `<td><button data-watch="${s.id}">watch</button></td></tr>`).join("");
    $("sessions").querySelectorAll("[data-watch]").forEach((b) => b.addEventListener("click", () => watch(b.dataset.watch)));
  } catch (e) { /* token not set yet */ }
}

function watch(id) {
  if (liveSocket) liveSocket.close();
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${scheme}://${location.host}/v1/sessions/${id}/live`, ["egoavatar.v1", "bearer." + token]);
  ws.binaryType = "blob";
  liveSocket = ws;
  const img = $("live-frame");
  let frames = 0;
  ws.onopen = () => { setStatus($("live-status"), `connected to ${id.slice(0, 8)}`, "live"); sendOrbit(true); };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") {
      const m = JSON.parse(ev.data);
      if (m.seq !== undefined) {
        img.dataset.view = m.view;
        setStatus($("live-status"), `session ${id.slice(0, 8)}: frame ${m.seq}, ${m.latency_ms} ms, ${frames} shown`, "live");
      } else if (m.state) {
        setStatus($("live-status"), `session ${id.slice(0, 8)}: ${m.state}`, m.state);
      }
      return;
    }
    frames += 1;
    img.nextElementSibling.textContent = "";
    const old = img.src;
    img.src = URL.createObjectURL(ev.data);
    img.dataset.frames = String(frames);
    if (old) URL.revokeObjectURL(old);
  };
  ws.onclose = () => { if (liveSocket === ws) setStatus($("live-status"), "disconnected", ""); };
}

function sendOrbit(force) {
  const now = performance.now();
  if (!liveSocket || liveSocket.readyState !== WebSocket.OPEN || (!force && now - lastSent < 50)) return;
  lastSent = now;
  liveSocket.send(JSON.stringify(orbit));
}

function setupOrbit() {
  const view = $("live-view");
  let drag = null;
  view.addEventListener("mousedown", (e) => { drag = { x: e.clientX, y: e.clientY }; });
  window.addEventListener("mouseup", () => { if (drag) sendOrbit(true); drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    orbit.azimuth -= (e.clientX - drag.x) * 0.01;
    orbit.elevation = Math.max(-1.2, Math.min(1.4, orbit.elevation + (e.clientY - drag.y) * 0.01));
    drag = { x: e.clientX, y: e.clientY };
    view.dataset.azimuth = orbit.azimuth.toFixed(3);
    sendOrbit(false);
  });
  view.addEventListener("wheel", (e) => {
    e.preventDefault();
    orbit.distance = Math.max(0.5, Math.min(20, orbit.distance * (e.deltaY > 0 ? 1.1 : 0.9)));
    sendOrbit(false);
  }, { passive: false });
}

$("token-form").addEventListener("submit", (e) => { e.preventDefault(); useToken($("token").value); });
$("upload-form").addEventListener("submit", upload);
$("refresh-jobs").addEventListener("click", refreshJobs);
$("refresh-sessions").addEventListener("click", refreshSessions);
setupOrbit();
if (token) { $("token").value = token; useToken(token); }
