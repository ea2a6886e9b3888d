// prefekf annotate: the page. Talks only to the JSON API of the same server (no CDN).
(() => {
  "use strict";
  const boot = JSON.parse(document.getElementById("boot").textContent);
  const who = boot.annotator;
  const $ = (id) => document.getElementById(id);
  const answerButtons = Array.from(document.querySelectorAll("button[data-answer]"));
  let current = null;      // the query on screen
  let busy = false;        // an answer or undo is in flight
  let speed = 1;
  let player = null;       // the pair player of the current query
  let stopped = false;

  function newId() {
    const b = new Uint8Array(16);
    crypto.getRandomValues(b);
    b[6] = (b[6] & 0x0f) | 0x40; b[8] = (b[8] & 0x3f) | 0x80;
    const h = Array.from(b, (x) => x.toString(16).padStart(2, "0")).join("");
    return `${h.slice(0, 8)}-${h.slice(8, 12)}-${h.slice(12, 16)}-${h.slice(16, 20)}-${h.slice(20)}`;
  }

  function status(text) { $("status").textContent = text || ""; }

  async function api(method, path, body) {
    const opts = { method, headers: {}, credentials: "same-origin" };
    if (body !== undefined) { opts.headers["Content-Type"] = "application/json"; opts.body = JSON.stringify(body); }
    for (let attempt = 0; ; attempt++) {
      let r;
      try { r = await fetch(path, opts); } catch (e) {
        if (attempt < 5) { status("connection lost; retrying…"); await sleep(1000); continue; }
        throw e;
      }
      if (r.status === 503 && attempt < 30) { await sleep(500); continue; }
      const data = await r.json().catch(() => ({}));
      if (r.status === 401) { stopped = true; status(data.detail || "access token required"); throw new Error("401"); }
      if (!r.ok) { const err = new Error(data.detail ? JSON.stringify(data.detail) : r.statusText); err.status = r.status; throw err; }
      status("");
      return data;
    }
  }
  const sleep = (ms) => new Promise((res) => setTimeout(res, ms));
  const q = (params) => "?" + new URLSearchParams(params).toString();

  // ---- players: two segments that start together, loop together, share one speed
  class VideoPair {
    constructor(urls) {
      this.els = ["left", "right"].map((side) => {
        const v = document.createElement("video");
        v.muted = true; v.playsInline = true; v.preload = "auto"; v.disablePictureInPicture = true;
        v.setAttribute("muted", ""); v.setAttribute("playsinline", "");
        v.setAttribute("data-testid", `segment-${side}`);
        v.addEventListener("ended", () => this.onEnded());
        v.addEventListener("error", () => this.retry(v, urls[side]));
        v.src = urls[side];
        return v;
      });
      this.ready = Promise.all(this.els.map((v) => new Promise((res) => {
        if (v.readyState >= 3) res(); else v.addEventListener("canplay", res, { once: true });
      })));
      this.ready.then(() => this.restart());
    }
    retry(v, url) { if (!this.closed) setTimeout(() => { v.src = url + (url.includes("?") ? "&" : "?") + "r=" + Date.now(); }, 800); }
    mount(left, right) { left.replaceChildren(this.els[0]); right.replaceChildren(this.els[1]); }
    onEnded() { if (this.els.every((v) => v.ended)) this.restart(); }
    restart() {
      if (this.closed) return;
      for (const v of this.els) { v.pause(); v.currentTime = 0; v.playbackRate = speed; }
      for (const v of this.els) v.play().catch(() => {});
    }
    setSpeed(s) { for (const v of this.els) v.playbackRate = s; }
    close() { this.closed = true; for (const v of this.els) { v.pause(); v.removeAttribute("src"); v.load(); } }
  }

  const PALETTE = ["#2f6fdf", "#d9480f", "#2b8a3e", "#ae3ec9", "#e8590c", "#1098ad", "#c2255c", "#5c940d", "#7048e8",
                   "#f08c00", "#0b7285", "#a61e4d", "#364fc7", "#862e9c", "#087f5b", "#e67700", "#495057"];

  class PlotPair {   // state features over time, one shared clock
    constructor(data) {
      this.data = data;
      this.len = Math.max(data.left.length, data.right.length);
      this.fps = data.left.fps || 20;
      this.els = ["left", "right"].map((side) => {
        const c = document.createElement("canvas");
        c.width = 480; c.height = 480;
        c.setAttribute("data-testid", `segment-${side}`);
        c.dataset.playing = "false"; c.dataset.frame = "0";
        return c;
      });
      this.ready = Promise.resolve();
      this.restart();
      const tick = () => { if (!this.closed) { this.draw(); requestAnimationFrame(tick); } };
      requestAnimationFrame(tick);
    }
    mount(left, right) { left.replaceChildren(this.els[0]); right.replaceChildren(this.els[1]); }
    restart() { this.t0 = performance.now(); this.offset = 0; }
    setSpeed(s) { const f = this.frame(); speed = s; this.t0 = performance.now(); this.offset = f; }
    frame() { return (this.offset + ((performance.now() - this.t0) / 1000) * this.fps * speed) % this.len; }
    draw() {
      const f = this.frame();
      ["left", "right"].forEach((side, k) => this.drawOne(this.els[k], this.data[side], f));
    }
    drawOne(c, seg, f) {
      const g = c.getContext("2d"), W = c.width, H = c.height, pad = 16, n = seg.length;
      g.fillStyle = "#fff"; g.fillRect(0, 0, W, H);
      const x = (i) => pad + (i / Math.max(1, this.len - 1)) * (W - 2 * pad);
      const y = (v) => H - pad - ((v + 0.25) / 1.5) * (H - 2 * pad);
      seg.values.forEach((vals, j) => {
        g.strokeStyle = PALETTE[j % PALETTE.length]; g.lineWidth = 1.6; g.beginPath();
        vals.forEach((v, i) => (i ? g.lineTo(x(i), y(v)) : g.moveTo(x(i), y(v))));
        g.stroke();
      });
      const i = Math.min(Math.floor(f), n - 1);
      g.strokeStyle = "#111"; g.lineWidth = 2; g.beginPath(); g.moveTo(x(i), pad); g.lineTo(x(i), H - pad); g.stroke();
      g.fillStyle = "#333"; g.font = "14px system-ui"; g.fillText(`step ${i + 1} / ${n}`, pad + 4, pad + 14);
      c.dataset.playing = "true"; c.dataset.frame = String(Math.floor(f));
    }
    close() { this.closed = true; this.els.forEach((c) => (c.dataset.playing = "false")); }
  }

  class MazePair extends PlotPair {   // Maze2D: the maze from above, the path, the goal (app/maze_media.py)
    drawOne(c, seg, f) {
      const g = c.getContext("2d"), W = c.width, H = c.height, pad = 12, textH = 66, m = seg.maze, n = seg.path.length;
      const s = Math.min((W - 2 * pad) / (m.cols * m.cell), (H - 2 * pad - textH) / (m.rows * m.cell));
      const ox = (W - m.cols * m.cell * s) / 2, X = (x) => ox + (x - m.x0) * s, Y = (y) => pad + (m.y0 - y) * s;
      g.fillStyle = "#fff"; g.fillRect(0, 0, W, H);
      m.walls.forEach((row, i) => row.forEach((wall, j) => {
        g.fillStyle = wall ? "#6b5a48" : "#f4f1ea";
        g.fillRect(ox + j * m.cell * s, pad + i * m.cell * s, m.cell * s + 0.5, m.cell * s + 0.5);
      }));
      const last = seg.goals.length - 1;
      seg.goals.forEach((goal, k) => {
        const now = k === last;
        g.fillStyle = now ? "rgba(217,72,15,0.16)" : "rgba(217,72,15,0.07)";
        g.beginPath(); g.arc(X(goal.x), Y(goal.y), seg.radius * s, 0, 2 * Math.PI); g.fill();
        g.fillStyle = now ? "#d9480f" : "#eaa07c";
        g.beginPath(); g.arc(X(goal.x), Y(goal.y), 6, 0, 2 * Math.PI); g.fill();
        if (last > 0) { g.fillStyle = "#333"; g.font = "12px system-ui"; g.fillText(`goal ${k + 1}`, X(goal.x) + 8, Y(goal.y) - 8); }
        g.strokeStyle = now ? "#2f6fdf" : "#9bbcf2"; g.lineWidth = 2.5; g.beginPath();
        for (let i = goal.first; i <= Math.min(n - 1, goal.last + 1); i++) {
          const [x, y] = seg.path[i]; i === goal.first ? g.moveTo(X(x), Y(y)) : g.lineTo(X(x), Y(y));
        }
        g.stroke();
      });
      const [sx, sy] = seg.path[0];
      g.strokeStyle = "#1d2430"; g.lineWidth = 2; g.beginPath(); g.arc(X(sx), Y(sy), 5, 0, 2 * Math.PI); g.stroke();
      const i = Math.min(Math.floor(f), n - 1), [px, py] = seg.path[i];
      g.fillStyle = "#1d2430"; g.beginPath(); g.arc(X(px), Y(py), 5, 0, 2 * Math.PI); g.fill();
      const sm = seg.summary, ty = H - textH + 16;
      g.fillStyle = "#333"; g.font = "14px system-ui";
      g.fillText(`distance to goal: ${sm.start_distance.toFixed(2)} → ${sm.end_distance.toFixed(2)}  (closest ${sm.closest.toFixed(2)})`, pad, ty);
      g.fillText(`steps within ${seg.radius} of the goal: ${sm.steps_within_radius} of ${n}`, pad, ty + 20);
      g.fillText(sm.goal_changes ? `goal reached; a new goal after it · step ${i + 1} / ${n}` : `step ${i + 1} / ${n}`, pad, ty + 40);
      c.dataset.playing = "true"; c.dataset.frame = String(Math.floor(f));
    }
  }

  async function makePlayer(query) {
    if (query.media_kind === "video") return new VideoPair(query.media);
    const [left, right] = await Promise.all([api("GET", query.media.left), api("GET", query.media.right)]);
    if (left.task) { $("task").textContent = left.task; $("task").hidden = false; }
    if (left.kind === "maze") return new MazePair({ left, right });
    return new PlotPair({ left, right });
  }

  // ---- state and progress
  function setProgress(n, total) {
    $("progress").textContent = `${n} / ${total}`;
    $("bar").style.width = `${Math.min(100, (100 * n) / Math.max(1, total))}%`;
  }

  function drawCurve(points, total) {
    if (!boot.has_test_labels || !points.length) { $("curve-box").hidden = true; return; }
    $("curve-box").hidden = false;
    const svg = $("curve"), W = 320, H = 120, p = 8;
    const ys = points.map((pt) => pt[1]);
    let lo = Math.min(...ys), hi = Math.max(...ys);
    if (hi - lo < 1e-3) { lo -= 0.01; hi += 0.01; }
    const X = (n) => p + (n / Math.max(1, total)) * (W - 2 * p);
    const Y = (v) => H - p - ((v - lo) / (hi - lo)) * (H - 2 * p);
    const d = points.map((pt, i) => `${i ? "L" : "M"}${X(pt[0]).toFixed(1)},${Y(pt[1]).toFixed(1)}`).join(" ");
    svg.innerHTML = `<path d="${d}" fill="none" stroke="#2f6fdf" stroke-width="2" vector-effect="non-scaling-stroke"/>` +
      points.map((pt) => `<circle cx="${X(pt[0]).toFixed(1)}" cy="${Y(pt[1]).toFixed(1)}" r="2" fill="#2f6fdf"/>`).join("");
    $("curve-value").textContent = `(now ${ys[ys.length - 1].toFixed(3)})`;
  }

  async function refreshState() {
    const st = await api("GET", "/api/state" + q({ annotator: who }));
    setProgress(st.num_answers, st.budget);
    $("phase").textContent = st.done ? "done" : (st.phase === "warmup" ? `warm-up: random pairs (${st.warmup})` : "active queries");
    drawCurve(st.curve, st.budget);
    $("undo").disabled = st.own_answers === 0;
    return st;
  }

  function showDone(n) {
    if (player) { player.close(); player = null; }
    current = null;
    answerButtons.forEach((b) => (b.disabled = true));
    $("done").hidden = false;
    $("done-count").textContent = String(n);
    $("export-jsonl").href = "/api/export" + q({ format: "jsonl", annotator: who });
    $("export-csv").href = "/api/export" + q({ format: "csv", annotator: who });
    for (const id of ["left-media", "right-media"]) $(id).replaceChildren(Object.assign(document.createElement("div"), { className: "placeholder", textContent: "done" }));
  }

  async function loadQuery() {
    answerButtons.forEach((b) => (b.disabled = true));
    const query = await api("GET", "/api/query" + q({ annotator: who }));
    if (query.done) { showDone(query.step); return; }
    $("done").hidden = true;
    if (player) player.close();
    current = query;
    setProgress(query.step, query.budget);
    player = await makePlayer(query);
    player.mount($("left-media"), $("right-media"));
    answerButtons.forEach((b) => (b.disabled = false));
  }

  // ---- actions
  function describe(answer, predictedLeft) {
    const said = { left: "the left one", right: "the right one", equal: "about equal", skip: "skipped" }[answer];
    if (predictedLeft === null || predictedLeft === undefined) return `You said: <b>${said}</b>. (Warm-up: the model does not guess yet.)`;
    const pct = Math.round(100 * predictedLeft);
    return `You said: <b>${said}</b>. The model had given the left one <b>${pct}%</b>, the right one <b>${100 - pct}%</b>.`;
  }

  async function answer(value) {
    if (!current || busy || stopped) return;
    busy = true;
    const query = current;
    answerButtons.forEach((b) => { b.disabled = true; b.classList.toggle("chosen", b.dataset.answer === value); });
    try {
      const body = { query_id: query.query_id, answer: value, answer_id: newId(), annotator: who };
      const res = await api("POST", "/api/answer", body);
      $("last").innerHTML = describe(value, res.predicted_left);
      setProgress(res.step, query.budget);
      if (res.done) { showDone(res.step); await refreshState(); return; }
      await loadQuery();
      refreshState().catch(() => {});
    } catch (e) {
      if (e.status === 409) { await loadQuery(); } else if (!stopped) { status(`could not record the answer: ${e.message}`); }
    } finally {
      answerButtons.forEach((b) => b.classList.remove("chosen"));
      busy = false;
    }
  }

  async function undo() {
    if (busy || stopped) return;
    busy = true;
    try {
      await api("POST", "/api/undo", { annotator: who });
      $("last").textContent = "Your last answer was undone; that pair may come again.";
      await loadQuery();
      await refreshState();
    } catch (e) { status(e.status === 409 ? JSON.parse(e.message) : `undo failed: ${e.message}`); } finally { busy = false; }
  }

  function toggleHelp(show) { $("help").hidden = show === undefined ? !$("help").hidden : !show; }

  answerButtons.forEach((b) => b.addEventListener("click", () => answer(b.dataset.answer)));
  $("replay").addEventListener("click", () => player && player.restart());
  $("undo").addEventListener("click", undo);
  $("help-button").addEventListener("click", () => toggleHelp(true));
  $("help-close").addEventListener("click", () => toggleHelp(false));
  $("speed").addEventListener("change", (e) => { const s = parseFloat(e.target.value); if (player) player.setSpeed(s); speed = s; });
  document.addEventListener("keydown", (e) => {
    if (e.altKey || e.ctrlKey || e.metaKey || e.target.tagName === "SELECT") return;
    const keys = { ArrowLeft: "left", ArrowRight: "right", ArrowUp: "equal", ArrowDown: "skip" };
    if (keys[e.key]) { e.preventDefault(); if ($("help").hidden) answer(keys[e.key]); }
    else if (e.key === " ") { e.preventDefault(); if (player) player.restart(); }
    else if (e.key === "u" || e.key === "U") { undo(); }
    else if (e.key === "?") { toggleHelp(); }
    else if (e.key === "Escape") { toggleHelp(false); }
  });

  // Another tab or the autopilot may answer for this annotator: follow it.
  async function poll() {
    try {
      if (!stopped && !busy && current && document.visibilityState === "visible") {
        const next = await api("GET", "/api/query" + q({ annotator: who }));
        if (!busy && current && (next.done || next.query_id !== current.query_id)) { await loadQuery(); await refreshState(); }
      }
    } catch (e) { /* shown by api() */ }
    if (!stopped) setTimeout(poll, 3000);
  }

  refreshState().then(loadQuery).then(() => setTimeout(poll, 3000))
    .catch((e) => { if (!stopped) status(`could not start: ${e.message}`); });
})();
