// bptdata review: the grid, the filters, the keyboard flow and the decisions.
// Every request carries the run's token; decisions go to POST /api/decide, which appends them
// to the dataset's review.jsonl before it answers.
"use strict";
(function () {
  const TOKEN = document.body.dataset.token;
  const $ = (id) => document.getElementById(id);
  const state = { offset: 0, limit: 60, total: 0, items: [], sel: 0, history: [], open: null };
  const viewer = new window.MeshViewer($("canvas"));

  function api(path, opts) {
    opts = opts || {};
    opts.headers = Object.assign({ "X-Review-Token": TOKEN }, opts.headers || {});
    return fetch(path, opts).then((r) => {
      if (r.ok) return r;
      return r.json().then((j) => { throw new Error(j.error || r.statusText); },
                           () => { throw new Error(r.statusText); });
    });
  }

  function showError(e) { $("error").textContent = e ? String(e.message || e) : ""; }

  function query() {
    const q = new URLSearchParams();
    const pairs = [["reason", "f-reason"], ["folder", "f-folder"], ["min", "f-min"],
                   ["max", "f-max"], ["status", "f-status"]];
    for (const [k, id] of pairs) if ($(id).value !== "") q.set(k, $(id).value);
    q.set("offset", state.offset);
    q.set("limit", state.limit);
    return q.toString();
  }

  function showCounts(all) {
    const done = all.keep + all.reject;
    $("counts").textContent = `decided ${done} of ${done + all.undecided}: ` +
      `${all.keep} keep, ${all.reject} reject`;
  }

  function fmt(x, digits) { return x === null || x === undefined ? "?" : x.toFixed(digits); }

  function card(it, k) {
    const el = document.createElement("div");
    el.className = "card" + (it.decision ? " " + it.decision : "");
    el.dataset.id = it.id;
    el.dataset.k = k;
    const reject = it.reason !== "kept";
    el.innerHTML = `<span class="badge"></span><img alt=""><div class="src"></div>
      <div class="meta"></div><div class="reason"></div><div class="detail"></div>`;
    el.querySelector(".badge").textContent = it.decision;
    el.querySelector(".src").textContent = it.source;
    el.querySelector(".meta").textContent =
      `faces ${it.faces} · tokens ${it.tokens === null ? "…" : it.tokens} · score ${fmt(it.quality, 3)}`;
    const r = el.querySelector(".reason");
    r.textContent = reject ? "rejected: " + it.reason : (it.overrode ? "kept over " + it.overrode : "kept");
    r.classList.toggle("kept", !reject);
    el.querySelector(".detail").textContent = it.detail;
    if (it.note) el.title = "note: " + it.note;
    el.addEventListener("click", () => { select(k); openViewer(); });
    return el;
  }

  // thumbnails: a few at a time, in grid order, so the first row shows first
  let thumbQueue = [], thumbBusy = 0, generation = 0;
  function pumpThumbs() {
    while (thumbBusy < 4 && thumbQueue.length) {
      const [el, it, gen] = thumbQueue.shift();
      thumbBusy++;
      api(`/api/thumb/${it.id}`).then((r) => r.json()).then((j) => {
        if (gen !== generation) return;
        el.querySelector("img").src = "data:image/png;base64," + j.png;
        it.tokens = j.tokens;
        el.querySelector(".meta").textContent =
          `faces ${it.faces} · tokens ${j.tokens} · score ${fmt(it.quality, 3)}`;
      }).catch((e) => { el.querySelector("img").alt = String(e.message || e); })
        .finally(() => { thumbBusy--; pumpThumbs(); });
    }
  }

  function render() {
    generation++;
    thumbQueue = [];
    const grid = $("grid");
    grid.textContent = "";
    state.items.forEach((it, k) => {
      const el = card(it, k);
      grid.appendChild(el);
      thumbQueue.push([el, it, generation]);
    });
    pumpThumbs();
    const end = Math.min(state.offset + state.items.length, state.total);
    $("range").textContent = state.total ? `${state.offset + 1}–${end} of ${state.total}` : "none";
    select(Math.min(state.sel, Math.max(0, state.items.length - 1)));
  }

  function load(sel) {
    return api("/api/page?" + query()).then((r) => r.json()).then((j) => {
      state.total = j.total;
      state.items = j.items;
      state.sel = sel === "last" ? j.items.length - 1 : (sel || 0);
      showCounts(j.all);
      render();
      showError(null);
    }).catch(showError);
  }

  function select(k) {
    const cards = $("grid").children;
    if (!cards.length) return;
    k = Math.max(0, Math.min(cards.length - 1, k));
    if (cards[state.sel]) cards[state.sel].classList.remove("selected");
    state.sel = k;
    cards[k].classList.add("selected");
    cards[k].scrollIntoView({ block: "nearest" });
  }

  function move(step) {
    const k = state.sel + step;
    if (k >= state.items.length && state.offset + state.items.length < state.total) {
      state.offset += state.limit;
      return load(0);
    }
    if (k < 0 && state.offset > 0) {
      state.offset = Math.max(0, state.offset - state.limit);
      return load("last");
    }
    select(k);
    if (state.open !== null) openViewer();
    return Promise.resolve();
  }

  // decisions are sent one after another, so the file gets them in the order they were made
  let sending = Promise.resolve();
  function decide(it, decision, record) {
    if (record) state.history.push([it, it.decision || "clear"]);
    const note = record ? $("note").value : "";
    if (record) $("note").value = "";
    const send = () => api("/api/decide", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ id: it.id, decision: decision, note: note }),
    }).then((r) => r.json()).then((j) => {
      it.decision = decision === "clear" ? "" : decision;
      const el = $("grid").querySelector(`.card[data-id="${it.id}"]`);
      if (el) {
        el.classList.remove("keep", "reject");
        if (it.decision) el.classList.add(it.decision);
        el.querySelector(".badge").textContent = it.decision;
      }
      showCounts(j.all);
      showError(null);
    }).catch(showError);
    sending = sending.then(send);
    return sending;
  }

  function decideSelected(decision) {
    const it = state.items[state.sel];
    if (!it) return;
    decide(it, decision, true);
    move(1); // at once: the next key acts on the next card while this decision is sent
  }

  function undo() {
    const last = state.history.pop();
    if (!last) return;
    const [it, before] = last;
    decide(it, before, false).then(() => {
      const k = state.items.indexOf(it);
      if (k >= 0) select(k);
    });
  }

  function openViewer() {
    const it = state.items[state.sel];
    if (!it) return;
    state.open = it.id;
    $("viewer").hidden = false;
    $("viewer-title").textContent = it.source;
    $("viewer-info").textContent = viewer.supported ? "loading…" : "this browser has no WebGL 2";
    api(`/api/mesh/${it.id}`).then((r) => r.arrayBuffer()).then((buf) => {
      if (state.open !== it.id) return;
      viewer.show(buf);
      $("viewer-info").textContent = `${viewer.faces} faces, ${viewer.vertices} vertices · ` +
        `drag to orbit, wheel to zoom · ${it.reason}${it.detail ? ": " + it.detail : ""}`;
      $("viewer").dataset.loaded = String(it.id);
    }).catch((e) => { $("viewer-info").textContent = String(e.message || e); });
  }

  function closeViewer() {
    state.open = null;
    $("viewer").hidden = true;
    delete $("viewer").dataset.loaded;
  }

  function toggleWire() {
    viewer.setWireframe(!viewer.wireframe);
    $("wire").classList.toggle("on", viewer.wireframe);
    $("viewer").dataset.wireframe = String(viewer.wireframe);
  }

  document.addEventListener("keydown", (e) => {
    if (e.target.closest && e.target.closest("input, select, textarea")) return;
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    const keys = {
      k: () => decideSelected("keep"), x: () => decideSelected("reject"),
      r: () => decideSelected("reject"), u: undo,
      n: () => move(1), ArrowRight: () => move(1), p: () => move(-1), ArrowLeft: () => move(-1),
      Enter: openViewer, v: openViewer, w: toggleWire, Escape: closeViewer,
      c: () => $("note").focus(),
    };
    const fn = keys[e.key];
    if (fn) { e.preventDefault(); fn(); }
  });
  $("filters").addEventListener("change", (e) => {
    if (e.target.id === "note") return;
    state.offset = 0;
    load(0);
  });
  $("filters").addEventListener("submit", (e) => e.preventDefault());
  $("note").addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === "Escape") { e.preventDefault(); $("note").blur(); }
  });
  $("prev").addEventListener("click", () => { state.offset = Math.max(0, state.offset - state.limit); load(0); });
  $("next").addEventListener("click", () => {
    if (state.offset + state.limit < state.total) { state.offset += state.limit; load(0); }
  });
  $("wire").addEventListener("click", toggleWire);
  $("close").addEventListener("click", closeViewer);
  window.addEventListener("resize", () => viewer.draw());

  // the filters' choices, kept as they are while the options are rebuilt
  function options(id, values, label) {
    const sel = $(id), keep = sel.value;
    while (sel.options.length > 1) sel.remove(1);
    for (const v of values) {
      const o = document.createElement("option");
      o.value = v; o.textContent = label(v);
      sel.appendChild(o);
    }
    sel.value = values.includes(keep) ? keep : "";
  }

  function applyMeta(m) {
    const reading = m.complete ? "" : ` · reading the dataset: ${m.shards_read} of ${m.shards} shards`;
    $("dataset").textContent = `${m.dataset} · ${m.items} meshes · threshold ${m.threshold}${reading}`;
    $("dataset").dataset.complete = String(m.complete);
    options("f-reason", Object.keys(m.reasons), (r) => `${r} (${m.reasons[r]})`);
    options("f-folder", m.folders, (f) => f);
    showCounts(m.all);
    if (m.error) showError(m.error);
  }

  // while the server still reads the shards, the grid shows what is read; once all is read
  // it is shown again in the full order
  function watchProgress() {
    setTimeout(() => {
      api("/api/meta").then((r) => r.json()).then((m) => {
        applyMeta(m);
        if (m.complete) return load(state.sel);
        watchProgress();
      }).catch(showError);
    }, 1000);
  }

  api("/api/meta").then((r) => r.json()).then((m) => {
    applyMeta(m);
    if (!m.complete) watchProgress();
    return load(0);
  }).catch(showError);
})();
