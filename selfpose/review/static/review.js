// selfpose review page: plain JS over the JSON API of selfpose/review/server.py.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { info: null, frames: [], index: 0, current: null, anchor: null };

const FIELD_LABELS = {
  frame_id: "frame", local_icp_fitness: "local ICP fitness", global_icp_fitness: "global ICP fitness",
  depth_agreement: "depth agreement", multiview_agreement_mm: "multi-view agreement (mm)",
  depth_residual_mm: "median |depth residual| (mm)", visib_fract: "visible fraction",
};

function fmt(v, nd = 3) { return v === null || v === undefined ? "n/a" : Number(v).toFixed(nd); }

async function api(path, body) {
  const opts = body === undefined ? {} :
    { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const r = await fetch(path, opts);
  if (!r.ok) throw new Error(`${path}: ${r.status} ${await r.text()}`);
  return r.json();
}

function fillSelect(sel, values, labels) {
  for (const v of values) {
    const o = document.createElement("option");
    o.value = v; o.textContent = (labels && labels[v]) || v;
    sel.appendChild(o);
  }
}

function showSummary(s) {
  const mins = Math.floor(s.seconds / 60), secs = Math.round(s.seconds % 60);
  $("summary").textContent =
    `${s.frames_reviewed} of ${s.frames_total} frames reviewed ` +
    `(${s.frames_accepted} accepted, ${s.frames_rejected} rejected` +
    (s.frames_mixed ? `, ${s.frames_mixed} mixed` : "") + `) in ${mins} min ${secs} s` +
    (s.frames_per_min ? ` — ${s.frames_per_min} frames/min` : "") +
    ` · ${s.frames_viewed} viewed this session`;
}

function query() {
  const p = new URLSearchParams({
    sort: $("sort").value, desc: $("desc").checked, label: $("label-filter").value,
    decision: $("decision-filter").value,
  });
  if ($("field").value) {
    p.set("field", $("field").value);
    if ($("fmin").value !== "") p.set("min", $("fmin").value);
    if ($("fmax").value !== "") p.set("max", $("fmax").value);
  }
  return p.toString();
}

async function loadFrames(keepFrame) {
  const res = await api(`/api/frames?${query()}`);
  state.frames = res.frames;
  showSummary(res.summary);
  const keep = keepFrame ?? (state.current && state.current.frame_id);
  let i = state.frames.findIndex((f) => f.frame_id === keep);
  state.index = i >= 0 ? i : Math.min(state.index, Math.max(state.frames.length - 1, 0));
  renderList();
  $("count").textContent = `${state.frames.length} frames shown` +
    (state.info && Object.keys(state.info.stage1_rejected).length ?
      ` (${Object.keys(state.info.stage1_rejected).length} dropped in stage 1, not listed)` : "");
  if (state.frames.length) await show(state.index); else clearDetail();
}

function inRange(fid) {
  const a = Number($("range-first").value), b = Number($("range-last").value);
  if ($("range-first").value === "" || $("range-last").value === "") return false;
  return fid >= Math.min(a, b) && fid <= Math.max(a, b);
}

function renderList() {
  const tb = document.querySelector("#frames tbody");
  tb.innerHTML = "";
  state.frames.forEach((f, i) => {
    const tr = document.createElement("tr");
    tr.dataset.frame = f.frame_id;
    tr.dataset.testid = `row-${f.frame_id}`;
    if (i === state.index) tr.classList.add("current");
    if (inRange(f.frame_id)) tr.classList.add("inrange");
    const cells = [f.frame_id, f.label_state, fmt(f.local_icp_fitness), fmt(f.depth_agreement),
                   fmt(f.multiview_agreement_mm, 1), f.decision];
    cells.forEach((c, k) => {
      const td = document.createElement("td");
      td.textContent = c;
      if (k === 1 || k === 5) td.className = c;
      tr.appendChild(td);
    });
    tr.addEventListener("click", (ev) => enqueue(() => onRowClick(ev, i)));
    tb.appendChild(tr);
  });
}

function onRowClick(ev, i) {
  const fid = state.frames[i].frame_id;
  if (ev.shiftKey && state.current) {
    $("range-first").value = Math.min(state.current.frame_id, fid);
    $("range-last").value = Math.max(state.current.frame_id, fid);
    renderList();
    return;
  }
  show(i);
}

function clearDetail() {
  state.current = null;
  $("fid").textContent = "–";
  $("overlay").removeAttribute("src");
  $("residual").removeAttribute("src");
  document.querySelector("#quality tbody").innerHTML = "";
  $("reason").textContent = "";
}

async function show(i) {
  if (i < 0 || i >= state.frames.length) return;
  state.index = i;
  const fid = state.frames[i].frame_id;
  document.querySelectorAll("#frames tbody tr").forEach((tr, k) => {
    tr.classList.toggle("current", k === i);
    if (k === i) tr.scrollIntoView({ block: "nearest" });
  });
  const f = await api(`/api/frame/${fid}`);
  if (state.frames[state.index].frame_id !== fid) return; // stepped on meanwhile
  state.current = f;
  $("fid").textContent = fid;
  const b = $("decision");
  b.textContent = f.decision; b.className = `badge ${f.decision}`;
  $("overlay").src = f.images.overlay;
  $("residual").src = f.images.residual;
  $("scale").textContent = f.residual_scale_mm;
  const rows = [["stage 7 label", `${f.label_state} (${f.n_accepted} of ${f.n_labels} accepted)`]];
  for (const k of Object.keys(FIELD_LABELS)) {
    if (k === "frame_id") continue;
    rows.push([FIELD_LABELS[k], fmt(f[k], k.endsWith("_mm") ? 1 : 3)]);
  }
  const tb = document.querySelector("#quality tbody");
  tb.innerHTML = "";
  for (const [k, v] of rows) {
    const tr = document.createElement("tr");
    tr.innerHTML = "<td></td><td></td>";
    tr.children[0].textContent = k; tr.children[1].textContent = v;
    tb.appendChild(tr);
  }
  $("reason").textContent = f.reject_reason ? `rejected: ${f.reject_reason}` : "";
  showSummary(f.summary);
}

async function decide(decision, body) {
  const res = await api("/api/decide", { decision, ...body });
  showSummary(res.summary);
  const label = decision === null ? "undecided" : decision ? "accepted" : "rejected";
  for (const f of state.frames) if (res.frame_ids.includes(f.frame_id)) f.decision = label;
  return res;
}

async function decideCurrent(decision) {
  if (!state.current) return;
  const fid = state.current.frame_id;
  await decide(decision, { frame_ids: [fid] });
  const advance = $("advance").checked && state.index < state.frames.length - 1;
  // a decision filter may drop the frame from the list: reload it, then step on
  if ($("decision-filter").value !== "all") {
    await loadFrames(advance ? state.frames[state.index + 1].frame_id : fid);
    return;
  }
  renderList();
  await show(advance ? state.index + 1 : state.index);
}

async function decideRange(decision) {
  if ($("range-first").value === "" || $("range-last").value === "") return;
  await decide(decision, { first: Number($("range-first").value), last: Number($("range-last").value) });
  await loadFrames();
}

// actions run one after another: a key pressed while the last one is in flight waits for it
let queue = Promise.resolve();
function enqueue(action) {
  queue = queue.then(action).catch((e) => { $("summary").textContent = `error: ${e.message}`; });
  return queue;
}

const KEYS = {
  j: () => show(state.index + 1), ArrowDown: () => show(state.index + 1), ArrowRight: () => show(state.index + 1),
  k: () => show(state.index - 1), ArrowUp: () => show(state.index - 1), ArrowLeft: () => show(state.index - 1),
  a: () => decideCurrent(true), r: () => decideCurrent(false), u: () => decideCurrent(null),
  A: () => decideRange(true), R: () => decideRange(false),
};

function onKey(ev) {
  if (ev.target.tagName === "INPUT" || ev.target.tagName === "SELECT") return;
  if (ev.ctrlKey || ev.metaKey || ev.altKey || !(ev.key in KEYS)) return;
  ev.preventDefault();
  enqueue(KEYS[ev.key]);
}

async function init() {
  state.info = await api("/api/info");
  $("scene").textContent = `· ${state.info.scene_id}`;
  $("selfile").textContent = state.info.selection_file;
  $("selfile2").textContent = state.info.selection_file;
  fillSelect($("sort"), state.info.sort_keys, FIELD_LABELS);
  fillSelect($("label-filter"), state.info.label_states);
  fillSelect($("decision-filter"), state.info.decision_states);
  fillSelect($("field"), state.info.quality_fields, FIELD_LABELS);
  for (const id of ["sort", "desc", "label-filter", "decision-filter", "field", "fmin", "fmax"])
    $(id).addEventListener("change", () => enqueue(() => loadFrames()));
  const on = (id, action) => { $(id).onclick = () => enqueue(action); };
  on("prev", () => show(state.index - 1));
  on("next", () => show(state.index + 1));
  on("accept", () => decideCurrent(true));
  on("reject", () => decideCurrent(false));
  on("clear", () => decideCurrent(null));
  on("range-accept", () => decideRange(true));
  on("range-reject", () => decideRange(false));
  on("range-clear", () => decideRange(null));
  for (const id of ["range-first", "range-last"]) $(id).addEventListener("input", renderList);
  document.addEventListener("keydown", onKey);
  showSummary(state.info.summary);
  await loadFrames();
  document.body.dataset.ready = "1";
}

init().catch((e) => { $("summary").textContent = `error: ${e.message}`; });
