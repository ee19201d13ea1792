"""The dashboard's application: hash routes over the API, the key kept for the browser session.

Routes: ``#/episodes`` (filter, sort, search; live progress), ``#/episode/{id}`` (stages, gates,
masked segments, plots, thumbnails, override) and ``#/fleet``. Every request carries the key
(``Authorization: Bearer``) kept in ``sessionStorage``; all text goes in as text nodes.
"""

APP_JS = r"""
"use strict";
const KEY = "megovista.key";
const STATES = ["uploading", "queued", "running", "failed", "qc_failed", "published", "canceled"];
const ACTIVE = ["uploading", "queued", "running"];
const state = {me: null, timer: null, gen: 0, gates: []};

// ---------------------------------------------------------------- helpers
function el(tag, attrs, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") e.className = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of kids.flat()) if (c !== null && c !== undefined && c !== false)
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}
const $ = (sel, root) => (root || document).querySelector(sel);
// replaceChildren without the "null" text a missing optional part would leave
function fill(node, ...kids) { node.replaceChildren(...kids.flat().filter(k => k !== null && k !== undefined && k !== false)); }
function badge(s) { return el("span", {class: "badge st-" + (s || "none")}, s || "—"); }
function verdictBadge(v, overridden) {
  if (!v) return el("span", {class: "muted"}, "—");
  return el("span", {class: "badge v-" + v}, v + (overridden ? " (override)" : ""));
}
function fmtDur(s) {
  if (s === null || s === undefined) return "–";
  if (s < 60) return s.toFixed(s < 10 ? 1 : 0) + " s";
  if (s < 3600) return Math.floor(s / 60) + " min " + Math.round(s % 60) + " s";
  return Math.floor(s / 3600) + " h " + Math.round((s % 3600) / 60) + " min";
}
function fmtTime(iso) { return iso ? new Date(iso).toLocaleString() : "–"; }
function fmtBytes(b) { return b ? (b / 1048576).toFixed(0) + " MiB" : "–"; }
function progressBar(p, label) {
  return el("div", {class: "progress", title: (label ? label + " " : "") + p.toFixed(0) + " %"},
            el("div", {class: "fill", style: `width:${Math.max(0, Math.min(100, p))}%`}),
            el("span", {}, (label ? label + " " : "") + p.toFixed(0) + " %"));
}
function card(title, ...kids) { return el("section", {class: "card"}, el("h2", {}, title), ...kids); }
function empty(text, id) { return el("p", {class: "empty", "data-empty": id || ""}, text); }
function parseHash() {
  const h = location.hash.replace(/^#/, "") || "/episodes";
  const [path, query] = h.split("?");
  return {parts: path.split("/").filter(Boolean), params: new URLSearchParams(query || "")};
}
function setQuery(params) {
  const q = params.toString();
  history.replaceState(null, "", "#/episodes" + (q ? "?" + q : ""));
}
function schedule(fn, ms) {
  clearTimeout(state.timer);
  const gen = state.gen;
  state.timer = setTimeout(() => { if (gen === state.gen && !document.hidden) fn(); else if (gen === state.gen) schedule(fn, ms); }, ms);
}

class ApiError extends Error { constructor(status, message) { super(message); this.status = status; } }
function detailText(d) {
  if (typeof d === "string") return d;
  if (Array.isArray(d)) return d.map(x => (x.loc || []).join(".") + ": " + x.msg).join("; ");
  if (d && d.message) return d.message;
  return JSON.stringify(d);
}
async function api(path, opts) {
  opts = opts || {};
  const headers = {"Authorization": "Bearer " + sessionStorage.getItem(KEY)};
  if (opts.body) headers["Content-Type"] = "application/json";
  const r = await fetch(path, {method: opts.method || "GET", headers, body: opts.body ? JSON.stringify(opts.body) : undefined});
  if (r.status === 401) {
    sessionStorage.removeItem(KEY);
    showLogin("The key was refused (missing, unknown or revoked): sign in again.");
    throw new ApiError(401, "unauthorized");
  }
  if (!r.ok) {
    let msg = r.status + " " + r.statusText;
    try { msg = detailText((await r.json()).detail); } catch (e) { /* not JSON */ }
    throw new ApiError(r.status, msg);
  }
  return opts.raw ? r : r.json();
}
async function imageURL(path) { return URL.createObjectURL(await (await api(path, {raw: true})).blob()); }
function errorBox(e) { return el("div", {class: "error", role: "alert"}, e.message || String(e)); }

// ---------------------------------------------------------------- sign-in and shell
function showLogin(message) {
  state.gen++;
  clearTimeout(state.timer);
  $("#nav").hidden = true;
  const input = el("input", {id: "key-input", type: "password", placeholder: "mgv_…", autocomplete: "off", size: 40});
  const form = el("form", {id: "login", class: "card login", onsubmit: async ev => {
    ev.preventDefault();
    sessionStorage.setItem(KEY, input.value.trim());
    try { await start(); } catch (e) { if (e.status !== 401) $("#login-msg").textContent = e.message; }
  }},
    el("h2", {}, "Sign in"),
    el("p", {}, "An API key of your project (read scope; review to override verdicts). It is kept for this browser tab only."),
    el("label", {}, "API key ", input), " ", el("button", {id: "sign-in", type: "submit"}, "Sign in"),
    el("p", {id: "login-msg", class: "error-text"}, message || ""));
  $("#main").replaceChildren(form);
  input.focus();
}

async function start() {
  state.me = await api("/v1/review/me");
  $("#nav").hidden = false;
  $("#who").textContent = `project ${state.me.project} · ${state.me.scopes.join(", ")}`;
  if (!location.hash || location.hash === "#" || location.hash === "#/") location.hash = "#/episodes";
  else route();
}

function route() {
  if (!sessionStorage.getItem(KEY)) return showLogin();
  if (!state.me) return start().catch(e => { if (e.status !== 401) $("#main").replaceChildren(errorBox(e)); });
  state.gen++;
  clearTimeout(state.timer);
  const {parts, params} = parseHash();
  document.querySelectorAll("#nav a[data-route]").forEach(a => a.classList.toggle("active", a.dataset.route === parts[0]));
  const main = $("#main");
  const view = parts[0] === "episode" && parts[1] ? episodePage(decodeURIComponent(parts[1]))
             : parts[0] === "fleet" ? fleetPage() : episodesPage(params);
  view.catch(e => { if (e.status !== 401) fill(main, errorBox(e)); });
}

// ---------------------------------------------------------------- episode list
const COLUMNS = [["name", "Episode"], ["state", "State"], ["verdict", "Verdict"], [null, "Failing gates"],
                 ["fitted_scale", "Fitted scale"], ["duration", "Duration"], ["progress", "Progress"],
                 ["created_at", "Created"]];

async function episodesPage(params) {
  const gen = state.gen;
  const main = $("#main");
  const summary = await api("/v1/qc/summary");
  if (gen !== state.gen) return;
  const gates = Object.keys(summary.by_failing_gate || {}).sort();
  const select = (id, label, options, value) => el("label", {}, label + " ",
    el("select", {id, onchange: ev => { params.set(id.slice(2), ev.target.value); if (!ev.target.value) params.delete(id.slice(2)); params.delete("offset"); setQuery(params); refresh(); }},
       options.map(([v, t]) => el("option", {value: v, selected: v === (value || "")}, t))));
  let debounce = null;
  const search = el("input", {id: "f-q", type: "search", placeholder: "name or id", value: params.get("q") || "",
    oninput: ev => { clearTimeout(debounce); debounce = setTimeout(() => {
      if (ev.target.value) params.set("q", ev.target.value); else params.delete("q");
      params.delete("offset"); setQuery(params); refresh(); }, 250); }});
  const filters = el("div", {class: "filters", id: "filters"},
    select("f-state", "State", [["", "all"], ["active", "active"], ...STATES.map(s => [s, s])], params.get("state")),
    select("f-verdict", "Verdict", [["", "any"], ["pass", "pass"], ["fail", "fail"], ["none", "no verdict"], ["overridden", "overridden"]], params.get("verdict")),
    select("f-gate", "Failing gate", [["", "any"], ...gates.map(g => [g, g])], params.get("gate")),
    el("label", {}, "Search ", search));
  const chips = el("div", {class: "chips", id: "state-chips"});
  const table = el("div", {id: "episode-table"});
  const side = el("div", {class: "side"});
  side.append(card("Fitted scale", summary.fitted_scale && summary.fitted_scale.histogram
    ? histogramChart({name: "scale-histogram", title: "fitted scale distribution", width: 360, height: 180,
                      edges: summary.fitted_scale.histogram.edges, counts: summary.fitted_scale.histogram.counts,
                      xlabel: "fitted scale", ylabel: "episodes", vlines: [1]})
    : empty("No fitted scale yet.", "scale-histogram"),
    summary.fitted_scale && summary.fitted_scale.count
      ? el("p", {class: "muted"}, `${summary.fitted_scale.count} episodes · median ${fmtNum(summary.fitted_scale.p50)} · p95 ${fmtNum(summary.fitted_scale.p95)}`) : null));
  const gateList = el("ul", {class: "gate-list"}, Object.entries(summary.by_failing_gate || {}).sort((a, b) => b[1] - a[1])
    .map(([g, n]) => el("li", {}, el("a", {href: "#/episodes?gate=" + encodeURIComponent(g)}, g), " ", el("span", {class: "muted"}, n))));
  side.append(card("Failing gates", gateList.children.length ? gateList : empty("No gate failed.")));
  fill(main, el("div", {class: "list-layout"},
    el("div", {}, card("Episodes", filters, chips, table)), side));

  async function refresh() {
    const myGen = state.gen;
    const q = new URLSearchParams(params);
    if (!q.get("limit")) q.set("limit", "50");
    let data;
    try { data = await api("/v1/review/episodes?" + q.toString()); }
    catch (e) { if (myGen === state.gen && e.status !== 401) fill(table, errorBox(e)); return; }
    if (myGen !== state.gen) return;
    fill(chips, el("button", {class: "chip" + (!params.get("state") ? " on" : ""), "data-state": "",
                                        onclick: () => { params.delete("state"); params.delete("offset"); $("#f-state").value = ""; setQuery(params); refresh(); }},
                             "all ", el("b", {}, Object.values(data.counts).reduce((a, b) => a + b, 0))),
      ...STATES.filter(s => data.counts[s]).map(s => el("button", {class: "chip st-" + s + (params.get("state") === s ? " on" : ""), "data-state": s,
          onclick: () => { params.set("state", s); params.delete("offset"); $("#f-state").value = s; setQuery(params); refresh(); }},
        s + " ", el("b", {}, data.counts[s]))));
    const sort = params.get("sort") || "created_at", order = params.get("order") || "desc";
    const head = el("tr", {}, COLUMNS.map(([k, t]) => el("th", {},
      k ? el("button", {class: "sort" + (sort === k ? " on" : ""), "data-sort": k, onclick: () => {
            params.set("order", sort === k && order === "desc" ? "asc" : "desc"); params.set("sort", k); setQuery(params); refresh(); }},
          t, sort === k ? (order === "desc" ? " ▼" : " ▲") : "") : t)));
    const rows = data.items.map(it => el("tr", {"data-id": it.id, "data-state": it.state},
      el("td", {}, el("a", {href: "#/episode/" + it.id, class: "ep-link"}, it.name || "(unnamed)"),
         el("div", {class: "muted mono"}, it.id.slice(0, 12), it.duplicate_of ? " · duplicate" : "")),
      el("td", {}, badge(it.state)),
      el("td", {}, verdictBadge(it.verdict, it.overridden)),
      el("td", {class: "gates-cell"}, it.failing_gates.length ? it.failing_gates.map(g => el("span", {class: "gate-chip"}, g)) : el("span", {class: "muted"}, "—"),
         it.last_error ? el("div", {class: "error-text"}, (it.last_error.stage || "") + ": " + it.last_error.message) : null),
      el("td", {class: "num"}, it.fitted_scale === null ? "–" : it.fitted_scale.toFixed(4)),
      el("td", {class: "num"}, fmtDur(it.duration_s), it.finished ? "" : el("span", {class: "muted"}, " …")),
      el("td", {}, ACTIVE.includes(it.state) || it.progress < 100 && it.state !== "failed" && it.state !== "canceled"
        ? [progressBar(it.progress), ...it.running.map(r => el("div", {class: "muted running"}, `${r.stage} ${r.status} ${r.progress.toFixed(0)} %`))]
        : el("span", {class: "muted"}, "done")),
      el("td", {class: "muted"}, fmtTime(it.created_at))));
    const off = +(params.get("offset") || 0), lim = data.limit;
    const pager = el("div", {class: "pager"},
      el("span", {id: "list-total"}, data.total ? `${off + 1}–${off + data.items.length} of ${data.total}` : "no episodes match"),
      el("button", {disabled: off === 0, onclick: () => { params.set("offset", Math.max(0, off - lim)); setQuery(params); refresh(); }}, "‹ prev"),
      el("button", {disabled: off + lim >= data.total, onclick: () => { params.set("offset", off + lim); setQuery(params); refresh(); }}, "next ›"));
    fill(table, el("table", {id: "episodes", class: "grid"}, el("thead", {}, head), el("tbody", {}, rows)), pager);
    if (data.items.some(it => ACTIVE.includes(it.state))) schedule(refresh, 2000);
    else schedule(refresh, 15000);
  }
  await refresh();
}

// ---------------------------------------------------------------- one episode
async function episodePage(id) {
  const gen = state.gen;
  const main = $("#main");
  const [ep, plots] = await Promise.all([api("/v1/episodes/" + encodeURIComponent(id)),
                                         api("/v1/episodes/" + encodeURIComponent(id) + "/review/plots")]);
  if (gen !== state.gen) return;
  const header = el("div", {id: "episode-header"});
  const stages = el("div", {id: "stages"});
  const qcBox = el("div", {id: "qc"});
  const review = el("div", {id: "review"});
  const plotsBox = el("div", {id: "plots", class: "plots"});
  const thumbs = el("div", {id: "thumbs"});
  const masked = el("div", {id: "masked"});
  fill(main, el("p", {}, el("a", {href: "#/episodes"}, "‹ all episodes")), header,
    el("div", {class: "two"}, card("Stages", stages), card("Reviewer override", review)),
    card("QC gates", qcBox), card("Masked segments", masked), card("Plots", plotsBox), card("Flagged frames", thumbs));

  function renderAll(e, p) {
    renderHeader(header, e);
    renderStages(stages, e);
    renderGates(qcBox, e, p);
    renderReview(review, e, () => reload(true));
    renderMasked(masked, e, p);
  }
  async function reload(withPlots) {
    const myGen = state.gen;
    let e, p = plots;
    try {
      e = await api("/v1/episodes/" + encodeURIComponent(id));
      if (withPlots) p = await api("/v1/episodes/" + encodeURIComponent(id) + "/review/plots");
    } catch (err) { if (myGen === state.gen && err.status !== 401) fill(header, errorBox(err)); return; }
    if (myGen !== state.gen) return;
    const wasActive = ACTIVE.includes(current.state);
    current = e;
    renderAll(e, p);
    if (withPlots || wasActive && !ACTIVE.includes(e.state)) {
      if (!withPlots) p = await api("/v1/episodes/" + encodeURIComponent(id) + "/review/plots");
      if (myGen !== state.gen) return;
      renderPlots(plotsBox, p); renderThumbs(thumbs, id, p); renderMasked(masked, e, p); renderGates(qcBox, e, p);
    }
    if (ACTIVE.includes(e.state)) schedule(() => reload(false), 1500);
  }
  let current = ep;
  renderAll(ep, plots);
  renderPlots(plotsBox, plots);
  renderThumbs(thumbs, id, plots);
  if (ACTIVE.includes(ep.state)) schedule(() => reload(false), 1500);
}

function renderHeader(box, e) {
  const qc = e.qc;
  fill(box, el("div", {class: "card ep-head"},
    el("h1", {}, e.name || "(unnamed)", " ", badge(e.state), " ", qc ? verdictBadge(qc.verdict, !!qc.override) : null),
    el("div", {class: "facts"},
      el("span", {class: "mono"}, e.id),
      e.duplicate_of ? el("span", {}, "duplicate of ", el("a", {href: "#/episode/" + e.duplicate_of}, e.duplicate_of.slice(0, 12))) : null,
      el("span", {}, "created ", fmtTime(e.created_at)),
      el("span", {}, "total ", fmtDur(e.timings && e.timings.total_s)),
      el("span", {}, "queue → first stage ", fmtDur(e.timings && e.timings.queue_to_first_stage_s)),
      e.size_bytes ? el("span", {}, fmtBytes(e.size_bytes)) : null,
      qc && qc.fitted_scale !== null ? el("span", {}, "fitted scale ", fmtNum(qc.fitted_scale)) : null),
    ACTIVE.includes(e.state) ? progressBar(e.progress || 0, "overall") : null,
    e.last_error ? el("div", {class: "error"}, `${e.last_error.stage || ""}: ${e.last_error.message || ""}`) : null));
}

function renderStages(box, e) {
  const t0 = e.committed_at ? Date.parse(e.committed_at) : null;
  const rel = iso => (iso && t0 !== null) ? (Date.parse(iso) - t0) / 1000 : null;
  const rows = (e.stages || []).map(s => el("tr", {"data-stage": s.name},
    el("td", {}, s.name), el("td", {}, badge(s.status)),
    el("td", {}, progressBar(s.progress || 0)),
    el("td", {class: "num"}, s.attempt),
    el("td", {class: "num"}, fmtDur(s.queued_at && s.started_at ? (Date.parse(s.started_at) - Date.parse(s.queued_at)) / 1000 : null)),
    el("td", {class: "num"}, s.wall_time_s !== null ? fmtDur(s.wall_time_s) : s.started_at && !s.finished_at ? "running…" : "–"),
    el("td", {class: "num"}, fmtBytes(s.peak_rss_bytes)),
    el("td", {class: "muted"}, s.reused ? "reused " : "", s.error ? el("span", {class: "error-text"}, s.error.message || "") : s.message || "")));
  fill(box,
    rows.length ? el("table", {class: "grid", id: "stage-table"},
      el("thead", {}, el("tr", {}, ["stage", "status", "progress", "attempt", "waited", "wall time", "peak RSS", "message"].map(t => el("th", {}, t)))),
      el("tbody", {}, rows)) : empty("No stage has been planned yet (the upload is not committed)."),
    rows.length && t0 !== null ? ganttChart({name: "timeline", title: "stage timeline", rows: (e.stages || []).map(s => ({
      name: s.name, status: s.status, queued: rel(s.queued_at), start: rel(s.started_at), end: rel(s.finished_at)}))}) : null);
}

function rangesOf(detail, side, out) {
  out = out || [];
  if (Array.isArray(detail)) detail.forEach(d => rangesOf(d, side, out));
  else if (detail && typeof detail === "object") {
    const f = detail.frames;
    if (Array.isArray(f) && f.length === 2 && Number.isInteger(f[0]) && Number.isInteger(f[1])) out.push({a: f[0], b: f[1], side});
    for (const [k, v] of Object.entries(detail)) if (k !== "frames") rangesOf(v, k === "left" || k === "right" ? k : side, out);
  }
  return out;
}

function renderGates(box, e, plots) {
  const qc = e.qc;
  if (!qc) { fill(box, empty(`No QC verdict yet (state ${e.state}).`, "gates")); return; }
  const rows = (qc.gates || []).map(g => {
    const ranges = rangesOf(g.detail);
    const frames = ranges.length ? ranges.slice(0, 30).map(r => el("button", {class: "frame-chip", "data-frame": Math.floor((r.a + r.b) / 2),
        title: "show the middle frame", onclick: () => showFrame(e.id, Math.floor((r.a + r.b) / 2), `${g.name}${r.side ? " · " + r.side : ""} · frames ${r.a}–${r.b}`)},
      (r.side ? r.side[0].toUpperCase() + " " : "") + (r.a === r.b ? r.a : r.a + "–" + r.b)))
      : el("span", {class: "muted"}, "—");
    return el("tr", {"data-gate": g.name, class: g.passed ? "pass" : "fail"},
      el("td", {}, g.name), el("td", {}, el("span", {class: "badge v-" + (g.passed ? "pass" : "fail")}, g.passed ? "pass" : "fail")),
      el("td", {class: "num"}, typeof g.value === "number" ? fmtNum(g.value) : String(g.value === null ? "–" : g.value)),
      el("td", {class: "num"}, typeof g.threshold === "number" ? fmtNum(g.threshold) : String(g.threshold === null ? "–" : g.threshold)),
      el("td", {class: "frames"}, frames),
      el("td", {}, typeof g.detail === "string" ? g.detail
        : el("details", {}, el("summary", {}, "detail"), el("pre", {}, JSON.stringify(g.detail, null, 1)))));
  });
  const ov = qc.override;
  fill(box,
    el("p", {}, "Verdict ", verdictBadge(qc.verdict, !!ov), qc.stage_verdict !== qc.verdict ? [" (the qc stage said ", qc.stage_verdict, ")"] : null,
       qc.failing_gates.length ? [" · failing: ", qc.failing_gates.join(", ")] : null),
    ov ? el("p", {class: "override-note", id: "override-note"}, `Overridden to ${ov.verdict} by key ${ov.by} at ${fmtTime(ov.at)}: “${ov.reason}”`) : null,
    el("table", {class: "grid", id: "gates"}, el("thead", {}, el("tr", {}, ["gate", "", "value", "threshold", "frames it names", "detail"].map(t => el("th", {}, t)))),
       el("tbody", {}, rows)),
    el("div", {id: "frame-view"}));
}

function renderReview(box, e, after) {
  const qc = e.qc;
  const canReview = state.me && (state.me.scopes.includes("review") || state.me.scopes.includes("admin"));
  if (!qc || !["qc_failed", "published"].includes(e.state)) {
    fill(box, empty(`Nothing to override yet (state ${e.state}).`, "override")); return;
  }
  if (box.querySelector("#override-reason") && box.dataset.episode === e.id && box.dataset.verdict === qc.verdict) return;  // keep what is typed
  box.dataset.episode = e.id; box.dataset.verdict = qc.verdict;
  const want = qc.verdict === "pass" ? "fail" : "pass";
  const verdict = el("select", {id: "override-verdict"}, ["pass", "fail"].map(v => el("option", {value: v, selected: v === want}, v)));
  const reason = el("textarea", {id: "override-reason", rows: 3, cols: 40, placeholder: "why (at least 3 characters; recorded with your key)"});
  const flash = state.flash && state.flash.episode === e.id ? state.flash : null;
  state.flash = null;
  const msg = el("p", {id: "override-msg", class: flash ? flash.cls : ""}, flash ? flash.text : "");
  const button = el("button", {id: "override-submit", disabled: !canReview, onclick: async () => {
    msg.className = ""; msg.textContent = "…";
    try {
      const r = await api(`/v1/episodes/${encodeURIComponent(e.id)}/qc/override`, {method: "POST", body: {verdict: verdict.value, reason: reason.value}});
      state.flash = {episode: e.id, cls: "ok-text", text: `Recorded: ${verdict.value}. The episode is now ${r.state}.`};
      box.dataset.verdict = "";
      after();
    } catch (err) { msg.className = "error-text"; msg.textContent = err.message; }
  }}, "Record override");
  fill(box,
    el("p", {}, "The QC verdict is ", verdictBadge(qc.verdict, !!qc.override), ". ",
       want === "pass" ? "A pass publishes the labels." : "A fail withdraws the published labels."),
    el("label", {}, "Verdict ", verdict), el("br"), reason, el("br"), button, msg,
    canReview ? null : el("p", {class: "muted"}, "This key lacks the review scope: sign in with a review key to override."));
}

function renderMasked(box, e, p) {
  const segs = (p && p.masked && p.masked.length ? p.masked : (e.qc && e.qc.masked) || []);
  if (!segs.length) { fill(box, empty("No masked segments.", "masked")); return; }
  fill(box, el("table", {class: "grid", id: "masked-table"},
    el("thead", {}, el("tr", {}, ["hand", "from (s)", "to (s)", "gate", "value"].map(t => el("th", {}, t)))),
    el("tbody", {}, segs.map(m => el("tr", {}, el("td", {}, m.hand || "–"),
      el("td", {class: "num"}, m.t_s ? fmtNum(m.t_s[0]) : m.first_timestamp_ns), el("td", {class: "num"}, m.t_s ? fmtNum(m.t_s[1]) : m.last_timestamp_ns),
      el("td", {}, m.gate || "–"), el("td", {class: "num"}, fmtNum(m.value)))))));
}

function plotCard(title, content) { return el("figure", {class: "plot-box"}, el("figcaption", {}, title), content); }

function renderPlots(box, p) {
  const note = what => (p.notes || []).find(n => n.includes(what)) || `No ${what}.`;
  const maskBands = (side) => (p.masked || []).filter(m => m.t_s && (!side || !m.hand || m.hand === side))
    .map(m => ({x0: m.t_s[0], x1: m.t_s[1], color: PALETTE.mask, kind: "masked", label: `masked (${m.gate || ""})`}));
  const figs = [];
  if (p.head) {
    figs.push(plotCard("Head trajectory — top view (m)", pathChart({name: "head-top", title: "head trajectory, top view",
      x: p.head.x, y: p.head.y, xlabel: "x (m)", ylabel: "y (m)"})));
    figs.push(plotCard(`Head height (m) · path ${fmtNum(p.head.path_length_m)} m`, lineChart({name: "head-height", title: "head height",
      series: [{name: "z", color: PALETTE.head, x: p.head.t_s, y: p.head.z}], xlabel: "time (s)", ylabel: "z (m)",
      bands: p.head.missing.filter(r => r.t_s).map(r => ({x0: r.t_s[0], x1: r.t_s[1], kind: "missing", label: "no head pose"}))})));
  } else {
    figs.push(plotCard("Head trajectory", empty(note("head trajectory"), "head")));
  }
  if (p.coverage) {
    const hands = Object.entries(p.coverage.hands);
    const thr = hands.map(([, h]) => h.threshold).find(t => t !== null && t !== undefined);
    figs.push(plotCard(`Hand coverage over time (${hands[0][1].what}, ${fmtNum(p.coverage.window_s)} s window)`,
      lineChart({name: "coverage", title: "per-hand coverage", ydom: [0, 1.05], legendAlways: true,
        series: hands.map(([s, h]) => ({name: `${s} ${(h.overall * 100).toFixed(0)} %`, color: PALETTE[s], x: h.t_s, y: h.fraction})),
        hlines: thr !== undefined ? [{y: thr, label: "gate " + fmtNum(thr)}] : [],
        bands: hands.flatMap(([s, h]) => (h.missing || []).filter(r => r.t_s).map(r => ({x0: r.t_s[0], x1: r.t_s[1], color: s === "left" ? "rgba(232,115,26,0.10)" : "rgba(31,143,207,0.10)", kind: "missing", label: `${s} not observed`}))),
        xlabel: "time (s)", ylabel: "fraction"})));
  } else {
    figs.push(plotCard("Hand coverage", empty(note("hand labels"), "coverage")));
  }
  if (p.speed && Object.keys(p.speed.hands).length) {
    for (const [side, h] of Object.entries(p.speed.hands)) {
      figs.push(plotCard(`Finger speed, ${side} hand (mm/frame) · ${h.frozen.length} frozen, ${h.spikes.length} spike range(s)`,
        lineChart({name: "speed-" + side, title: `finger speed relative to the wrist, ${side}`, legendAlways: true,
          series: [{name: side, color: PALETTE[side], x: h.t_s, y: h.speed}],
          legendExtra: [["frozen", "rgba(214,51,108,0.35)"], ["spike", PALETTE.fail]],
          bands: h.frozen.filter(r => r.t_s).map(r => ({x0: r.t_s[0], x1: r.t_s[1], kind: "frozen", label: `frozen frames ${r.frames[0]}–${r.frames[1]}`})).concat(maskBands(side)),
          marks: h.spikes.filter(r => r.t_s).map(r => ({x: (r.t_s[0] + r.t_s[1]) / 2, label: `spike frames ${r.frames[0]}–${r.frames[1]}`})),
          hlines: p.speed.frozen_threshold ? [{y: p.speed.frozen_threshold, label: "frozen below " + fmtNum(p.speed.frozen_threshold)}] : [],
          xlabel: "time (s)", ylabel: "mm/frame"})));
    }
  } else {
    figs.push(plotCard("Finger speed", empty(note("hand labels"), "speed")));
  }
  if (p.scale) {
    const e = p.scale.max_abs_error !== null ? p.scale.max_abs_error : p.scale.threshold;
    const items = p.scale.routes.length ? p.scale.routes.map(r => ({label: r.name, value: r.scale, sigma: r.sigma,
        color: r.conclusive ? PALETTE.head : "#adb5bd", note: r.conclusive ? "" : (r.reason || "inconclusive")}))
      : [{label: "fitted scale", value: p.scale.value, sigma: null}];
    figs.push(plotCard(`Fitted scale ${fmtNum(p.scale.value)} (${p.scale.passed ? "pass" : "fail"}${p.scale.decisive_route ? ", decided by " + p.scale.decisive_route : ""})`,
      errorBarChart({name: "scale", title: "fitted scale by route, ±1σ", items, ref: 1,
        band: p.scale.routes.length && e !== null ? [1 - e, 1 + e] : null, ylabel: "scale"})));
  } else {
    figs.push(plotCard("Fitted scale", empty("No fitted-scale gate in this episode's QC.", "scale")));
  }
  fill(box, ...figs);
}

async function showFrame(id, frame, caption) {
  const view = $("#frame-view") || $("#thumbs");
  const img = el("img", {alt: `frame ${frame}`, class: "frame-large", "data-frame": frame});
  fill(view, el("figure", {class: "thumb"}, img, el("figcaption", {}, `frame ${frame} · ${caption || ""}`)));
  try { img.src = await imageURL(`/v1/episodes/${encodeURIComponent(id)}/review/frames/${frame}.jpg?width=480`); }
  catch (e) { fill(view, errorBox(e)); }
}

function renderThumbs(box, id, p) {
  const pick = el("input", {id: "frame-pick", type: "number", min: 0, max: p.frames ? p.frames - 1 : null, value: 0, style: "width:6em"});
  const any = el("div", {id: "frame-any"});
  const controls = p.thumbnails ? el("p", {}, "Any frame: ", pick, " ",
    el("button", {onclick: async () => {
      const img = el("img", {alt: "frame " + pick.value, class: "frame-large"});
      fill(any, el("figure", {class: "thumb"}, img, el("figcaption", {}, "frame " + pick.value)));
      try { img.src = await imageURL(`/v1/episodes/${encodeURIComponent(id)}/review/frames/${+pick.value}.jpg?width=480`); }
      catch (e) { fill(any, errorBox(e)); }
    }}, "Show"), p.skeletons ? " (label skeletons drawn: L orange, R blue)" : " (no hand labels to draw)") : null;
  if (!p.thumbnails) { fill(box, empty("No recording to show frames from.", "thumbs")); return; }
  const list = el("div", {class: "thumb-row"});
  fill(box, p.flagged_frames.length ? list : empty("No gate names a frame.", "thumbs"), controls, any);
  for (const f of p.flagged_frames) {
    const img = el("img", {alt: `frame ${f.frame}`, "data-frame": f.frame, loading: "lazy"});
    list.append(el("figure", {class: "thumb"}, img,
      el("figcaption", {}, `frame ${f.frame}`, f.t_s !== undefined ? ` · ${fmtNum(f.t_s)} s` : "",
         el("br"), f.gates.join(", "), f.hands.length ? " · " + f.hands.join(", ") : "")));
    imageURL(`/v1/episodes/${encodeURIComponent(id)}/review/frames/${f.frame}.jpg?width=240`)
      .then(u => { img.src = u; }).catch(e => img.replaceWith(errorBox(e)));
  }
}

// ---------------------------------------------------------------- fleet
async function fleetPage() {
  const main = $("#main");
  const box = el("div", {id: "fleet", class: "fleet"});
  fill(main, box);
  async function refresh() {
    const myGen = state.gen;
    const since = new Date(Date.now() - 24 * 3600 * 1000).toISOString();
    let f, s;
    try { [f, s] = await Promise.all([api("/v1/review/fleet?window_min=15&hours=24"), api("/v1/qc/summary?since=" + encodeURIComponent(since))]); }
    catch (e) { if (myGen === state.gen && e.status !== 401) fill(box, errorBox(e)); return; }
    if (myGen !== state.gen) return;
    const q = f.queues;
    const durRows = f.stage_durations_s.filter(d => d.count);
    const waitRows = f.queue_wait_s.filter(d => d.count);
    const pct = (rows, id) => rows.length ? el("table", {class: "grid", id},
      el("thead", {}, el("tr", {}, ["stage", "runs", "p50", "p90", "p95", "p99", "max"].map(t => el("th", {}, t)))),
      el("tbody", {}, rows.map(d => el("tr", {}, el("td", {}, d.stage), el("td", {class: "num"}, d.count),
        ...["p50", "p90", "p95", "p99", "max"].map(k => el("td", {class: "num"}, fmtDur(d[k]))))))) : empty("No finished stage runs in the last 24 h.");
    const through = s.throughput || [];
    fill(box,
      el("div", {class: "two"},
        card("Stage queues (this project)",
          el("table", {class: "grid", id: "queues"}, el("thead", {}, el("tr", {}, ["stage", "pending", "queued", "running"].map(t => el("th", {}, t)))),
            el("tbody", {}, q.map(r => el("tr", {"data-stage": r.stage}, el("td", {}, r.stage), el("td", {class: "num"}, r.pending), el("td", {class: "num"}, r.queued), el("td", {class: "num"}, r.running))))),
          barChart({name: "queues", title: "stage runs waiting and running", categories: q.map(r => r.stage), height: 170,
            groups: [{name: "queued", color: PALETTE.queued, values: q.map(r => r.queued)}, {name: "running", color: PALETTE.right, values: q.map(r => r.running)}]}),
          el("p", {class: "muted"}, `${f.episodes_active} episode(s) active. `, f.broker_note)),
        card(`Workers seen (last ${f.window_min} min)`, f.workers.length ? el("table", {class: "grid", id: "workers"},
            el("thead", {}, el("tr", {}, ["worker", "last seen", "runs", "running now"].map(t => el("th", {}, t)))),
            el("tbody", {}, f.workers.map(w => el("tr", {}, el("td", {class: "mono"}, w.owner), el("td", {}, fmtTime(w.last_seen_at)),
              el("td", {class: "num"}, w.runs), el("td", {}, w.running.map(r => `${r.stage} ${r.progress.toFixed(0)} %`).join(", ") || "—")))))
          : empty(`No worker ran a stage of this project in the last ${f.window_min} min.`, "workers"))),
      el("div", {class: "two"},
        card("Throughput (last 24 h, per hour)", through.length ? barChart({name: "throughput", title: "episodes per hour",
            categories: through.map(b => b.bucket_start.slice(11, 16)),
            groups: [{name: "queued", color: PALETTE.queued, values: through.map(b => b.queued)},
                     {name: "published", color: PALETTE.published, values: through.map(b => b.published)},
                     {name: "qc_failed", color: PALETTE.qc_failed, values: through.map(b => b.qc_failed)},
                     {name: "failed", color: PALETTE.failed, values: through.map(b => b.failed)}], ylabel: "episodes"})
          : empty("No episode in the last 24 h.", "throughput"),
          el("p", {class: "muted"}, Object.entries(s.by_state).map(([k, v]) => `${k} ${v}`).join(" · ") || "")),
        card("Stage durations (last 24 h)", durRows.length ? barChart({name: "durations", title: "stage wall time p50 and p95",
            categories: durRows.map(d => d.stage), ylabel: "seconds",
            groups: [{name: "p50", color: PALETTE.head, values: durRows.map(d => d.p50)}, {name: "p95", color: PALETTE.left, values: durRows.map(d => d.p95)}]}) : null,
          pct(durRows, "durations-table"))),
      card("Queue wait before a stage starts (last 24 h)", pct(waitRows, "wait-table")));
    schedule(refresh, 5000);
  }
  await refresh();
}

// ---------------------------------------------------------------- boot
window.addEventListener("error", ev => { const b = $("#js-errors"); if (b) b.textContent += (ev.message || "error") + "\n"; });
window.addEventListener("unhandledrejection", ev => { const b = $("#js-errors"); if (b && !(ev.reason instanceof ApiError)) b.textContent += String(ev.reason) + "\n"; });
window.addEventListener("hashchange", route);
document.addEventListener("DOMContentLoaded", () => {
  $("#sign-out").addEventListener("click", () => { sessionStorage.removeItem(KEY); state.me = null; showLogin("Signed out."); });
  route();
});
"""
