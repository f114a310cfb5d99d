/* The MBOA dashboard's only script (service/dashboard.py serves it; nothing is loaded from elsewhere).
 *
 * index.html (data-page="index") lists the studies; study.html (data-page="study") shows one study and
 * polls GET /v1/studies/{name}/columns each second for what is new: the trials after the highest id it
 * has, and again those it holds as running or failed. Every value from the server is written with
 * textContent or drawn on a canvas, never parsed as HTML (study names and worker ids are user input).
 * A 401 shows the token form; the token is kept in this tab's sessionStorage and sent as a bearer token.
 *
 * For tests and scripts: <body data-state> is loading, live, token or error; <body data-trials> the
 * trials loaded; each chart's canvas has data-points (the points drawn) and the trials table data-rows.
 */
"use strict";

(function () {
  const TOKEN_KEY = "mboa-token";
  const POLL_MS = 1000;
  const INDEX_POLL_MS = 2000;
  const PAGE_SIZE = 50;
  const MAX_ALSO = 500; // the columns route's limit on `also`
  const COLORS = { point: "#2f6fdb", best: "#e07b00", beta: "#7b3fc4", ask: "#138a72", axis: "#5d6675",
    grid: "#e6e9ee", diagonal: "#8a93a3", text: "#1d2330" };

  const body = document.body;
  const kind = body.dataset.page;
  // The API's root: this page's path less /dashboard (and /{name}), so that a path prefix works too.
  const segments = location.pathname.replace(/\/+$/, "").split("/");
  const root = segments.slice(0, kind === "study" ? -2 : -1).join("/");
  const $ = (id) => document.getElementById(id);

  // -- the API and the token ----------------------------------------------------------------------------
  class ApiError extends Error {
    constructor(status, message) {
      super(message);
      this.status = status;
    }
  }

  function storedToken() {
    try {
      return sessionStorage.getItem(TOKEN_KEY);
    } catch (error) {
      return null;
    }
  }

  let tokenWait = null; // resolved when the user submits a token

  function askForToken(message) {
    if (tokenWait === null) {
      tokenWait = new Promise((resolve) => {
        const form = $("token-form");
        const input = $("token-input");
        $("token-message").textContent = message;
        form.hidden = false;
        setState("token", "this server needs a token");
        input.focus();
        form.addEventListener(
          "submit",
          (event) => {
            event.preventDefault();
            try {
              sessionStorage.setItem(TOKEN_KEY, input.value.trim());
            } catch (error) {
              /* no sessionStorage: the token is not kept, the next 401 asks again */
            }
            input.value = "";
            form.hidden = true;
            tokenWait = null;
            resolve();
          },
          { once: true }
        );
      });
    }
    return tokenWait;
  }

  function detailOf(reply, response) {
    if (reply && typeof reply.detail === "string") return reply.detail;
    if (reply && Array.isArray(reply.detail)) return reply.detail.map((p) => p.msg).join("; ");
    return `${response.status} ${response.statusText}`;
  }

  async function api(path) {
    for (;;) {
      const token = storedToken();
      const headers = { Accept: "application/json" };
      if (token) headers.Authorization = "Bearer " + token;
      const response = await fetch(root + path, { headers, cache: "no-store", credentials: "omit" });
      if (response.status === 401) {
        await askForToken(token ? "the server refused that token: paste another" : "");
        continue;
      }
      let reply = null;
      try {
        reply = await response.json();
      } catch (error) {
        reply = null;
      }
      if (!response.ok) throw new ApiError(response.status, detailOf(reply, response));
      return reply;
    }
  }

  function setState(state, text) {
    body.dataset.state = state;
    $("status").textContent = text;
  }

  function showError(error) {
    const shown = $("error");
    shown.textContent = error instanceof ApiError ? error.message : `cannot reach the server (${error.message})`;
    shown.hidden = false;
    setState("error", "retrying…");
  }

  function clearError() {
    $("error").hidden = true;
    $("error").textContent = "";
  }

  function clock() {
    return new Date().toLocaleTimeString();
  }

  // -- formatting ---------------------------------------------------------------------------------------
  function fmt(value, digits = 4) {
    if (value === null || value === undefined) return "–";
    const size = Math.abs(value);
    if (Number.isInteger(value)) return String(value);
    if (size >= 1e7 || (size > 0 && size < 1e-3)) return value.toExponential(2);
    return size >= 1000 ? value.toFixed(1) : value.toPrecision(digits);
  }

  function tickLabel(value) {
    const size = Math.abs(value);
    if (size >= 1e7 || (size > 0 && size < 1e-3)) return value.toExponential(1);
    return String(parseFloat(value.toPrecision(6)));
  }

  function cell(text, className) {
    const td = document.createElement("td");
    td.textContent = text;
    if (className) td.className = className;
    return td;
  }

  // -- charts -------------------------------------------------------------------------------------------
  function extent(values, fixed) {
    let lo = Infinity;
    let hi = -Infinity;
    for (const v of values) {
      if (v < lo) lo = v;
      if (v > hi) hi = v;
    }
    if (fixed) {
      if (fixed.lo !== undefined) lo = Math.min(lo, fixed.lo);
      if (fixed.hi !== undefined) hi = Math.max(hi, fixed.hi);
    }
    if (!Number.isFinite(lo) || !Number.isFinite(hi)) return { lo: 0, hi: 1 };
    if (lo === hi) {
      const step = Math.abs(lo) > 0 ? Math.abs(lo) * 0.1 : 1;
      return { lo: lo - step, hi: hi + step };
    }
    const pad = (hi - lo) * 0.04;
    return {
      lo: fixed && fixed.lo !== undefined && lo === fixed.lo ? lo : lo - pad,
      hi: fixed && fixed.hi !== undefined && hi === fixed.hi ? hi : hi + pad,
    };
  }

  function ticks(lo, hi, count) {
    const raw = (hi - lo) / count;
    const magnitude = Math.pow(10, Math.floor(Math.log10(raw)));
    const norm = raw / magnitude;
    const step = (norm < 1.5 ? 1 : norm < 3 ? 2 : norm < 7 ? 5 : 10) * magnitude;
    const out = [];
    for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) out.push(Math.abs(t) < step * 1e-9 ? 0 : t);
    return out;
  }

  /* Draw a chart on `canvas`. spec: {layers: [{kind: "points" | "line" | "step", xs, ys, color}],
   * x: {lo, hi}, y: {lo, hi}, diagonal, xLabel, yLabel, empty}; data-points is the first layer's count. */
  function draw(canvas, spec) {
    const ratio = window.devicePixelRatio || 1;
    const width = canvas.clientWidth;
    const height = canvas.clientHeight;
    if (canvas.width !== Math.round(width * ratio) || canvas.height !== Math.round(height * ratio)) {
      canvas.width = Math.round(width * ratio);
      canvas.height = Math.round(height * ratio);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    ctx.clearRect(0, 0, width, height);
    const count = spec.layers.length ? spec.layers[0].xs.length : 0;
    canvas.dataset.points = String(count);
    ctx.font = "12px system-ui, sans-serif";
    if (count === 0) {
      ctx.fillStyle = COLORS.axis;
      ctx.textAlign = "center";
      ctx.fillText(spec.empty || "no data yet", width / 2, height / 2);
      return;
    }
    const left = 62;
    const right = 10;
    const top = 8;
    const bottom = 34;
    const plotW = Math.max(10, width - left - right);
    const plotH = Math.max(10, height - top - bottom);
    const { x, y } = spec;
    const px = (v) => left + ((v - x.lo) / (x.hi - x.lo)) * plotW;
    const py = (v) => top + plotH - ((v - y.lo) / (y.hi - y.lo)) * plotH;

    ctx.lineWidth = 1;
    ctx.fillStyle = COLORS.axis;
    ctx.strokeStyle = COLORS.grid;
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (const t of ticks(y.lo, y.hi, 5)) {
      const yy = Math.round(py(t)) + 0.5;
      ctx.beginPath();
      ctx.moveTo(left, yy);
      ctx.lineTo(left + plotW, yy);
      ctx.stroke();
      ctx.fillText(tickLabel(t), left - 6, yy);
    }
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (const t of ticks(x.lo, x.hi, Math.max(2, Math.floor(plotW / 80)))) {
      const xx = Math.round(px(t)) + 0.5;
      ctx.beginPath();
      ctx.moveTo(xx, top);
      ctx.lineTo(xx, top + plotH);
      ctx.stroke();
      ctx.fillText(tickLabel(t), xx, top + plotH + 4);
    }
    ctx.strokeStyle = COLORS.axis;
    ctx.strokeRect(left + 0.5, top + 0.5, plotW, plotH);
    ctx.fillText(spec.xLabel || "", left + plotW / 2, top + plotH + 18);
    ctx.save();
    ctx.translate(12, top + plotH / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.textBaseline = "middle";
    ctx.fillText(spec.yLabel || "", 0, 0);
    ctx.restore();

    ctx.save();
    ctx.beginPath();
    ctx.rect(left, top, plotW, plotH);
    ctx.clip();
    if (spec.diagonal) {
      const lo = Math.max(x.lo, y.lo);
      const hi = Math.min(x.hi, y.hi);
      ctx.strokeStyle = COLORS.diagonal;
      ctx.setLineDash([5, 4]);
      ctx.beginPath();
      ctx.moveTo(px(lo), py(lo));
      ctx.lineTo(px(hi), py(hi));
      ctx.stroke();
      ctx.setLineDash([]);
    }
    for (const layer of spec.layers) {
      const { xs, ys } = layer;
      if (layer.kind === "points") {
        const size = xs.length > 1500 ? 2 : 4;
        ctx.fillStyle = layer.color;
        for (let i = 0; i < xs.length; i++) ctx.fillRect(px(xs[i]) - size / 2, py(ys[i]) - size / 2, size, size);
      } else if (xs.length) {
        ctx.strokeStyle = layer.color;
        ctx.lineWidth = 2;
        ctx.beginPath();
        ctx.moveTo(px(xs[0]), py(ys[0]));
        for (let i = 1; i < xs.length; i++) {
          if (layer.kind === "step") ctx.lineTo(px(xs[i]), py(ys[i - 1]));
          ctx.lineTo(px(xs[i]), py(ys[i]));
        }
        if (layer.kind === "step") ctx.lineTo(px(x.hi), py(ys[ys.length - 1]));
        ctx.stroke();
        ctx.lineWidth = 1;
      }
    }
    ctx.restore();
  }

  // -- the index ----------------------------------------------------------------------------------------
  function renderIndex(studies) {
    const rows = studies.map((study) => {
      const tr = document.createElement("tr");
      const name = document.createElement("td");
      const link = document.createElement("a");
      link.href = "dashboard/" + encodeURIComponent(study.name);
      link.textContent = study.name;
      name.appendChild(link);
      tr.append(
        name,
        cell(study.algorithm, "text"),
        cell(String(study.n_params)),
        cell(String(study.n_trials)),
        cell(String(study.n_complete)),
        cell(String(study.n_running)),
        cell(fmt(study.best_return, 6)),
        cell(new Date(study.created_at * 1000).toLocaleString(), "text"),
        cell(study.finished ? "yes" : "no", "text")
      );
      return tr;
    });
    document.querySelector("#studies tbody").replaceChildren(...rows);
    body.dataset.studies = String(studies.length);
    $("empty").hidden = studies.length > 0;
  }

  async function pollIndex() {
    try {
      renderIndex(await api("/v1/studies"));
      clearError();
      setState("live", `live · updated ${clock()}`);
    } catch (error) {
      showError(error);
    }
    setTimeout(pollIndex, INDEX_POLL_MS);
  }

  // -- a study ------------------------------------------------------------------------------------------
  const name = decodeURIComponent(segments[segments.length - 1] || "");
  let view = null; // GET /v1/studies/{name}, once
  let createdAt = null;
  let after = -1;
  let rows = null;
  let position = null; // trial id -> index in rows
  let open = null; // ids of trials that are running or failed: sent again in `also`
  let alsoCursor = 0;
  let tableTop = null; // index of the table's first (newest) row; null: follow the newest trial

  function reset() {
    rows = { id: [], state: [], ret: [], length: [], beta: [], mean: [], ask: [], worker: [] };
    position = new Map();
    open = new Set();
    after = -1;
    tableTop = null;
  }

  function alsoIds() {
    const ids = [...open].sort((a, b) => a - b);
    if (ids.length <= MAX_ALSO) return ids;
    const running = ids.filter((id) => rows.state[position.get(id)] === "running").slice(-MAX_ALSO);
    const failed = ids.filter((id) => rows.state[position.get(id)] !== "running");
    const room = MAX_ALSO - running.length;
    const chosen = [];
    for (let k = 0; k < Math.min(room, failed.length); k++) chosen.push(failed[(alsoCursor + k) % failed.length]);
    alsoCursor = failed.length ? (alsoCursor + room) % failed.length : 0;
    return running.concat(chosen).sort((a, b) => a - b);
  }

  function merge(reply) {
    if (createdAt !== null && reply.created_at !== createdAt) reset(); // deleted and created again
    createdAt = reply.created_at;
    let changed = false;
    for (let i = 0; i < reply.id.length; i++) {
      const id = reply.id[i];
      let at = position.get(id);
      if (at === undefined) {
        at = rows.id.length;
        position.set(id, at);
        rows.id.push(id);
        for (const key of ["state", "ret", "length", "beta", "mean", "ask", "worker"]) rows[key].push(null);
        changed = true;
      } else if (rows.state[at] !== reply.state[i] || rows.ret[at] !== reply.return[i]) {
        changed = true;
      }
      rows.state[at] = reply.state[i];
      rows.ret[at] = reply.return[i];
      rows.length[at] = reply.length[i];
      rows.beta[at] = reply.beta[i];
      rows.mean[at] = reply.model_mean[i];
      rows.ask[at] = reply.ask_seconds[i];
      rows.worker[at] = reply.worker_id[i];
      if (reply.state[i] === "running" || reply.state[i] === "failed") open.add(id);
      else open.delete(id);
    }
    after = Math.max(after, reply.last_id);
    return changed;
  }

  function renderCharts() {
    const n = rows.id.length;
    const mboa = view !== null && view.algorithm === "mboa";
    const done = { id: [], ret: [] };
    const best = { id: [], ret: [] };
    const beta = { id: [], v: [] };
    const ask = { id: [], v: [] };
    const predicted = { mean: [], ret: [] };
    let top = -Infinity;
    for (let i = 0; i < n; i++) {
      const id = rows.id[i];
      if (rows.state[i] === "complete" && rows.ret[i] !== null) {
        done.id.push(id);
        done.ret.push(rows.ret[i]);
        if (rows.ret[i] > top) {
          top = rows.ret[i];
          best.id.push(id);
          best.ret.push(top);
        }
        if (rows.mean[i] !== null) {
          predicted.mean.push(rows.mean[i]);
          predicted.ret.push(rows.ret[i]);
        }
      }
      if (rows.beta[i] !== null) {
        beta.id.push(id);
        beta.v.push(rows.beta[i]);
      }
      if (rows.ask[i] !== null) {
        ask.id.push(id);
        ask.v.push(rows.ask[i]);
      }
    }
    const ids = extent(rows.id.length ? [rows.id[0], rows.id[n - 1]] : []);
    draw($("chart-return"), {
      layers: [
        { kind: "points", xs: done.id, ys: done.ret, color: COLORS.point },
        { kind: "step", xs: best.id, ys: best.ret, color: COLORS.best },
      ],
      x: ids,
      y: extent(done.ret),
      xLabel: "trial",
      yLabel: "return",
      empty: "no complete trial yet",
    });
    draw($("chart-beta"), {
      layers: [
        { kind: "points", xs: beta.id, ys: beta.v, color: COLORS.beta },
        { kind: "line", xs: beta.id, ys: beta.v, color: COLORS.beta },
      ],
      x: ids,
      y: { lo: -0.04, hi: 1.04 },
      xLabel: "trial",
      yLabel: "β",
      empty: mboa || view === null ? "no β yet" : "a BOA study has no model, so no β",
    });
    draw($("chart-ask"), {
      layers: [{ kind: "points", xs: ask.id, ys: ask.v, color: COLORS.ask }],
      x: ids,
      y: extent(ask.v, { lo: 0 }),
      xLabel: "trial",
      yLabel: "seconds",
      empty: "no ask yet",
    });
    $("figure-predicted").hidden = view !== null && !mboa;
    if (mboa) {
      const both = extent(predicted.mean.concat(predicted.ret));
      draw($("chart-predicted"), {
        layers: [{ kind: "points", xs: predicted.mean, ys: predicted.ret, color: COLORS.point }],
        x: both,
        y: both,
        diagonal: true,
        xLabel: "predicted m(θ)",
        yLabel: "realized return",
        empty: "no complete trial with a prediction yet",
      });
    }
  }

  function renderTable() {
    const n = rows.id.length;
    const first = tableTop === null ? n - 1 : Math.min(tableTop, n - 1);
    const last = Math.max(0, first - PAGE_SIZE + 1);
    const shown = [];
    for (let i = first; i >= last && i >= 0; i--) {
      const tr = document.createElement("tr");
      tr.append(
        cell(String(rows.id[i])),
        cell(rows.state[i], "text state-" + rows.state[i]),
        cell(fmt(rows.ret[i], 6)),
        cell(fmt(rows.length[i])),
        cell(fmt(rows.beta[i], 3)),
        cell(fmt(rows.ask[i], 3)),
        cell(rows.worker[i] === null ? "–" : rows.worker[i], "text")
      );
      shown.push(tr);
    }
    const table = $("trials");
    table.tBodies[0].replaceChildren(...shown);
    table.dataset.rows = String(shown.length);
    table.dataset.total = String(n);
    $("table-range").textContent = n
      ? `${shown.length} of ${n}, ids ${rows.id[first]} down to ${rows.id[last]}` +
        (tableTop === null ? " (newest first, live)" : "")
      : "none yet";
    $("newer").disabled = tableTop === null;
    $("older").disabled = last === 0;
  }

  function renderSummary() {
    let complete = 0;
    let running = 0;
    let top = null;
    for (let i = 0; i < rows.id.length; i++) {
      if (rows.state[i] === "complete") {
        complete++;
        if (rows.ret[i] !== null && (top === null || rows.ret[i] > top)) top = rows.ret[i];
      } else if (rows.state[i] === "running") running++;
    }
    const parts = [];
    if (view !== null) {
      parts.push(view.algorithm.toUpperCase(), `${view.n_params} parameters`);
      if (view.spec && view.spec.description) parts.push(view.spec.description);
    }
    parts.push(`${rows.id.length} trials`, `${complete} complete`, `${running} running`, `best return ${fmt(top, 6)}`);
    $("summary").textContent = parts.join(" · ");
    body.dataset.trials = String(rows.id.length);
  }

  function renderStudy() {
    renderSummary();
    renderCharts();
    renderTable();
  }

  async function pollStudy() {
    try {
      if (view === null) {
        view = await api(`/v1/studies/${encodeURIComponent(name)}`);
        renderStudy();
      }
      let changed = false;
      let more = true;
      let also = alsoIds();
      while (more) {
        const query = new URLSearchParams({ after: String(after) });
        if (also.length) query.set("also", also.join(","));
        const reply = await api(`/v1/studies/${encodeURIComponent(name)}/columns?${query}`);
        changed = merge(reply) || changed;
        more = reply.more;
        also = [];
      }
      if (changed) renderStudy();
      clearError();
      setState("live", `live · updated ${clock()}`);
    } catch (error) {
      if (error instanceof ApiError && error.status === 404) view = null; // deleted: look again
      showError(error);
    }
    setTimeout(pollStudy, POLL_MS);
  }

  function startStudy() {
    $("study-name").textContent = name;
    document.title = `${name} · MBOA`;
    reset();
    $("older").addEventListener("click", () => {
      const n = rows.id.length;
      const first = tableTop === null ? n - 1 : tableTop;
      tableTop = Math.max(0, first - PAGE_SIZE);
      renderTable();
    });
    $("newer").addEventListener("click", () => {
      const n = rows.id.length;
      tableTop = tableTop === null || tableTop + PAGE_SIZE >= n - 1 ? null : tableTop + PAGE_SIZE;
      renderTable();
    });
    let resizing = false;
    window.addEventListener("resize", () => {
      if (resizing) return;
      resizing = true;
      requestAnimationFrame(() => {
        resizing = false;
        renderCharts();
      });
    });
    renderStudy();
    pollStudy();
  }

  if (kind === "study") startStudy();
  else pollIndex();
})();
