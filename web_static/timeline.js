// UltraHiT operator page: the decision timeline and the end-of-scan report. Plain JS, no build step.
// console.js calls uhTimeline.update(state) with each state message. When the scan's decision count
// grows, the decisions not seen yet come from GET /api/scans/{id}/timeline?since=N (at most one
// request per decision, ~1.5 Hz); the canvas is redrawn only when they arrive. Once the scan has
// ended, GET /api/scans/{id}/report is asked (once a second) until its report is written, then
// linked. Colours are those of the report's timeline.png (server/report_figures.py).
"use strict";
(() => {
  const el = (id) => document.getElementById(id);
  const esc = (s) => String(s ?? "").replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
  const AXIS_COLORS = {x: "#3b82f6", y: "#22c55e", z: "#eab308", roll: "#ec4899", pitch: "#a855f7", yaw: "#14b8a6"};
  const C = {stop: "#ef4444", gate: "#f59e0b", routine: "#9ca3af", halt: "#f8fafc", s1: "#4ade80", s2: "#38bdf8",
             shade: "rgba(96,165,250,0.14)", grid: "#1f2937", text: "#9ca3af"};
  const NOTES = {force_guard: ["#d946ef", "force guard"], loop_escape: ["#06b6d4", "loop escape"],
                 revisit: ["#f97316", "revisit"], settle: ["#94a3b8", "settle"]};
  const STEP_S = 0.667;  // the decision period: the width of a decision's bar
  let scanId = null, rows = [], meta = null, fetching = false, report = null, lastReportAsk = 0;

  // One line saying how a scan ended, naming the failure class when it failed (as the server's
  // server.scan_report.outcome_line says it).
  function outcome(sc) {
    const r = sc.result;
    if (sc.state === "running") return "running";
    if (!r) return `${sc.state}: ${sc.error || "no result"}`;
    const tail = `${r.scan_time_s.toFixed(1)} s, ${r.corrections} corrections`, pass = r.pass_ica ? "yes" : "no";
    if (r.final_ica) return `SUCCESS: Final-ICA, ${tail}`;
    if (r.failure_class) return `FAILED, failure class: ${r.failure_class} (Pass-ICA ${pass}, ${tail})`;
    return `INTERRUPTED: ${r.failure || r.ended_by} (Pass-ICA ${pass}, ${tail})`;
  }

  async function getJson(path) {
    const res = await fetch(path);
    if (!res.ok) throw new Error(res.status + " " + path);
    return res.json();
  }

  async function fetchMore(id) {
    fetching = true;
    try {
      const d = await getJson(`/api/scans/${encodeURIComponent(id)}/timeline?since=${rows.length}`);
      if (id !== scanId || d.since !== rows.length) return;  // another scan began meanwhile
      meta = d; rows = rows.concat(d.decisions);
      draw();
    } catch (e) { /* the next state message asks again */ } finally { fetching = false; }
  }

  async function askReport(id) {
    lastReportAsk = Date.now();
    try {
      const d = await getJson(`/api/scans/${encodeURIComponent(id)}/report`);
      if (id === scanId) { report = d; showReport(); }
    } catch (e) { /* asked again in a second */ }
  }

  function showReport() {
    const box = el("scan-report");
    if (!report || report.state === "running" || report.state === "none") { box.innerHTML = ""; return; }
    if (report.state === "writing") { box.textContent = "Writing the scan report…"; return; }
    if (report.state === "failed") { box.textContent = "The scan report could not be written: " + (report.error || ""); return; }
    const L = report.links;
    box.innerHTML = `Scan report: <a href="${L.report_png}" target="_blank" id="report-png">report (PNG)</a> · ` +
      `<a href="${L.timeline_png}" target="_blank" id="timeline-png">timeline (PNG)</a> · ` +
      `<a href="${L.timeline}" target="_blank" id="timeline-json">timeline (JSON)</a> · ` +
      `<a href="${L.report}" target="_blank" id="report-json">metrics (JSON)</a>` +
      ` <span class="hint">saved in <code>${esc(report.folder)}</code></span>`;
  }

  function update(s) {
    const sc = s.scan;
    if (!sc) return;
    if (sc.scan_id !== scanId) {  // a new scan: start over
      scanId = sc.scan_id; rows = []; meta = null; report = null; showReport(); draw();
    }
    if (sc.decisions > rows.length && !fetching) fetchMore(scanId);
    const done = sc.state !== "running";
    if (done && sc.decisions <= rows.length && (!report || report.state === "running" || report.state === "writing")
        && Date.now() - lastReportAsk > 1000) askReport(scanId);
  }

  // --- the plot --------------------------------------------------------------------------------
  const G = {L: 40, R: 8, T: 16, P: 138};  // margins and the probability panel's height (canvas px)
  function geometry(c) {
    const span = Math.max(10, ...rows.map((r) => (r.t ?? r.i * STEP_S) + STEP_S));
    const W = c.width, x = (t) => G.L + (W - G.L - G.R) * t / span;
    return {span, x, y: (p) => G.T + G.P * (1 - Math.max(0, Math.min(1, p))), dx: (W - G.L - G.R) * STEP_S / span,
            lane: G.T + G.P + 10, notes: G.T + G.P + 32};
  }
  const tOf = (r) => r.t ?? r.i * STEP_S;

  function line(g, geo, get, color, width, dash) {
    g.strokeStyle = color; g.lineWidth = width; g.setLineDash(dash || []); g.beginPath();
    let on = false;
    for (const r of rows) {
      const v = get(r);
      if (v === null || v === undefined) { on = false; continue; }  // not evaluated: a gap
      const px = geo.x(tOf(r) + STEP_S / 2), py = geo.y(v);
      if (on) g.lineTo(px, py); else g.moveTo(px, py);
      on = true;
    }
    g.stroke(); g.setLineDash([]);
  }

  function draw() {
    const c = el("timeline-plot");
    if (!c) return;
    const g = c.getContext("2d"), W = c.width, H = c.height, geo = geometry(c);
    g.clearRect(0, 0, W, H);
    g.font = "11px system-ui"; g.lineWidth = 1;
    for (const r of rows) if (r.stage === 2) { g.fillStyle = C.shade; g.fillRect(geo.x(tOf(r)), G.T, Math.max(1, geo.dx), H - G.T - 16); }
    for (let p = 0; p <= 1.001; p += 0.25) {
      g.strokeStyle = C.grid; g.beginPath(); g.moveTo(G.L, geo.y(p)); g.lineTo(W - G.R, geo.y(p)); g.stroke();
      g.fillStyle = C.text; g.fillText(Math.round(100 * p) + "%", 2, geo.y(p) + 4);
    }
    const tick = geo.span > 120 ? 30 : geo.span > 40 ? 10 : 2;
    for (let t = 0; t <= geo.span; t += tick) g.fillText(t + " s", geo.x(t) - 8, H - 3);
    g.fillText("action", 2, geo.lane + 10); g.fillText("notes", 2, geo.notes + 8);
    const s2 = rows.find((r) => r.stage === 2);
    g.fillStyle = C.text; g.fillText(rows.length ? "stage 1" : "no decisions yet", G.L + 2, 11);
    if (s2) g.fillText("stage 2", geo.x(tOf(s2)) + 2, 11);
    if (el("timeline-scores") && el("timeline-scores").checked) {
      line(g, geo, (r) => (r.scores || {}).stage1, C.s1, 1, [2, 3]);
      line(g, geo, (r) => (r.scores || {}).stage2, C.s2, 1, [2, 3]);
    }
    line(g, geo, (r) => r.stop_threshold, C.stop, 1, [6, 4]);
    line(g, geo, (r) => r.gate_prob, C.gate, 1.5);
    line(g, geo, (r) => r.stop_prob, C.stop, 2);
    for (const r of rows) {  // the action lane: routine grey, corrective by axis, a stop as a triangle
      const x0 = geo.x(tOf(r)), w = Math.max(2, geo.dx - 1);
      if (r.kind === "stop") {
        g.fillStyle = C.halt; g.beginPath(); g.moveTo(x0, geo.lane); g.lineTo(x0 + 8, geo.lane); g.lineTo(x0 + 4, geo.lane + 12); g.fill();
      } else {
        g.fillStyle = r.kind === "routine" ? C.routine : (AXIS_COLORS[r.axis] || C.routine);
        g.fillRect(x0, geo.lane + (r.kind === "routine" ? 4 : 0), w, r.kind === "routine" ? 6 : 14);
      }
      (r.notes || []).forEach((n, k) => {
        const col = (NOTES[n] || ["#fff"])[0];
        g.fillStyle = col; g.beginPath(); g.arc(x0 + w / 2, geo.notes + 4 + 5 * k, 3, 0, 2 * Math.PI); g.fill();
      });
    }
    const hint = el("timeline-kind");
    if (hint && meta) hint.textContent = `${rows.length} decisions · ${meta.policy}` + (meta.learned ? "" : " (reports no probabilities)");
  }

  function legend() {
    const sw = (col, text, dash) => `<span class="tl-key"><span class="tl-sw${dash ? " dash" : ""}" style="border-color:${col};background:${dash ? "transparent" : col}"></span>${esc(text)}</span>`;
    el("timeline-legend").innerHTML = [sw(C.stop, "P(stop)"), sw(C.stop, "stop threshold", true), sw(C.gate, "P(corrective)"),
      sw(C.routine, "routine"), ...Object.entries(AXIS_COLORS).map(([a, col]) => sw(col, "corrective " + a)), sw(C.halt, "stop"),
      ...Object.values(NOTES).map(([col, text]) => sw(col, text)), sw(C.s1, "stage-1 score (sim only)", true),
      sw(C.s2, "stage-2 score (sim only)", true), sw("rgba(96,165,250,0.5)", "stage 2")].join(" ");
  }

  function hover(ev) {
    const c = el("timeline-plot"), box = el("timeline-hover");
    if (!rows.length) { box.textContent = ""; return; }
    const rect = c.getBoundingClientRect(), px = (ev.clientX - rect.left) * c.width / rect.width, geo = geometry(c);
    let best = rows[0];
    for (const r of rows) if (Math.abs(geo.x(tOf(r) + STEP_S / 2) - px) < Math.abs(geo.x(tOf(best) + STEP_S / 2) - px)) best = r;
    const pc = (p) => (p === null || p === undefined) ? "—" : (100 * p).toFixed(1) + "%";
    const sc = best.scores ? ` · view scores (sim only) ${pc(best.scores.stage1)} / ${pc(best.scores.stage2)}` : "";
    box.textContent = `#${best.i} · ${tOf(best).toFixed(1)} s · stage ${best.stage} · ${best.action} (${best.kind}` +
      (best.axis && best.kind === "corrective" ? `, ${best.axis}` : "") + `) · P(stop) ${pc(best.stop_prob)}` +
      (best.stop_threshold !== null && best.stop_threshold !== undefined ? ` / ${pc(best.stop_threshold)}` : "") +
      ` · P(corrective) ${pc(best.gate_prob)}` + (best.note ? ` · ${best.note}` : "") + sc;
  }

  window.addEventListener("DOMContentLoaded", () => {
    legend(); draw();
    el("timeline-plot").addEventListener("mousemove", hover);
    el("timeline-scores").addEventListener("change", draw);
  });
  window.uhTimeline = {update, outcome, rows: () => rows, report: () => report};
})();
