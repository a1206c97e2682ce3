// UltraHiT operator page. Plain JS, no build step.
// State arrives over the WebSocket /api/ws; commands are REST calls with the console token
// (Authorization: Bearer) and the control lease (X-Lease). While this tab holds control it
// sends a heartbeat every 150 ms: if it goes silent for 0.5 s during a teleop motion, the
// robot holds (the console's watchdog).
// One click: once the token is entered, Start scan / Start recording take control and set
// the mode themselves. Controls that cannot act are disabled and say why.
"use strict";

const $ = (id) => document.getElementById(id);
const esc = (s) => String(s ?? "").replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
const store = window.sessionStorage;
let lease = store.getItem("ultrahit.lease") || null;
let ws = null;
let lastState = null;
let subjectsBySplit = {standard: ["standard", "standard-F", "standard-M"]};
let keyToAction = {};
let selectedTrial = null;
// The Replay tab (replay.js); should it not have loaded, the rest of the page works without it.
const replay = window.uhReplay || {list() {}, listFailed() {}, open() {}, shown() {}, isShown: () => false, key() {}};

function toast(text, isError) {
  const t = $("toast");
  t.textContent = text;
  t.className = "toast" + (isError ? " err" : "");
  clearTimeout(toast._h);
  toast._h = setTimeout(() => { t.className = "toast hidden"; }, isError ? 6000 : 3000);
}

async function api(method, path, body, opts = {}) {
  const headers = {"Content-Type": "application/json"};
  const token = $("token").value.trim();
  if (token) headers["Authorization"] = "Bearer " + token;
  if (lease) headers["X-Lease"] = lease;
  let res;
  try {
    res = await fetch(path, {method, headers, body: body === undefined ? undefined : JSON.stringify(body)});
  } catch (e) {
    if (!opts.quiet) toast("console unreachable: " + e, true);
    throw e;
  }
  let data = null;
  try { data = await res.json(); } catch (e) { data = null; }
  if (!res.ok) {
    const msg = (data && data.detail) ? data.detail : res.status + " " + res.statusText;
    if (!opts.quiet) toast(msg, true);
    const err = new Error(msg); err.status = res.status; throw err;
  }
  return data;
}

// --- emergency stop: no token, one click --------------------------------------------------
async function estop(source) {
  try {
    const r = await fetch("/api/estop", {method: "POST", headers: {"Content-Type": "application/json"},
                                         body: JSON.stringify({source: source || "operator page"})});
    const d = await r.json();
    toast("EMERGENCY STOP latched (hold after " + d.latency_ms + " ms)", true);
  } catch (e) {
    if (ws && ws.readyState === 1) ws.send(JSON.stringify({type: "estop", source: "operator page (ws)"}));
    toast("e-stop request failed over HTTP: sent over the WebSocket", true);
  }
}
$("estop").addEventListener("click", () => estop("operator page"));

// --- control --------------------------------------------------------------------------------
$("token").value = store.getItem("ultrahit.token") || "";
$("token").addEventListener("change", () => store.setItem("ultrahit.token", $("token").value.trim()));
$("operator").value = store.getItem("ultrahit.operator") || "";
$("operator").addEventListener("change", () => store.setItem("ultrahit.operator", $("operator").value.trim()));

$("take").addEventListener("click", async () => {
  const who = ($("operator").value.trim() || "operator") + " (operator page)";
  try {
    const d = await api("POST", "/api/control/acquire", {client: who, force: $("force").checked});
    lease = d.lease_id; store.setItem("ultrahit.lease", lease);
    toast("you have control as " + d.holder);
  } catch (e) { /* toast shown */ }
});
$("release").addEventListener("click", async () => {
  try { await api("POST", "/api/control/release"); } catch (e) {}
  lease = null; store.removeItem("ultrahit.lease");
});
$("set-mode").addEventListener("click", () => api("PUT", "/api/mode", {mode: $("mode").value}).catch(() => {}));

// One click: have the control lease (this tab's own, renewed by showing it) and the mode.
async function ensureControl() {
  if (!$("token").value.trim()) { toast("enter the console token first (printed in the terminal at start)", true); throw new Error("no token"); }
  const who = ($("operator").value.trim() || "operator") + " (operator page)";
  const d = await api("POST", "/api/control/acquire", {client: who, force: false});
  lease = d.lease_id; store.setItem("ultrahit.lease", lease);
}
async function ensureMode(mode) {
  if (!lastState || lastState.mode !== mode) await api("PUT", "/api/mode", {mode});
}
async function oneClick(mode, fn) {
  try { await ensureControl(); await ensureMode(mode); return await fn(); } catch (e) { return null; }
}
$("reset-estop").addEventListener("click", () => {
  if (!confirm("Reset the emergency stop? The robot stays where it is; motion is allowed again.")) return;
  api("POST", "/api/estop/reset", {confirm: true}).then(() => toast("emergency stop reset")).catch(() => {});
});

setInterval(() => {  // heartbeat while we hold control
  if (!lease) return;
  if (ws && ws.readyState === 1) ws.send(JSON.stringify({type: "heartbeat", lease}));
  else api("POST", "/api/control/heartbeat", undefined, {quiet: true}).catch(() => {});
}, 150);

// --- episode / subjects ----------------------------------------------------------------------
function fillSubjects() {
  const ids = subjectsBySplit[$("split").value] || [];
  $("subject").innerHTML = ids.map((s) => `<option>${esc(s)}</option>`).join("");
}
$("split").addEventListener("change", fillSubjects);
function episodeBody() {
  return {subject: $("subject").value, start: $("start").value, motion: $("motion").value,
          seed: parseInt($("seed").value || "0", 10)};
}
$("new-episode").addEventListener("click", () => api("POST", "/api/episode/reset", episodeBody()).then(() => toast("episode ready")).catch(() => {}));
$("continue").addEventListener("click", () => {
  const subj = lastState && lastState.episode ? lastState.episode.subject_id : "standard";
  api("POST", "/api/episode/reset", {subject: subj, start: "here"}).then(() => toast("continuing from here")).catch(() => {});
});

// --- teleop pad (UltraBot keyboard layout) ------------------------------------------------
const PAD = [["up", "forward", "down"], ["left", "back", "right"], ["yaw-", "pitch+", "yaw+"], ["roll-", "pitch-", "roll+"]];
function buildPad(actions) {
  const byName = Object.fromEntries(actions.map((a) => [a.name, a]));
  keyToAction = Object.fromEntries(actions.map((a) => [a.key, a.name]));
  $("pad").innerHTML = PAD.flat().map((n) => {
    const a = byName[n];
    const axis = (a.kind === "translate" ? "" : "r") + (a.sign > 0 ? "+" : "−") + a.axis;
    return `<button data-action="${esc(n)}" id="pad-${esc(n)}">${esc(n)}<span class="key">${esc(a.key)}</span><span class="axis">${axis}</span></button>`;
  }).join("");
  for (const b of $("pad").querySelectorAll("button")) b.addEventListener("click", () => teleop(b.dataset.action));
}
async function teleop(action, quietBusy) {
  try { await api("POST", "/api/teleop/action", {action}, {quiet: quietBusy}); }
  catch (e) { if (quietBusy && e.status !== 409) toast(e.message, true); }
}
$("stop-stage").addEventListener("click", () => teleop("stop"));
document.addEventListener("keydown", (ev) => {
  // (The replay's frame slider takes no text: Space there is the e-stop too.)
  const a = document.activeElement;
  const typing = ["INPUT", "TEXTAREA", "SELECT"].includes(a.tagName) && !(a.tagName === "INPUT" && a.type === "range");
  if (ev.key === "Escape") { ev.preventDefault(); estop("operator page (Esc)"); return; }
  if (typing || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  if (ev.key === " ") { ev.preventDefault(); estop("operator page (Space)"); return; }
  if (replay.isShown()) { replay.key(ev); return; }  // teleop keys are off while a replay is shown
  const k = ev.key.toLowerCase();
  if (k === "x") { ev.preventDefault(); teleop("stop", ev.repeat); return; }
  if (keyToAction[k]) { ev.preventDefault(); teleop(keyToAction[k], ev.repeat); }
});

// --- autonomous / recording / trials ------------------------------------------------------
$("start-scan").addEventListener("click", () => oneClick("autonomous", () => api("POST", "/api/scans", {
  policy: $("policy").value, ...episodeBody(), record: $("record-scan").checked,
  operator: $("operator").value.trim() || null, notes: $("notes").value}).then((d) => toast("scan " + d.scan_id + " started"))));
$("abort-scan").addEventListener("click", () => api("POST", "/api/scans/abort").catch(() => {}));
$("rec-start").addEventListener("click", () => oneClick("teleop", () => api("POST", "/api/recordings/start", {
  ...episodeBody(), operator: $("operator").value.trim() || "operator", notes: $("notes").value}).then((d) => toast("recording episode " + d.episode_index))));
$("rec-save").addEventListener("click", () => api("POST", "/api/recordings/save", {notes: $("notes").value || null})
  .then((d) => { toast("saved episode " + d.episode_index + (d.success ? " (success)" : " (not a success)")); refreshRecordings(); }).catch(() => {}));
$("rec-discard").addEventListener("click", () => { if (confirm("Discard the episode being recorded?")) api("POST", "/api/recordings/discard").then(() => toast("discarded")).catch(() => {}); });
$("trial-start").addEventListener("click", () => api("POST", "/api/trials", {
  policy: $("trial-policy").value, split: $("trial-split").value, count: parseInt($("trial-count").value || "1", 10)})
  .then((d) => { selectedTrial = d.trial_id; toast("trial " + d.trial_id + " queued"); refreshTrials(); }).catch(() => {}));

const pct = (x) => (x === undefined || x === null) ? "—" : Math.round(100 * x) + "%";
async function refreshRecordings() {
  try {
    const d = await api("GET", "/api/recordings", undefined, {quiet: true});
    $("dataset").textContent = d.dataset;
    replay.list(d);  // the Replay tab's list (replay.js)
    const html = d.episodes.slice().reverse().map((e) =>
      `<tr><td><button class="secondary small" data-replay="${e.episode_index}" title="replay episode ${e.episode_index} (Replay tab)">▶</button> ${e.episode_index}${e.recovered ? ' <span class="badge" title="saved after a crash from the journal">recovered</span>' : ""}</td><td>${esc(e.subject_id === "standard-X" ? "standard" : e.subject_id)}</td><td>${esc(e.start_condition)}</td><td>${e.length}</td>` +
      `<td class="${e.success ? "yes" : "no"}">${e.success ? "yes" : "no"}${e.recovered ? " (recovered)" : ""}</td>` +
      `<td>${esc(e.operator)}</td><td>${esc(e.notes)}</td><td>${esc((e.recorded_at || "").slice(5, 16).replace("T", " "))}</td></tr>`).join("")
      || `<tr><td colspan="8" class="hint">no recordings yet</td></tr>`;
    const body = $("recordings").querySelector("tbody");
    if (body.dataset.html === html) return;  // unchanged: its replay buttons stay under the pointer
    body.innerHTML = html; body.dataset.html = html;
    for (const b of body.querySelectorAll("[data-replay]")) b.onclick = () => { showTab("replay"); replay.open(parseInt(b.dataset.replay, 10)); };
  } catch (e) { replay.listFailed(e.message); }
}
async function refreshTrials() {
  try {
    const d = await api("GET", "/api/trials", undefined, {quiet: true});
    $("trials").querySelector("tbody").innerHTML = d.trials.slice().reverse().map((t) => {
      const s = t.summary || {};
      const cancel = (t.state === "running" || t.state === "queued") ? `<button class="secondary" data-cancel="${t.trial_id}">cancel</button>` : "";
      return `<tr data-trial="${t.trial_id}"><td><a href="#" data-show="${t.trial_id}">${t.trial_id}</a></td><td>${esc(t.policy)}</td><td>${t.state}</td>` +
        `<td>${t.completed}/${t.total}</td><td>${pct(s.final_ica)}</td><td>${pct(s.pass_ica)}</td><td>${esc(s.scan_time_s || "—")}</td><td>${cancel}</td></tr>`;
    }).join("") || `<tr><td colspan="8" class="hint">no scripted trials yet</td></tr>`;
    for (const b of $("trials").querySelectorAll("[data-cancel]")) b.onclick = () => api("POST", `/api/trials/${b.dataset.cancel}/cancel`).then(refreshTrials).catch(() => {});
    for (const a of $("trials").querySelectorAll("[data-show]")) a.onclick = (ev) => { ev.preventDefault(); selectedTrial = a.dataset.show; refreshTrials(); };
    const id = selectedTrial || (d.trials.length ? d.trials[d.trials.length - 1].trial_id : null);
    if (id) {
      const t = await api("GET", `/api/trials/${id}`, undefined, {quiet: true});
      $("trial-results").querySelector("tbody").innerHTML = t.results.map((r) =>
        `<tr><td>${esc(r.subject_id)}</td><td>${esc(r.start)}</td><td>${esc(r.motion)}</td><td class="${r.final_ica ? "yes" : "no"}">${r.final_ica ? "yes" : "no"}</td>` +
        `<td>${r.pass_ica ? "yes" : "no"}</td><td>${r.scan_time_s.toFixed(1)}</td><td>${r.corrections}</td><td>${esc(r.failure || "—")}</td></tr>`).join("");
    }
  } catch (e) {}
}

// --- state --------------------------------------------------------------------------------
function render(s) {
  lastState = s;
  const e = s.estop || {}, ep = s.episode || {}, act = s.action || {}, rob = s.robot || {}, rec = s.recording || {};
  const banner = $("banner");
  if (e.latched) {
    banner.className = "banner stop";
    banner.textContent = `EMERGENCY STOP LATCHED — robot holding with reduced stiffness; motion refused until reset (by ${e.source})`;
  } else {
    banner.className = "banner " + (ep.state === "running" ? "run" : ep.state === "ready" ? "ok" : "idle");
    banner.textContent = `${String(s.mode).toUpperCase()} — episode ${ep.state || "none"}` + (s.watchdog ? ` — ${s.watchdog}` : "");
  }
  $("s-mode").textContent = s.mode;
  if (document.activeElement !== $("mode")) $("mode").value = s.mode;  // follow the console
  $("s-estop").innerHTML = e.latched ? `<b class="no">LATCHED</b> (${esc(e.source)}, hold latency ${e.latency_ms} ms)` : "released";
  $("s-rec").innerHTML = rec.active ? `<span class="rec-on">● REC</span> episode ${rec.episode_index}: ${rec.frames} frames, ${esc(rec.operator)}${rec.interrupted ? " <b>[" + esc(rec.interrupted) + "]</b>" : ""}` : "not recording";
  $("s-subject").textContent = ep.subject_id ? `${ep.subject_id} · ${ep.start} start · patient ${ep.motion}` : "—";
  $("s-episode").textContent = (ep.state || "—") + (ep.reason ? ` (${ep.reason})` : "") + (ep.result ? ` · Final-ICA ${ep.result.final_ica ? "yes" : "no"}` : "");
  $("s-stage").textContent = ep.stage ? (ep.stage === 1 ? "1 — transverse, to the bifurcation" : "2 — longitudinal ICA") : "—";
  $("s-action").textContent = act.current ? `${act.current} ${Math.round(100 * act.progress)}%` + (act.queued ? ` (next ${act.queued})` : "") : "—";
  $("s-last").textContent = act.last || "—";
  $("s-gate").textContent = s.gate || "— (no gated policy)";
  if (rob.contact_force_n !== undefined) {
    const lvl = forceLevel(Math.max(rob.contact_force_n, rob.total_force_n || 0), rob.safe_force_n);
    $("s-force").innerHTML = `<span class="force-${lvl}">normal ${rob.contact_force_n.toFixed(2)} N · total ${(rob.total_force_n ?? NaN).toFixed(2)} N</span> (limit ${rob.safe_force_n} N)`;
    pushForce(s);
  } else { $("s-force").textContent = "—"; }
  $("s-timer").textContent = ep.scan_time_s !== undefined ? `${ep.scan_time_s.toFixed(1)} s · ${ep.steps} decisions` : "—";
  $("s-rtf").textContent = `${(s.rtf || 0).toFixed(2)} · display ${Math.round((s.display || {}).fps || 0)} fps`;
  $("s-control").textContent = s.control ? s.control.holder + (lease ? " (this tab?)" : "") : "nobody";
  showDisabled(s);
  $("s-message").textContent = s.message || "";
  document.querySelectorAll(".pad button").forEach((b) => b.classList.toggle("active", b.dataset.action === act.current));
  const sc = s.scan;
  if (sc) {
    let t = `${sc.scan_id}: ${sc.policy} on ${sc.subject_id} — ${sc.state}, ${sc.decisions} decisions, ${sc.corrections} corrections`;
    if (sc.state !== "running") t += " — " + uhTimeline.outcome(sc);  // names the failure class (timeline.js)
    $("scan-status").textContent = t;
  }
  renderAutonomy(s.autonomy);
  renderDecision(s.decision);
  uhTimeline.update(s);  // the decision timeline and the end-of-scan report (timeline.js)
}

// --- the default autonomous policy and the policy's last decision -------------------------------
function renderAutonomy(a) {
  if (!a) return;
  $("autonomy").textContent = `Default policy: ${a.policy} — ${a.reason}`;
}
const pbar = (p, cls) => (p === null || p === undefined) ? "— (not evaluated)" :
  `<span class="bar ${cls || ""}" style="width:${Math.round(80 * p)}px"></span>${(100 * p).toFixed(1)}%`;
function renderDecision(d) {
  const rows = document.querySelectorAll("#decision tr.learned"), other = document.querySelectorAll("#decision tr.other");
  if (!d) {
    $("dec-kind").textContent = "no autonomous decision yet";
    $("d-action").textContent = "—";
    rows.forEach((r) => r.classList.add("hidden")); other.forEach((r) => r.classList.add("hidden"));
    return;
  }
  $("d-action").innerHTML = `<b>${esc(d.action)}</b>` + (d.gate ? ` · ${esc(d.gate)}` : "") + (d.note ? ` <span class="hint">${esc(d.note)}</span>` : "");
  rows.forEach((r) => r.classList.toggle("hidden", !d.learned));
  const ex = d.extras || {}, keys = Object.keys(ex);
  other.forEach((r) => r.classList.toggle("hidden", d.learned || !keys.length));
  if (d.learned) {
    $("dec-kind").textContent = `learned policy, window T = ${d.T}`;
    $("d-stage").textContent = d.stage === 1 ? "1 — transverse, to the bifurcation" : "2 — longitudinal ICA";
    $("d-stop").innerHTML = pbar(d.stop_prob, "stop");
    $("d-gate").innerHTML = (d.gate_prob === null || d.gate_prob === undefined) ? "— (not evaluated: the Stop Model stopped)" :
      `${esc(d.gate || (d.gate_prob >= 0.5 ? "corrective" : "routine"))} · P(corrective) ${pbar(d.gate_prob, "gate")}`;
    $("d-top").innerHTML = d.corrector_top ? d.corrector_top.map(([n, p]) => `<div class="top">${esc(n).padEnd(8, " ")} ${pbar(p)}</div>`).join("") : "— (not evaluated)";
    $("d-infer").textContent = `${d.infer_ms} ms` + (d.wait_ms !== null && d.wait_ms !== undefined ? ` (answer ${d.wait_ms.toFixed(1)} ms, off the control thread)` : "");
  } else {
    $("dec-kind").textContent = "this policy reports no probabilities";
    $("d-extras").textContent = keys.map((k) => `${k}: ${JSON.stringify(ex[k])}`).join(" · ");
  }
}

// --- controls that cannot act: disabled, with the reason shown -------------------------------
function reasons(s) {
  const latched = !!(s.estop || {}).latched, scanRunning = ((s.scan || {}).state) === "running";
  const rec = !!(s.recording || {}).active, token = !!$("token").value.trim();
  const stop = "the emergency stop is latched (reset it first)";
  return {
    teleop: latched ? stop : scanRunning ? "an autonomous scan is running (abort it to steer by hand)"
      : s.mode === "autonomous" ? "the console is in autonomous mode (Start recording or Set mode: teleop)" : null,
    save: rec ? null : "nothing is being recorded", discard: rec ? null : "nothing is being recorded",
    reset: latched ? null : "the emergency stop is not latched",
    start_scan: !token ? "enter the console token first" : latched ? stop : scanRunning ? "a scan is running"
      : rec ? "an episode is being recorded (save or discard it)" : null,
    abort: scanRunning ? null : "no scan is running",
    start_recording: !token ? "enter the console token first" : latched ? stop : scanRunning ? "a scan is running"
      : rec ? "already recording" : null,
    take: !token ? "enter the console token first" : null,
    mode: latched ? stop : scanRunning ? "a scan is running" : null,
  };
}
function setDisabled(el, why) { el.disabled = !!why; el.title = why ? "disabled: " + why : (el.dataset.title || ""); }
function showDisabled(s) {
  const w = reasons(s);
  document.querySelectorAll(".pad button").forEach((b) => setDisabled(b, w.teleop));
  setDisabled($("stop-stage"), w.teleop);
  setDisabled($("rec-save"), w.save); setDisabled($("rec-discard"), w.discard);
  setDisabled($("reset-estop"), w.reset); setDisabled($("start-scan"), w.start_scan);
  setDisabled($("abort-scan"), w.abort); setDisabled($("rec-start"), w.start_recording);
  setDisabled($("take"), w.take); setDisabled($("set-mode"), w.mode);
  $("why-teleop").textContent = w.teleop ? "Teleop pad disabled: " + w.teleop + "." : "";
  $("why-scan").textContent = [w.start_scan && "Start scan: " + w.start_scan, w.abort && "Abort: " + w.abort].filter(Boolean).join(" · ");
  $("why-rec").textContent = [w.start_recording && "Start recording: " + w.start_recording, w.save && "Save / Discard: " + w.save].filter(Boolean).join(" · ");
  $("why-control").textContent = [w.take && "Take control: " + w.take, w.reset && "Reset e-stop: " + w.reset,
                                   w.mode && "Set mode: " + w.mode].filter(Boolean).join(" · ");
}
$("token").addEventListener("input", () => { if (lastState) showDisabled(lastState); });

// --- live force plot: normal and total force, the limit line, colour as it nears the limit ---
const forceHist = [];
function forceLevel(f, safe) { const r = f / (safe || 1); return r >= 0.9 ? "over" : r >= 0.7 ? "near" : "ok"; }
const LEVEL_COLOR = {ok: "#22c55e", near: "#f59e0b", over: "#ef4444"};
function pushForce(s) {
  const rob = s.robot || {}, t = s.sim_time_s;
  if (forceHist.length && t < forceHist[forceHist.length - 1].t) forceHist.length = 0;  // a new episode
  if (forceHist.length && t === forceHist[forceHist.length - 1].t) return;
  forceHist.push({t, n: rob.contact_force_n, tot: rob.total_force_n ?? rob.contact_force_n, safe: rob.safe_force_n});
  while (forceHist.length && t - forceHist[0].t > 10) forceHist.shift();
}
function drawForce() {
  const c = $("force-plot"), g = c.getContext("2d"), W = c.width, H = c.height, L = 34, B = 18;
  g.clearRect(0, 0, W, H);
  const last = forceHist[forceHist.length - 1];
  const safe = last ? last.safe : 10;
  const top = Math.max(safe * 1.3, ...forceHist.map((p) => Math.max(p.n, p.tot)));
  const x = (t) => L + (W - L - 6) * (1 - ((last ? last.t : 0) - t) / 10);
  const y = (f) => H - B - (H - B - 6) * Math.max(0, f) / top;
  g.font = "11px system-ui"; g.fillStyle = "#9ca3af"; g.strokeStyle = "#1f2937"; g.lineWidth = 1;
  for (let f = 0; f <= top; f += top > 20 ? 5 : 2) { g.beginPath(); g.moveTo(L, y(f)); g.lineTo(W - 6, y(f)); g.stroke(); g.fillText(f + " N", 2, y(f) + 4); }
  for (let s = 0; s <= 10; s += 2) g.fillText(`-${10 - s} s`, x((last ? last.t : 0) - 10 + s) - 10, H - 4);
  g.setLineDash([6, 4]); g.strokeStyle = "#f97316"; g.beginPath(); g.moveTo(L, y(safe)); g.lineTo(W - 6, y(safe)); g.stroke(); g.setLineDash([]);
  g.fillStyle = "#f97316"; g.fillText(`limit ${safe} N`, W - 70, y(safe) - 4);
  g.lineWidth = 1.5; g.strokeStyle = "#60a5fa"; g.beginPath();
  forceHist.forEach((p, i) => (i ? g.lineTo(x(p.t), y(p.tot)) : g.moveTo(x(p.t), y(p.tot)))); g.stroke();
  g.lineWidth = 2.5;
  for (let i = 1; i < forceHist.length; i++) {  // the normal force, coloured by how near the limit it is
    const a = forceHist[i - 1], b = forceHist[i];
    g.strokeStyle = LEVEL_COLOR[forceLevel(b.n, safe)]; g.beginPath(); g.moveTo(x(a.t), y(a.n)); g.lineTo(x(b.t), y(b.n)); g.stroke();
  }
  $("force-legend").innerHTML = last ? `<span class="force-${forceLevel(Math.max(last.n, last.tot), safe)}">normal ${last.n.toFixed(2)} N</span> · <span style="color:#3b82f6">total ${last.tot.toFixed(2)} N</span> · <span style="color:#f97316">limit</span>` : "";
}
setInterval(drawForce, 100);

// --- tabs: the replay of saved episodes and the scripted trials (a researcher's tool) have their own ---
// (The header with the EMERGENCY STOP and the live banner stay on every tab; the lease heartbeat
// goes on whichever is shown.)
function showTab(name) {
  for (const o of document.querySelectorAll(".tabs .tab")) o.classList.toggle("on", o.dataset.tab === name);
  for (const m of ["operate", "replay", "research"]) $(m).classList.toggle("hidden", m !== name);
  replay.shown(name === "replay");
  if (name === "replay") refreshRecordings();
}
for (const b of document.querySelectorAll(".tabs .tab")) b.addEventListener("click", () => showTab(b.dataset.tab));

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  ws = new WebSocket(`${proto}//${location.host}/api/ws`);
  ws.onopen = () => { $("conn").textContent = "live"; $("conn").className = "pill on"; };
  ws.onclose = () => { $("conn").textContent = "disconnected"; $("conn").className = "pill off"; setTimeout(connect, 1000); };
  ws.onmessage = (m) => {
    const d = JSON.parse(m.data);
    if (d.type === "state") render(d);
    else if (d.type === "error" && /lease/.test(d.detail)) { lease = null; store.removeItem("ultrahit.lease"); toast(d.detail, true); }
  };
}

// Live ultrasound: binary JPEG frames over /api/ws/frames, shown as they arrive.
let liveFrames = 0;
let fws = null;
function connectFrames() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const labels = $("vessel-labels").checked ? "true" : "false";
  fws = new WebSocket(`${proto}//${location.host}/api/ws/frames?annotated=true&labels=${labels}`);
  const mine = fws;
  fws.binaryType = "blob";
  let url = null;
  fws.onmessage = (m) => {
    const next = URL.createObjectURL(m.data);
    $("live").src = next;
    if (url) URL.revokeObjectURL(url);
    url = next;
    liveFrames++;
  };
  fws.onclose = () => { if (fws === mine) setTimeout(connectFrames, 1000); };
}
$("vessel-labels").addEventListener("change", () => { const old = fws; fws = null; if (old) old.close(); connectFrames(); });
setInterval(() => { $("live-fps").textContent = liveFrames ? `${liveFrames} frames/s` : "no frames"; liveFrames = 0; }, 1000);

async function init() {
  try {
    const cfg = await api("GET", "/api/config", undefined, {quiet: true});
    if (cfg.viser_port) $("viser-link").href = `${location.protocol}//${cfg.viser_host || location.hostname}:${cfg.viser_port}/`;
    else $("viser-link").textContent = "3-D console disabled";
    const [pol, subj, acts] = await Promise.all([api("GET", "/api/policies"), api("GET", "/api/subjects"), api("GET", "/api/actions")]);
    const opts = Object.entries(pol.policies).map(([k, v]) => `<option value="${esc(k)}" title="${esc(v)}">${esc(k)}</option>`).join("");
    $("policy").innerHTML = opts; $("trial-policy").innerHTML = opts;
    // Default: the console's autonomous policy (ultrahit when its model loaded, else expert).
    const dflt = (pol.default || {}).policy;
    if (dflt && pol.policies[dflt]) { $("policy").value = dflt; } else if (pol.policies["expert"]) { $("policy").value = "expert"; }
    if (pol.policies["rule-based"]) { $("trial-policy").value = "rule-based"; }
    subjectsBySplit = {standard: subj.standard, ...subj.splits};
    fillSubjects();
    buildPad(acts.actions);
  } catch (e) { toast("could not load the console configuration: " + e.message, true); }
  connect();
  connectFrames();
  refreshRecordings(); refreshTrials();
  setInterval(refreshRecordings, 3000);
  setInterval(refreshTrials, 2000);
}
init();
