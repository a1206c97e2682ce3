// UltraHiT operator page: replay a saved episode of the console's dataset. Plain JS, no build step.
// Everything shown comes from the REST replay routes, which read the dataset through the project's
// DatasetReader: GET /api/recordings (the list; console.js polls it and hands it to list()),
// GET /api/recordings/{episode} (length, rate, the steps' actions and labels: the strip) and
// GET /api/recordings/{episode}/frames/{frame} (the stored PNG as base64, shown as a data: URL,
// byte for byte; the action, labels, force and probe pose of that step).
// The replay only reads: plain GETs without the token or the lease, so it can neither move the
// robot nor take control; the header's EMERGENCY STOP and the live banner stay as they are.
// One frame request at a time: a slider dragged faster than frames arrive shows the latest one
// asked for; playback asks for the next frame only once the last one is shown.
"use strict";
(() => {
  const el = (id) => document.getElementById(id);
  const esc = (s) => String(s ?? "").replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
  const num = (v, d = 2) => (v === null || v === undefined || !Number.isFinite(Number(v))) ? "n/a" : Number(v).toFixed(d);
  const STRIP = {routine: "#9ca3af", corrective: "#f59e0b", stop: "#ef4444", stage2: "rgba(56,189,248,0.35)", cursor: "#111827"};
  const SHOWN_LABELS = new Set(["stage", "gate", "stop", "action", "distances", "view_scores"]);

  let rows = [];          // GET /api/recordings' episodes, newest first
  let listedKey = null;   // what the select was last built from
  let dataset = "";
  let ep = null;          // the open episode: {index, length, fps, steps, meta}
  let index = null;       // the frame shown (null: none)
  let want = null;        // the frame asked for
  let frame = null;       // the frame's JSON as shown (null: none, or its load failed)
  let loading = false;
  let playing = false, timer = null;
  let seq = 0;            // bumped by every open(): answers for an earlier episode are dropped
  let chosen = false;     // an episode was opened (by hand or automatically): no more auto-open
  let visible = false;    // the Replay tab is shown
  let actionNames = null; // index -> name, for the expert's label.action
  let framesShown = 0;    // frames drawn since the page loaded (tests: playback really played)

  async function getJson(path) {
    let res;
    try { res = await fetch(path, {cache: "no-store"}); } catch (e) { throw new Error("console unreachable: " + e.message); }
    let data = null;
    try { data = await res.json(); } catch (e) { data = null; }
    if (!res.ok) throw new Error((data && data.detail) ? data.detail : `${res.status} ${res.statusText}`);
    return data;
  }

  function message(text, kind) {
    const m = el("rp-msg");
    m.textContent = text || "";
    m.className = "msg" + (kind ? " rp-" + kind : "");
  }

  function episodeLabel(r) {
    const subject = r.subject_id === "standard-X" ? "standard" : r.subject_id;
    return `#${r.episode_index} · ${subject} · ${r.start_condition} · ${r.length} frames · ` +
      `${r.success ? "success" : "failure"}` + (r.operator ? ` · ${r.operator}` : "") +
      (r.notes ? ` · ${String(r.notes).slice(0, 40)}` : "") + (r.recorded_at ? ` · ${String(r.recorded_at).slice(0, 16).replace("T", " ")}` : "");
  }

  function fillSelect() {
    const sel = el("rp-episode");
    if (!rows.length) {
      sel.innerHTML = `<option value="">(no saved episode yet)</option>`;
      sel.disabled = true;
      return;
    }
    const have = ep && rows.some((r) => r.episode_index === ep.index);
    sel.innerHTML = (have ? "" : `<option value="">choose an episode…</option>`) +
      rows.map((r) => `<option value="${r.episode_index}">${esc(episodeLabel(r))}</option>`).join("");
    sel.value = have ? String(ep.index) : "";
    sel.disabled = false;
  }

  // The list of saved episodes (the answer of GET /api/recordings, from console.js).
  function list(d) {
    dataset = d.dataset || "";
    el("rp-dataset").textContent = dataset ? "· " + dataset : "";
    const next = (d.episodes || []).slice().reverse();
    const key = JSON.stringify(next.map((r) => [r.episode_index, r.length, r.success, r.notes, r.recorded_at]));
    if (key === listedKey) return;
    listedKey = key; rows = next;
    fillSelect();
    if (!rows.length && !ep && !loading) {
      message(`No saved episodes yet in ${dataset || "the console's dataset"}: record one (Start recording, then ` +
              `Save episode) or start a scan with "record" ticked.`, "info");
    }
    autoOpen();
  }

  function listFailed(text) {
    if (!rows.length && !ep) message("The list of saved episodes could not be loaded: " + text, "err");
  }

  function autoOpen() {  // the newest episode, once, when the tab is shown and nothing was chosen
    if (visible && !chosen && rows.length) open(rows[0].episode_index);
  }

  function clearFrame() {
    frame = null;
    el("rp-image").removeAttribute("src");
    delete el("rp-image").dataset.frame;
    for (const id of ["rp-step", "rp-stage", "rp-action", "rp-gate", "rp-stop", "rp-expert", "rp-force", "rp-pose",
                      "rp-dist", "rp-scores", "rp-more"]) el(id).textContent = "—";
  }

  function setControls() {
    const has = !!ep && ep.length > 0;
    el("rp-back").disabled = !has; el("rp-fwd").disabled = !has;
    el("rp-play").disabled = !has || playing; el("rp-pause").disabled = !has || !playing;
    el("rp-slider").disabled = !has;
  }

  async function names() {
    if (actionNames) return actionNames;
    try {
      const d = await getJson("/api/actions");
      actionNames = Object.fromEntries(d.actions.map((a) => [a.index, a.name]));
    } catch (e) { return {}; }
    return actionNames;
  }

  async function open(episodeIndex, at = 0) {
    pause();
    chosen = true;
    const mine = ++seq;
    ep = null; index = null; want = null;
    clearFrame(); drawStrip(); setControls();
    fillSelect();
    el("rp-episode").value = String(episodeIndex);
    message(`Loading episode ${episodeIndex}…`);
    let d;
    try {
      [d] = await Promise.all([getJson(`/api/recordings/${encodeURIComponent(episodeIndex)}`), names()]);
    } catch (e) {
      if (mine !== seq) return;
      fillSelect();
      message(`Episode ${episodeIndex} could not be loaded: ${e.message}`, "err");
      return;
    }
    if (mine !== seq) return;
    ep = {index: d.episode_index, length: d.length, fps: d.fps || 1.5, steps: d.steps || {}, meta: d};
    fillSelect();
    const s = el("rp-slider");
    s.max = String(Math.max(0, ep.length - 1)); s.value = "0";
    setControls(); drawStrip();
    if (!ep.length) { message(`Episode ${ep.index} has no frames.`, "err"); return; }
    const subject = d.subject_id === "standard-X" ? "standard" : d.subject_id;
    message(`Episode #${ep.index}: ${subject}, ${d.start_condition} start, ${ep.length} step${ep.length === 1 ? "" : "s"} at ` +
            `${num(ep.fps, 2)} decisions/s, ${d.success ? "success" : "failure"}` +
            (d.operator ? `, operator ${d.operator}` : "") + ".");
    go(at);
  }

  // Show frame j of the open episode (clamped); the request goes out once the one in flight is back.
  function go(j) {
    if (!ep || !ep.length) return;
    want = Math.min(Math.max(0, Math.round(j)), ep.length - 1);
    el("rp-slider").value = String(want);
    drawStrip();
    if (!loading) pump();
  }

  async function pump() {
    loading = true;
    try {
      while (ep && want !== null && want !== index) {
        const mine = seq, e = ep.index, j = want;
        let fr;
        try {
          fr = await getJson(`/api/recordings/${e}/frames/${j}`);
        } catch (err) {
          if (mine !== seq) continue;
          pause(); clearFrame();
          index = null;  // (asked again when a frame is chosen: want stays j until then)
          message(`Frame ${j} of episode ${e} could not be loaded: ${err.message}`, "err");
          break;
        }
        if (mine !== seq) continue;
        const url = "data:image/png;base64," + fr.image.png_base64;
        const img = new Image();
        img.src = url;
        try { await img.decode(); } catch (err) { /* shown below anyway: the browser says why */ }
        if (mine !== seq) continue;
        show(fr, url);
        index = j;
        if (playing && want === index) {
          if (index >= ep.length - 1) { pause(); endMessage(); } else schedule();
        }
      }
    } finally { loading = false; drawStrip(); }
  }

  function show(fr, url) {
    frame = fr; framesShown++;
    const im = el("rp-image");
    im.src = url;
    im.dataset.frame = `${fr.episode_index}/${fr.frame_index}`;
    const a = fr.action, L = fr.labels || {};
    const kind = a.stop ? "ends the stage" : a.routine ? "routine" : "corrective";
    el("rp-step").textContent = `${fr.frame_index + 1} / ${fr.length} · frame ${fr.frame_index} · t = ${num(fr.timestamp)} s`;
    el("rp-stage").textContent = L.stage === 1 ? "1 — transverse, to the bifurcation" : L.stage === 2 ? "2 — longitudinal ICA" : String(L.stage ?? "—");
    el("rp-action").innerHTML = `<b>${esc(a.name)}</b> — ${kind}`;
    el("rp-gate").textContent = L.gate === null || L.gate === undefined ? "n/a" : `${L.gate} (${L.gate ? "corrective" : "routine or stop"})`;
    el("rp-stop").textContent = L.stop === null || L.stop === undefined ? "n/a" : `${L.stop}` + (L.stop ? " (the stage ends here)" : "");
    if (!("action" in L)) {
      el("rp-expert").innerHTML = `<span class="hint">not recorded in this dataset (a demonstration: the executed action is the label)</span>`;
    } else if (L.action === null) {
      el("rp-expert").textContent = "n/a";
    } else {
      const n = L.action === -1 ? "stop" : ((actionNames || {})[L.action] ?? `action ${L.action}`);
      el("rp-expert").innerHTML = `<b>${esc(n)}</b> ` + (L.action === a.index ? "(as executed)" : `<span class="no">(executed: ${esc(a.name)})</span>`);
    }
    const ft = fr.force_torque || [];
    const f = ft.slice(0, 3), t = ft.slice(3, 6);
    const mag = f.every((v) => v !== null) ? Math.hypot(...f) : null;
    el("rp-force").textContent = `|f| ${num(mag)} N · f (${f.map((v) => num(v)).join(", ")}) N · τ (${t.map((v) => num(v, 3)).join(", ")}) N m`;
    const p = fr.pose || {}, pos = p.position_m || [], q = p.wxyz || [];
    el("rp-pose").textContent = `x ${num(1000 * pos[0], 1)} · y ${num(1000 * pos[1], 1)} · z ${num(1000 * pos[2], 1)} mm · ` +
      `wxyz (${q.map((v) => num(v, 4)).join(", ")})`;
    const vec = (o) => (o && typeof o === "object") ? Object.entries(o).map(([k, v]) => `${esc(k)} ${num(v)}`).join(" · ") : "n/a";
    el("rp-dist").innerHTML = "distances" in L ? vec(L.distances) : `<span class="hint">not recorded</span>`;
    el("rp-scores").innerHTML = "view_scores" in L ? vec(L.view_scores) : `<span class="hint">not recorded</span>`;
    const more = Object.keys(L).filter((k) => !SHOWN_LABELS.has(k));
    el("rp-more").innerHTML = more.length ? more.map((k) => {
      const v = L[k];
      if (v && typeof v === "object") {
        const n = Object.keys(v).length;
        return `<details><summary>${esc(k)} (${n} values)</summary>${vec(v)}</details>`;
      }
      return `<div>${esc(k)} ${num(v, 3)}</div>`;
    }).join("") : "—";
  }

  function endMessage() {
    message(`End of episode ${ep.index}: step ${ep.length} / ${ep.length} is its last` +
            (frame && frame.action.stop ? " (a stop)" : "") + ". Play starts it again.", "end");
  }

  function interval() {
    const speed = parseFloat(el("rp-speed").value) || 1;
    return 1000 / Math.max(1e-3, (ep ? ep.fps : 1.5) * speed);
  }
  function schedule() { clearTimeout(timer); timer = playing ? setTimeout(tick, interval()) : null; }
  function tick() {
    timer = null;
    if (!playing || !ep) return;
    if (loading) return;  // pump() schedules the next one once this frame is shown
    if (index === null || index >= ep.length - 1) { pause(); endMessage(); return; }
    go(index + 1);
  }

  function play() {
    if (!ep || !ep.length) return;
    playing = true; setControls();
    message("Playing…");
    if (index === null || index >= ep.length - 1) go(0);  // (again) from the start
    else if (!loading) schedule();
  }
  function pause() {
    playing = false; clearTimeout(timer); timer = null;
    setControls();
    if (el("rp-msg").textContent === "Playing…") message("Paused.");
  }
  function step(by) {
    if (!ep || !ep.length) return;
    pause();
    const from = want ?? index ?? 0, to = from + by;
    if (to > ep.length - 1) { endMessage(); return; }
    if (to < 0) { message(`Step 1 / ${ep.length} is the episode's first.`, "end"); return; }
    message("");
    go(to);
  }

  // --- the step strip: a cell per step (grey routine, orange corrective, red stop; stage 2 shaded) ---
  function drawStrip() {
    const c = el("rp-strip"), g = c.getContext("2d"), W = c.width, H = c.height;
    g.clearRect(0, 0, W, H);
    if (!ep || !ep.length) return;
    const n = ep.length, w = W / n, s = ep.steps;
    for (let i = 0; i < n; i++) {
      const x = i * w;
      if ((s.stage || [])[i] === 2) { g.fillStyle = STRIP.stage2; g.fillRect(x, 0, w, H); }
      const stop = (s.action_name || [])[i] === "stop", corr = (s.gate || [])[i] === 1;
      g.fillStyle = stop ? STRIP.stop : corr ? STRIP.corrective : STRIP.routine;
      g.fillRect(x + Math.min(1, w * 0.1), 3, Math.max(1, w - Math.min(2, w * 0.2)), H - 6);
    }
    const at = want ?? index;
    if (at !== null && at !== undefined) {
      g.strokeStyle = STRIP.cursor; g.lineWidth = 2;
      g.strokeRect(at * w + 1, 1, Math.max(2, w - 2), H - 2);
    }
  }

  // --- wiring -----------------------------------------------------------------------------------------
  el("rp-episode").addEventListener("change", () => { const v = el("rp-episode").value; if (v !== "") open(parseInt(v, 10)); });
  el("rp-back").addEventListener("click", () => step(-1));
  el("rp-fwd").addEventListener("click", () => step(1));
  el("rp-play").addEventListener("click", play);
  el("rp-pause").addEventListener("click", pause);
  el("rp-slider").addEventListener("input", () => { pause(); message(""); go(parseInt(el("rp-slider").value, 10)); });
  el("rp-speed").addEventListener("change", () => { if (playing && !loading) schedule(); });
  el("rp-strip").addEventListener("click", (ev) => {
    if (!ep || !ep.length) return;
    const r = el("rp-strip").getBoundingClientRect();
    pause(); message("");
    go(Math.floor((ev.clientX - r.left) / r.width * ep.length));
  });
  fillSelect(); setControls();

  window.uhReplay = {
    list, listFailed, open,
    // The Replay tab shown (true) or left (false: playback pauses).
    shown(on) { visible = on; if (!on) pause(); else autoOpen(); },
    isShown: () => visible,
    // A key pressed while the tab is shown (console.js: after the e-stop keys). Teleop keys do
    // nothing here; ← / → step, unless the slider or a list has the focus (they take the arrows).
    key(ev) {
      const a = document.activeElement;
      if (a && (a.id === "rp-slider" || a.tagName === "SELECT")) return;
      if (ev.key === "ArrowRight") { ev.preventDefault(); step(1); }
      else if (ev.key === "ArrowLeft") { ev.preventDefault(); step(-1); }
    },
    // For tests and the curious: where the replay stands.
    state: () => ({episode: ep ? ep.index : null, length: ep ? ep.length : 0, index, want, loading, playing,
                   frame: frame ? frame.frame_index : null, framesShown}),
  };
})();
