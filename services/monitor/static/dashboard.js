// The ncpdoom dashboard: follows the monitor's Server-Sent Events (/events) and draws them with uPlot.
// Events: hello (run, charted fields, stale threshold, server clock), history (the points so far),
// summary (the JSON the monitor publishes on Zenoh, once per monitor.period_s) and preview (a frame).
// window.ncpdoom exposes the state (charts, counters, staleness) to people and to the browser test.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const C = { train: "#2563eb", eval: "#ea580c", a: "#0f766e", b: "#7c3aed" };
  const MAX_POINTS = 3600; // beyond, every other point is dropped (as the monitor's history does)
  const CHARTS = [
    { id: "success", title: "Success rate (rolling window)", range: [0, 1], series: [
      { path: "train.success_rate", label: "train", color: C.train },
      { path: "eval.success_rate", label: "eval", color: C.eval }] },
    { id: "steps", title: "Average steps per episode (rolling window)", series: [
      { path: "train.mean_steps", label: "train", color: C.train },
      { path: "eval.mean_steps", label: "eval", color: C.eval }] },
    { id: "score", title: "Mean game score (rolling window)", series: [
      { path: "train.mean_score", label: "train", color: C.train },
      { path: "eval.mean_score", label: "eval", color: C.eval }] },
    { id: "throughput", title: "Throughput", series: [
      { path: "env_steps_per_s", label: "env steps/s", color: C.a },
      { path: "learner.updates_per_s", label: "updates/s (right)", color: C.b, scale: "y2" }] },
    { id: "loss", title: "Learner loss and mean Q", series: [
      { path: "learner.loss", label: "loss", color: C.a },
      { path: "learner.mean_q", label: "mean Q (right)", color: C.b, scale: "y2" }] },
    { id: "policy", title: "Policy version and lag", series: [
      { path: "learner.policy_version", label: "version", color: C.a },
      { path: "policy_lag", label: "lag (right)", color: C.b, scale: "y2" }] },
  ];

  const state = {
    run: null, fields: ["time"], cols: { time: [] }, charts: {}, data: {},
    summaries: 0, previews: 0, histories: 0, lastSummary: null, lastPreview: null,
    lastEventAt: 0, offset: 0, staleS: 3, stale: "connecting", connected: false, openedAt: performance.now(),
  };
  window.ncpdoom = state;

  const fmt = (v, digits) => {
    if (v === null || v === undefined || Number.isNaN(v)) return "–";
    if (digits !== undefined) return v.toFixed(digits);
    if (Number.isInteger(v)) return v.toLocaleString("en-US");
    const a = Math.abs(v);
    if (a >= 1000) return Math.round(v).toLocaleString("en-US");
    if (a >= 100) return v.toFixed(1);
    if (a >= 1) return v.toFixed(2);
    return v === 0 ? "0" : v.toPrecision(3);
  };
  const ago = (s) => (s === null || !Number.isFinite(s) ? "–" : s < 1 ? "now" : `${fmt(s, s < 10 ? 1 : 0)} s ago`);
  const pct = (v) => (v === null || v === undefined ? "–" : `${Math.round(100 * v)}%`);

  function pluck(obj, path) {
    for (const k of path.split(".")) {
      if (obj === null || typeof obj !== "object") return null;
      obj = obj[k];
    }
    if (typeof obj === "boolean") return obj ? 1 : 0;
    return typeof obj === "number" ? obj : null;
  }

  // ---------------------------------------------------------------------------------------- charts

  function makeChart(def) {
    const box = document.createElement("div");
    box.className = "chart";
    box.id = `chart-${def.id}`;
    const h = document.createElement("h3");
    h.textContent = def.title;
    const plot = document.createElement("div");
    plot.className = "plot";
    box.append(h, plot);
    $("charts").append(box);
    const y2 = def.series.some((s) => s.scale === "y2");
    const scales = { x: { time: true }, y: def.range ? { range: () => def.range } : {} };
    if (y2) scales.y2 = {};
    const axes = [{}, { scale: "y", size: 60 }];
    if (y2) axes.push({ scale: "y2", side: 1, size: 60, grid: { show: false } });
    const opts = {
      width: Math.max(300, plot.clientWidth), height: 200, scales, axes,
      series: [
        { label: "time", value: (u, v) => (v === null ? "–" : new Date(v * 1000).toLocaleTimeString()) },
        ...def.series.map((s) => ({
          label: s.label, stroke: s.color, width: 2, spanGaps: true, scale: s.scale || "y",
          points: { show: false }, value: (u, v) => fmt(v),
        })),
      ],
      legend: { live: true },
    };
    const u = new uPlot(opts, [[], ...def.series.map(() => [])], plot);
    state.charts[def.id] = u;
    if (window.ResizeObserver) {
      new ResizeObserver(() => u.setSize({ width: Math.max(300, plot.clientWidth), height: 200 })).observe(plot);
    }
  }

  function columnNames() {
    const names = new Set(state.fields);
    for (const def of CHARTS) for (const s of def.series) names.add(s.path);
    names.add("time");
    return [...names];
  }

  function bindCharts() {
    for (const def of CHARTS) {
      const data = [state.cols.time, ...def.series.map((s) => state.cols[s.path])];
      state.data[def.id] = data;
      state.charts[def.id].setData(data);
    }
  }

  function redraw() {
    for (const def of CHARTS) state.charts[def.id].setData(state.data[def.id]);
  }

  // A history replaces the points it covers; older ones (an earlier monitor's) stay on the chart.
  function setHistory(h) {
    state.histories++;
    const first = h.points.length ? h.points[0][0] : Infinity;
    const keep = state.cols.time.filter((t) => t < first).length;
    const index = Object.fromEntries(h.fields.map((f, i) => [f, i]));
    const cols = {};
    for (const name of columnNames()) {
      const old = (state.cols[name] || state.cols.time.map(() => null)).slice(0, keep);
      const i = index[name];
      cols[name] = old.concat(h.points.map((p) => (i === undefined ? null : p[i])));
    }
    state.cols = cols;
    bindCharts();
  }

  function addSummary(s) {
    const names = Object.keys(state.cols);
    for (const name of names) state.cols[name].push(name === "time" ? s.time : pluck(s, name));
    if (state.cols.time.length > MAX_POINTS) {
      const last = state.cols.time.length - 1;
      for (const name of names) state.cols[name] = state.cols[name].filter((_, i) => i % 2 === 0 || i === last);
      bindCharts();
    } else {
      redraw();
    }
  }

  // ---------------------------------------------------------------------------------------- panels

  function renderTiles(s) {
    const l = s.learner || {};
    $("t-env-steps").textContent = fmt(s.env_steps);
    $("t-env-rate").textContent = fmt(s.env_steps_per_s);
    $("t-updates").textContent = fmt(l.updates);
    $("t-upd-rate").textContent = fmt(l.updates_per_s);
    $("t-loss").textContent = fmt(l.loss);
    $("t-q").textContent = fmt(l.mean_q);
    $("t-version").textContent = l.policy_version === null || l.policy_version === undefined ? "–" : `v${l.policy_version}`;
    $("t-lag").textContent = fmt(s.policy_lag);
    $("t-replay").textContent = fmt(l.replay_size);
    $("t-ratio").textContent = `${fmt(l.replay_ratio, 1)} / ${fmt(l.replay_ratio_target)} · ${pct(l.held_share)}`;
    $("t-train").textContent = `${s.train.episodes} · ${pct(s.train.success_rate)}`;
    $("t-eval").textContent = `${s.eval.episodes} · ${pct(s.eval.success_rate)}`;
    $("t-rej").textContent = `${s.rejected_messages} · ${s.dropped_messages}`;
    $("uptime").textContent = `up ${fmt(s.uptime_s, 0)} s · window ${s.window} episodes`;
  }

  function cell(tr, text, cls) {
    const td = document.createElement("td");
    td.textContent = text;
    if (cls) td.className = cls;
    tr.append(td);
  }

  function renderActors(s) {
    const ids = Object.keys(s.actors || {}).sort();
    const rows = ids.map((id) => {
      const a = s.actors[id];
      const tr = document.createElement("tr");
      tr.dataset.actor = id;
      tr.dataset.state = a.state;
      cell(tr, id);
      cell(tr, a.state, a.state);
      cell(tr, fmt(a.episodes));
      cell(tr, fmt(a.env_steps));
      cell(tr, fmt(a.steps_per_s));
      cell(tr, a.policy_version === null ? "–" : `v${a.policy_version}`);
      cell(tr, ago(a.last_seen === null ? null : s.time - a.last_seen));
      return tr;
    });
    $("actors").tBodies[0].replaceChildren(...rows);
    $("actors-alive").textContent = `${s.actors_alive} alive of ${ids.length}`;
    const l = s.learner || {};
    const seen = l.last_seen === null || l.last_seen === undefined ? "no stats yet" : `stats ${ago(s.time - l.last_seen)}`;
    $("learner").textContent = `learner: ${l.alive ? "alive" : "not alive"} · ${seen} · samples/s ${fmt(l.samples_per_s)}`;
  }

  function showPreview(p) {
    state.previews++;
    state.lastPreview = p;
    $("preview").hidden = false;
    $("preview-empty").hidden = true;
    $("preview-img").src = `data:image/png;base64,${p.png}`;
    $("pv-action").textContent = p.action_name;
    const badge = $("pv-mode");
    badge.textContent = p.mode === "eval" ? "evaluation (greedy)" : "training (exploring)";
    badge.className = `badge ${p.mode}`;
    const qs = p.q.filter((v) => v !== null);
    const lo = Math.min(...qs), hi = Math.max(...qs);
    const rows = p.q.map((v, i) => {
      const row = document.createElement("div");
      row.className = `row${i === p.action ? " chosen" : ""}`;
      const name = document.createElement("span");
      name.textContent = p.actions[i];
      const bar = document.createElement("div");
      bar.className = "bar";
      const fill = document.createElement("i");
      fill.style.width = `${v === null ? 0 : hi > lo ? 10 + (90 * (v - lo)) / (hi - lo) : 100}%`;
      bar.append(fill);
      const val = document.createElement("span");
      val.textContent = `Q ${fmt(v)}`;
      row.append(name, bar, val);
      return row;
    });
    $("pv-q").replaceChildren(...rows);
  }

  // ---------------------------------------------------------------------------------------- staleness

  function newestInput(s) {
    const seen = Object.values(s.actors || {}).map((a) => a.last_seen);
    if (s.learner) seen.push(s.learner.last_seen);
    const known = seen.filter((t) => typeof t === "number");
    return known.length ? Math.max(...known) : null;
  }

  function setStale(kind, text) {
    state.stale = kind;
    document.body.dataset.stale = kind;
    const banner = $("stale-banner");
    banner.hidden = !text;
    banner.textContent = text || "";
    banner.className = `banner${kind === "run" ? " run" : ""}`;
    const pill = $("status");
    pill.textContent = kind === "" ? "live" : kind === "run" ? "run silent" : kind === "connecting" ? "connecting…" : "stale";
    pill.className = `pill ${kind === "" ? "live" : "stale"}`;
  }

  function tick() {
    const now = performance.now();
    const s = state.lastSummary;
    const limit = state.staleS;
    if (!s) {
      const waited = (now - state.openedAt) / 1000;
      setStale("connecting", waited > limit ? `No summary from the monitor after ${fmt(waited, 0)} s: is it running?` : "");
    } else {
      const silence = (now - state.lastEventAt) / 1000;
      const age = Math.max(silence, Date.now() / 1000 + state.offset - s.time);
      const input = newestInput(s);
      const runAge = input === null ? null : s.time - input + silence;
      if (age > limit) {
        const how = state.connected ? "the monitor stopped publishing" : "the connection to the monitor dropped (reconnecting…)";
        setStale("monitor", `No new data for ${fmt(age, 0)} s: ${how}. The figures below are from ${new Date(s.time * 1000).toLocaleTimeString()}.`);
      } else if (input === null) {
        setStale("run", "The monitor is live, waiting for the first message from the run (actors, learner).");
      } else if (runAge > limit) {
        setStale("run", `The monitor is live, but nothing has come from the run for ${fmt(runAge, 0)} s (actors and learner silent).`);
      } else {
        setStale("", "");
      }
    }
    if (state.lastPreview) {
      const p = state.lastPreview;
      $("pv-meta").textContent = `${p.actor} · env ${p.env} · policy v${p.policy_version} · ${p.width}×${p.height} · ${ago(Date.now() / 1000 + state.offset - p.time)}`;
    }
  }

  // ---------------------------------------------------------------------------------------- stream

  function connect() {
    const es = new EventSource("/events");
    const mark = () => { state.lastEventAt = performance.now(); state.connected = true; };
    es.addEventListener("hello", (e) => {
      const h = JSON.parse(e.data);
      state.offset = h.server_time - Date.now() / 1000;
      state.staleS = h.stale_s;
      state.fields = h.fields;
      state.run = h.run;
      const scenario = h.scenario || "basic";  // a monitor from before issue 17 sends none
      $("run").textContent = `run ${h.run} · scenario ${scenario}`;
      document.title = `ncpdoom · ${h.run} · ${scenario}`;
      mark();
    });
    es.addEventListener("history", (e) => { setHistory(JSON.parse(e.data)); mark(); });
    es.addEventListener("summary", (e) => {
      const s = JSON.parse(e.data);
      state.summaries++;
      state.lastSummary = s;
      addSummary(s);
      renderTiles(s);
      renderActors(s);
      mark();
    });
    es.addEventListener("preview", (e) => { showPreview(JSON.parse(e.data)); mark(); });
    es.onerror = () => { state.connected = false; }; // EventSource reconnects by itself (retry: 1000 ms)
  }

  for (const def of CHARTS) makeChart(def);
  state.cols = Object.fromEntries(columnNames().map((n) => [n, []]));
  bindCharts();
  connect();
  setInterval(tick, 250);
  tick();
})();
