// The image view: one image at full resolution with zoom and pan, its masks and annotations,
// and the editor of a new annotation (add, drag, insert, delete points; undo and redo; width;
// correct; save), with keyboard shortcuts and a `?` sheet listing them.
//
// Two layers: #canvas holds the image and its masks at the image's own resolution (its pixel
// grid is the stored image's) and is scaled by a CSS transform; #overlay is a screen-resolution
// canvas over the viewport where points and centrelines are drawn crisp at any zoom. Every
// position goes through viewport.js, so u, v follow the contract at every zoom.
import { api, fetchBlob, listAll } from "../api.js";
import { paintRle } from "../rle.js";
import {
  centreOn, clampZoom, fitView, hitPoint, imageToScreen, nearestSegment, panBy, screenToImage,
  zoomBy, zoomTo,
} from "../viewport.js";

const CORRECTION_RGB = [0, 200, 255];
const HIT_RADIUS = 8; // CSS px around a point that grab it
const DRAG_THRESHOLD = 4; // CSS px a press may move and still be a click
const WIDTH_MIN = 1;
const WIDTH_MAX = 80;

/** Every shortcut of the view, as the `?` sheet lists them: [keys, what]. */
export const SHORTCUTS = [
  ["Click", "add a point (at the end of the line)"],
  ["Drag a point", "move it"],
  ["Shift + click, double-click", "insert a point on the nearest segment"],
  ["Right-click a point", "delete it"],
  ["Click a point, Delete / Backspace", "delete the selected point (none selected: the last)"],
  ["Ctrl + Z", "undo"],
  ["Ctrl + Shift + Z, Ctrl + Y", "redo"],
  ["[ and ]", "width 1 px narrower / wider"],
  ["Enter", "save the annotation"],
  ["Esc", "close this sheet, else clear the points"],
  ["C", "correct the points (a preview)"],
  ["S", "correct and save: store the annotation and its corrected mask at once"],
  ["M", "show or hide the masks"],
  ["N or Page Down", "next image"],
  ["P or Page Up", "previous image"],
  ["Wheel, pinch, + and -", "zoom (about the cursor)"],
  ["Drag, middle-drag, Alt or Space + drag", "pan (a plain drag on the image, off the points)"],
  ["F", "fit to window"],
  ["1", "1:1 (one image pixel per screen pixel)"],
  ["?", "this sheet"],
];

/** Render the image view of image `iid` of project `pid`. `ui` holds the app's shared helpers;
 * `current()` says whether this view is still the routed one. */
export async function renderImage(ui, pid, iid, current) {
  const { $, el, mount, crumbs, guarded, showError, clearError, toast, colour, css, state } = ui;
  mount("#tpl-image");
  crumbs([["Projects", "#/"], [`project ${pid}`, `#/p/${pid}`], [`image ${iid}`]]);
  let alive = true;
  let imgUrl = null;
  const onKey = (ev) => keydown(ev);
  document.addEventListener("keydown", onKey);
  ui.addCleanup(() => {
    alive = false;
    document.removeEventListener("keydown", onKey);
    if (imgUrl) URL.revokeObjectURL(imgUrl);
  });

  const canvas = $("#canvas");
  const ctx = canvas.getContext("2d");
  const overlay = $("#overlay");
  const octx = overlay.getContext("2d");
  const wrap = $("#viewport");
  const s = {
    project: null, image: null, img: null, masks: [], annotations: [], points: [],
    correction: null, maskLayer: null, correctionLayer: null,
    view: { k: 1, tx: 0, ty: 0 }, fitted: true, selected: -1,
    undoStack: [], redoStack: [],
  };
  state.imageView = s;

  const loaded = await guarded(async () => {
    const [project, image, images] = await Promise.all([
      ui.getProject(pid),
      api(`/projects/${pid}/images/${iid}`),
      state.images.get(pid) ? Promise.resolve(state.images.get(pid)) : listAll(`/projects/${pid}/images`),
    ]);
    state.images.set(pid, images);
    s.project = project;
    s.image = image;
    const { blob } = await fetchBlob(`/projects/${pid}/images/${iid}/file`);
    imgUrl = URL.createObjectURL(blob);
    s.img = await new Promise((resolve, reject) => {
      const im = new Image();
      im.onload = () => resolve(im);
      im.onerror = () => reject(new Error("the image file could not be decoded by the browser"));
      im.src = imgUrl;
    });
    return images;
  });
  if (!loaded || !alive || !current()) return;
  const images = loaded;

  crumbs([["Projects", "#/"], [s.project.name, `#/p/${pid}`], [s.image.file_name]]);
  $("#image-title").textContent = `${s.image.file_name}`;
  const idx = images.findIndex((im) => im.id === iid);
  const prev = images[idx - 1];
  const next = images[idx + 1];
  const prevA = $("#prev-image");
  const nextA = $("#next-image");
  if (prev) prevA.href = `#/p/${pid}/i/${prev.id}`; else prevA.classList.add("disabled");
  if (next) nextA.href = `#/p/${pid}/i/${next.id}`; else nextA.classList.add("disabled");
  /** Go to another image; unsaved points are only left behind when the user says so. */
  function goTo(other) {
    if (!other) return;
    const n = s.points.length;
    if (n && !window.confirm(`Leave this image? Its ${n} unsaved point${n === 1 ? "" : "s"} will be lost.`)) return;
    location.hash = `#/p/${pid}/i/${other.id}`;
  }
  for (const [a, other] of [[prevA, prev], [nextA, next]]) {
    a.addEventListener("click", (ev) => { ev.preventDefault(); goTo(other); });
  }

  const W = s.image.width;
  const H = s.image.height;
  canvas.width = W;
  canvas.height = H;
  canvas.style.width = `${W}px`;
  canvas.style.height = `${H}px`;
  canvas.dataset.width = W;
  canvas.dataset.height = H;

  const cat = $("#category");
  for (const c of s.project.categories) cat.append(el("option", { value: c }, c));

  // ------------------------------------------------------------------------- edit history
  const widthInput = $("#width");
  const opacity = $("#opacity");
  const snapshot = () => ({ points: s.points.map((p) => p.slice()), width: Number(widthInput.value) });
  const same = (a, b) => a.width === b.width && JSON.stringify(a.points) === JSON.stringify(b.points);
  function restore(snap) {
    s.points = snap.points.map((p) => p.slice());
    widthInput.value = String(snap.width);
    $("#width-value").textContent = widthInput.value;
    s.selected = Math.min(s.selected, s.points.length - 1);
    updatePoints();
  }
  /** Make one undoable edit: `fn` changes s.points / the width; nothing is recorded if it
   * changed nothing. */
  function edit(fn, before = snapshot()) {
    fn();
    const after = snapshot();
    if (same(before, after)) { updatePoints(); return; }
    s.undoStack.push(before);
    s.redoStack = [];
    updatePoints();
  }
  function undo() {
    if (!s.undoStack.length) return;
    s.redoStack.push(snapshot());
    restore(s.undoStack.pop());
  }
  function redo() {
    if (!s.redoStack.length) return;
    s.undoStack.push(snapshot());
    restore(s.redoStack.pop());
  }
  const setWidth = (w) => {
    widthInput.value = String(Math.min(WIDTH_MAX, Math.max(WIDTH_MIN, Math.round(w))));
    $("#width-value").textContent = widthInput.value;
  };

  // ------------------------------------------------------------------------- controls
  let widthBefore = null; // the state when a slider drag began: one edit per drag
  widthInput.addEventListener("input", () => {
    if (!widthBefore) widthBefore = { points: s.points.map((p) => p.slice()), width: Number(widthInput.dataset.last || widthInput.value) };
    $("#width-value").textContent = widthInput.value;
    drawOverlay();
  });
  widthInput.addEventListener("change", () => {
    const before = widthBefore || snapshot();
    widthBefore = null;
    edit(() => {}, before);
  });
  opacity.addEventListener("input", () => { $("#opacity-value").textContent = opacity.value; draw(); });
  for (const id of ["#show-masks", "#show-annotations", "#show-correction"]) $(id).addEventListener("change", draw);
  $("#save-annotation").addEventListener("click", (ev) => saveAnnotation(ev.currentTarget));
  $("#undo").addEventListener("click", undo);
  $("#redo").addEventListener("click", redo);
  // The toolbar hands the keys back to the image: Enter saves after a click on Undo, say.
  $("#view-toolbar").addEventListener("click", (ev) => {
    if (ev.target.closest("button") && ev.target.id !== "help-open") canvas.focus({ preventScroll: true });
  });
  $("#clear-points").addEventListener("click", clearPoints);
  $("#correct").addEventListener("click", (ev) => correct(ev.currentTarget));
  $("#correct-save").addEventListener("click", (ev) => correctAndSave(ev.currentTarget));
  $("#zoom-fit").addEventListener("click", () => fit());
  $("#zoom-1").addEventListener("click", () => oneToOne());
  $("#zoom-in").addEventListener("click", () => zoomAbout(2 ** 0.5));
  $("#zoom-out").addEventListener("click", () => zoomAbout(2 ** -0.5));
  $("#help-open").addEventListener("click", () => toggleHelp(true));
  $("#help-close").addEventListener("click", () => toggleHelp(false));
  const helpList = $("#shortcut-list");
  helpList.replaceChildren(...SHORTCUTS.flatMap(([keys, what]) => [el("dt", {}, keys), el("dd", {}, what)]));

  // ------------------------------------------------------------------------- viewport
  /** Viewport position (CSS px) of a pointer event. */
  function local(ev) {
    const r = wrap.getBoundingClientRect();
    return [ev.clientX - r.left - wrap.clientLeft, ev.clientY - r.top - wrap.clientTop];
  }
  function setView(view, fitted = false) {
    s.view = view;
    s.fitted = fitted;
    const { k, tx, ty } = view;
    canvas.style.transform = `translate(${tx}px, ${ty}px) scale(${k})`;
    // Enlarged: each image pixel a sharp square; reduced: smoothed (nearest would alias).
    canvas.style.imageRendering = k * (window.devicePixelRatio || 1) >= 1 ? "pixelated" : "auto";
    wrap.dataset.zoom = String(k);
    $("#zoom-value").textContent = `${Math.round(k * window.devicePixelRatio * 100)} %`;
    showCursor();
    drawOverlay();
  }
  /** Size the viewport: the stage's width, and as tall as the fitted image (within the window). */
  function layout() {
    const cw = wrap.clientWidth;
    const maxH = Math.max(240, window.innerHeight - 190);
    const ch = Math.max(120, Math.min(maxH, Math.floor((cw * H) / W)));
    wrap.style.height = `${ch}px`;
    const dpr = window.devicePixelRatio || 1;
    overlay.width = Math.round(wrap.clientWidth * dpr);
    overlay.height = Math.round(wrap.clientHeight * dpr);
    overlay.style.width = `${wrap.clientWidth}px`;
    overlay.style.height = `${wrap.clientHeight}px`;
  }
  function fit() {
    setView(fitView(W, H, wrap.clientWidth, wrap.clientHeight), true);
  }
  /** Zoom to k (CSS px per image pixel) about viewport position (x, y) (default: the centre). */
  function zoomAt(k, x = wrap.clientWidth / 2, y = wrap.clientHeight / 2) {
    setView(zoomTo(s.view, k, x, y));
  }
  function zoomAbout(factor, x = wrap.clientWidth / 2, y = wrap.clientHeight / 2) {
    setView(zoomBy(s.view, factor, x, y));
  }
  function oneToOne() {
    zoomAt(1 / (window.devicePixelRatio || 1));
  }
  // For tests and the console: exact views.
  s.zoomTo = (k, x, y) => zoomAt(k, x, y);
  s.centreOn = (k, u, v) => setView(centreOn(k, u, v, wrap.clientWidth / 2, wrap.clientHeight / 2));
  s.setView = (view) => setView({ ...view, k: clampZoom(view.k) });
  s.fit = fit;

  wrap.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    // ctrlKey: a trackpad pinch (Chrome sends it as a wheel with ctrlKey); larger steps.
    const unit = ev.deltaMode === 1 ? 16 : ev.deltaMode === 2 ? 400 : 1;
    const factor = Math.exp(-ev.deltaY * unit * (ev.ctrlKey ? 0.01 : 0.0015));
    const [x, y] = local(ev);
    zoomAbout(factor, x, y);
  }, { passive: false });

  // ------------------------------------------------------------------------- pointer
  let spaceDown = false;
  const touches = new Map(); // pointerId -> [x, y]: two touches pinch
  let press = null; // the current press: {mode: "click"|"pan"|"drag"|"pinch", ...}

  wrap.addEventListener("contextmenu", (ev) => {
    ev.preventDefault();
    const [x, y] = local(ev);
    const i = hitPoint(s.view, s.points, x, y, HIT_RADIUS);
    if (i >= 0) deletePoint(i);
  });
  wrap.addEventListener("auxclick", (ev) => ev.preventDefault());

  wrap.addEventListener("pointerdown", (ev) => {
    if (ev.button === 2) return; // the context menu deletes
    ev.preventDefault();
    canvas.focus({ preventScroll: true });
    wrap.setPointerCapture(ev.pointerId);
    const [x, y] = local(ev);
    if (ev.pointerType === "touch") {
      touches.set(ev.pointerId, [x, y]);
      if (touches.size === 2) {
        const [a, b] = [...touches.values()];
        press = { mode: "pinch", dist: Math.hypot(a[0] - b[0], a[1] - b[1]), mid: [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2], view: s.view };
        return;
      }
    }
    if (ev.button === 1 || ev.altKey || spaceDown) {
      press = { mode: "pan", x0: x, y0: y, view: s.view, moved: true };
      wrap.classList.add("panning");
      return;
    }
    const hit = hitPoint(s.view, s.points, x, y, HIT_RADIUS);
    if (hit >= 0 && !ev.shiftKey) {
      s.selected = hit;
      // Keep the grab offset: the point does not jump to the cursor when the drag starts.
      const [u0, v0] = screenToImage(s.view, x, y);
      const [pu, pv] = s.points[hit];
      press = { mode: "drag", index: hit, before: snapshot(), x0: x, y0: y, moved: false, du: pu - u0, dv: pv - v0 };
      drawOverlay();
      return;
    }
    press = { mode: "click", x0: x, y0: y, view: s.view, moved: false, shift: ev.shiftKey };
  });

  let cursor = null; // the pointer's last viewport position
  function showCursor() {
    if (!cursor) return;
    const [u, v] = screenToImage(s.view, ...cursor);
    $("#cursor-info").textContent = `u ${u.toFixed(2)}, v ${v.toFixed(2)} px · zoom ${s.view.k.toFixed(2)} · ${s.points.length} points · ? lists the shortcuts`;
  }
  wrap.addEventListener("pointerleave", () => { cursor = null; });

  wrap.addEventListener("pointermove", (ev) => {
    const [x, y] = local(ev);
    const [u, v] = screenToImage(s.view, x, y);
    cursor = [x, y];
    showCursor();
    if (ev.pointerType === "touch" && touches.has(ev.pointerId)) touches.set(ev.pointerId, [x, y]);
    if (!press) {
      wrap.classList.toggle("over-point", hitPoint(s.view, s.points, x, y, HIT_RADIUS) >= 0);
      return;
    }
    if (press.mode === "pinch" && touches.size === 2) {
      const [a, b] = [...touches.values()];
      const dist = Math.hypot(a[0] - b[0], a[1] - b[1]);
      const mid = [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2];
      const zoomed = zoomBy(press.view, dist / Math.max(1, press.dist), press.mid[0], press.mid[1]);
      setView(panBy(zoomed, mid[0] - press.mid[0], mid[1] - press.mid[1]));
      return;
    }
    const far = Math.hypot(x - press.x0, y - press.y0) > DRAG_THRESHOLD;
    if (press.mode === "click" && far) {
      press.mode = "pan"; // a drag on empty space pans
      wrap.classList.add("panning");
    }
    if (press.mode === "pan") {
      setView(panBy(press.view, x - press.x0, y - press.y0));
    } else if (press.mode === "drag" && (far || press.moved)) {
      press.moved = true;
      s.points[press.index] = [round2(clampU(u + press.du)), round2(clampV(v + press.dv))];
      updatePoints();
    }
  });

  const endPress = (ev) => {
    touches.delete(ev.pointerId);
    const p = press;
    press = null;
    wrap.classList.remove("panning");
    if (!p || ev.type === "pointercancel") {
      if (p?.mode === "drag") restore(p.before);
      return;
    }
    if (p.mode === "drag") {
      if (p.moved) edit(() => {}, p.before);
      return;
    }
    if (p.mode !== "click") return;
    const [u, v] = screenToImage(s.view, p.x0, p.y0).map(round2);
    if (u < -0.5 || v < -0.5 || u > W - 0.5 || v > H - 0.5) return; // outside the image
    if (p.shift && s.points.length >= 2) {
      const seg = nearestSegment(s.points, u, v);
      edit(() => { s.points.splice(seg.index + 1, 0, [u, v]); s.selected = seg.index + 1; });
    } else {
      edit(() => { s.points.push([u, v]); s.selected = s.points.length - 1; });
      lastAdd = { u, v, undo: s.undoStack.length };
    }
  };
  // A double-click inserts on the nearest segment: its first click added a point at the end
  // (its second only selected that point), so that addition is taken back, then inserted.
  let lastAdd = null;
  wrap.addEventListener("dblclick", (ev) => {
    const a = lastAdd;
    lastAdd = null;
    const n = s.points.length;
    if (!a || a.undo !== s.undoStack.length || n < 3) return;
    const [lu, lv] = s.points[n - 1];
    if (lu !== a.u || lv !== a.v) return;
    const before = s.undoStack.pop();
    s.points.pop();
    const seg = nearestSegment(s.points, a.u, a.v);
    edit(() => { s.points.splice(seg.index + 1, 0, [a.u, a.v]); s.selected = seg.index + 1; }, before);
    ev.preventDefault();
  });
  wrap.addEventListener("pointerup", endPress);
  wrap.addEventListener("pointercancel", endPress);

  const clampU = (u) => Math.min(W - 0.5, Math.max(-0.5, u));
  const clampV = (v) => Math.min(H - 0.5, Math.max(-0.5, v));

  // ------------------------------------------------------------------------- keyboard
  const onKeyUp = (ev) => { if (ev.key === " ") { spaceDown = false; wrap.classList.remove("space"); } };
  document.addEventListener("keyup", onKeyUp);
  ui.addCleanup(() => document.removeEventListener("keyup", onKeyUp));

  function keydown(ev) {
    const t = ev.target;
    const typing = t instanceof HTMLTextAreaElement || t.isContentEditable ||
      (t instanceof HTMLInputElement && !["range", "checkbox", "radio", "button"].includes(t.type)) ||
      t instanceof HTMLSelectElement;
    if (typing) return;
    const key = ev.key;
    // Enter and Space on a focused button, link or checkbox are that control's own.
    if ((key === "Enter" || key === " ") && t.closest?.("button, a[href], input, summary")) return;
    const mod = ev.ctrlKey || ev.metaKey;
    const lower = key.length === 1 ? key.toLowerCase() : key;
    let done = true;
    if (mod && lower === "z") { if (ev.shiftKey) redo(); else undo(); }
    else if (mod && lower === "y") redo();
    else if (mod || ev.altKey) done = false; // leave the browser's own shortcuts alone
    else if (key === "?") toggleHelp();
    else if (key === "Escape") { if (!$("#help-sheet").hidden) toggleHelp(false); else clearPoints(); }
    else if (key === "Enter") saveAnnotation($("#save-annotation"));
    else if (key === "Backspace" || key === "Delete") deletePoint(s.selected >= 0 ? s.selected : s.points.length - 1);
    else if (key === "[") edit(() => setWidth(Number(widthInput.value) - 1));
    else if (key === "]") edit(() => setWidth(Number(widthInput.value) + 1));
    else if (lower === "c") correct($("#correct"));
    else if (lower === "s") correctAndSave($("#correct-save"));
    else if (lower === "m") { $("#show-masks").checked = !$("#show-masks").checked; draw(); }
    else if (lower === "n" || key === "PageDown") goTo(next);
    else if (lower === "p" || key === "PageUp") goTo(prev);
    else if (lower === "f") fit();
    else if (key === "1") oneToOne();
    else if (key === "+" || key === "=") zoomAbout(2 ** 0.5);
    else if (key === "-") zoomAbout(2 ** -0.5);
    else if (key === " ") { spaceDown = true; wrap.classList.add("space"); }
    else done = false;
    if (done) ev.preventDefault();
  }

  function toggleHelp(open = $("#help-sheet").hidden) {
    $("#help-sheet").hidden = !open;
    if (open) $("#help-close").focus(); else canvas.focus({ preventScroll: true });
  }

  // ------------------------------------------------------------------------- points
  function deletePoint(i) {
    if (i < 0 || i >= s.points.length) return;
    edit(() => { s.points.splice(i, 1); s.selected = -1; });
  }
  function clearPoints() {
    edit(() => { s.points = []; s.selected = -1; });
    s.correction = null;
    s.correctionLayer = null;
    $("#correct-info").textContent = "";
    delete canvas.dataset.correction;
    draw();
  }
  function updatePoints() {
    $("#point-count").textContent = String(s.points.length);
    canvas.dataset.points = String(s.points.length);
    canvas.dataset.history = `${s.undoStack.length}/${s.redoStack.length}`;
    $("#undo").disabled = !s.undoStack.length;
    $("#redo").disabled = !s.redoStack.length;
    widthInput.dataset.last = widthInput.value;
    showCursor();
    drawOverlay(); // points live on the overlay: a drag never repaints a large image
  }

  async function saveAnnotation(button) {
    if (s.points.length < 2) { showError("An annotation needs at least 2 points: click along the DLO first."); return; }
    await guarded(async () => {
      const body = { category: cat.value, width_px: Number(widthInput.value), points: s.points };
      const res = await api(`/projects/${pid}/images/${iid}/annotations`, { method: "POST", json: body });
      toast(`Annotation ${res.id} saved`);
      clearError();
      clearPoints();
      s.undoStack = []; // the saved annotation is the server's now
      s.redoStack = [];
      updatePoints();
      await loadAnnotations();
    }, button);
  }

  /** Correct and save in one step: the clicked points are stored as an annotation, then that
   * one annotation is corrected by the correct route with `save` (its machine mask is stored
   * with the corrector's provenance; no project-wide job), and the mask shown. */
  async function correctAndSave(button) {
    if (s.points.length < 2) { showError("Correct and save needs at least 2 points: click along the DLO first."); return; }
    const info = $("#correct-info");
    let saved = null;
    await guarded(async () => {
      info.textContent = "Saving…";
      const body = { category: cat.value, width_px: Number(widthInput.value), points: s.points };
      saved = await api(`/projects/${pid}/images/${iid}/annotations`, { method: "POST", json: body });
      clearPoints();
      s.undoStack = []; // the saved annotation is the server's now
      s.redoStack = [];
      updatePoints();
      await loadAnnotations();
      await correctSaved(saved.id, null);
    }, button).finally(() => {
      if (/^(Saving|Correcting)…$/.test(info.textContent)) {
        info.textContent = saved ? `Annotation ${saved.id} is saved, but its mask was not made: use its Correct button to try again.` : "Nothing was saved.";
      }
    });
  }

  /** Correct stored annotation `annId` and store its mask (the correct route with `save`). */
  async function correctSaved(annId, button) {
    const info = $("#correct-info");
    const run = async () => {
      info.textContent = "Correcting…";
      const res = await api(`/projects/${pid}/images/${iid}/correct`, {
        method: "POST",
        json: { annotation_ids: [annId], correction: $("#correct-method").value, save: true },
      });
      const m = (res.masks || [])[0];
      await loadMasks();
      if (!m || !m.rle) {
        info.textContent = `Annotation ${annId} saved; the correction drew no mask (correction ${res.correction}).`;
        showError(`Annotation ${annId} is saved, but its correction drew no mask: are the points on the image?`);
        return;
      }
      info.textContent = `Annotation ${annId} and its mask saved · correction ${res.correction}` +
        (res.model ? ` · model ${res.model}` : "") +
        ` · score ${m.score == null ? "–" : Number(m.score).toFixed(2)} · area ${m.area} px` +
        (typeof res.seconds === "number" ? ` · ${res.seconds.toFixed(2)} s` : "");
      canvas.dataset.savedMask = String(annId);
      toast(`Annotation ${annId} and its mask saved`);
      $("#show-masks").checked = true;
      draw();
    };
    if (button) await guarded(run, button);
    else await run();
  }

  async function correct(button) {
    if (s.points.length < 2) { showError("Correct needs at least 2 points: click along the DLO first."); return; }
    await guarded(async () => {
      $("#correct-info").textContent = "Correcting…";
      const res = await api(`/projects/${pid}/images/${iid}/correct`, {
        method: "POST",
        json: { points: s.points, width_px: Number(widthInput.value), correction: $("#correct-method").value },
      });
      s.correction = res;
      s.correctionLayer = buildLayer(res.masks || [], () => CORRECTION_RGB);
      const info = $("#correct-info");
      info.replaceChildren(
        `${(res.masks || []).length} mask(s) · model ${res.model || "none"}`,
        res.weights_sha256 ? ` · ${res.weights_sha256.slice(0, 10)}…` : "",
        typeof res.seconds === "number" ? ` · ${res.seconds.toFixed(2)} s` : "",
        ...(res.masks || []).map((m) => ` · score ${m.score == null ? "–" : Number(m.score).toFixed(2)}, area ${m.area}`),
      );
      const first = (res.masks || [])[0];
      if (first?.points?.length >= 2) {
        info.append(" ", el("button", { class: "btn small", type: "button", id: "adopt-correction",
          onclick: () => edit(() => { s.points = first.points.map((p) => [round2(p[0]), round2(p[1])]); s.selected = -1; }) },
        "Use corrected points"));
      }
      canvas.dataset.correction = String((res.masks || []).length);
      draw();
    }, button).finally(() => {
      if ($("#correct-info").textContent === "Correcting…") $("#correct-info").textContent = "";
    });
  }

  // ------------------------------------------------------------------------- masks, lists
  function keyOf(m) {
    return m.annotation_id != null ? `a${m.annotation_id}` : m.instance_id != null ? `i${m.instance_id}` : `m${m.id}`;
  }
  const colourIndex = new Map();
  function colourFor(key) {
    if (!colourIndex.has(key)) colourIndex.set(key, colourIndex.size);
    return colour(colourIndex.get(key));
  }

  function buildLayer(masks, pick) {
    const layer = document.createElement("canvas");
    layer.width = W;
    layer.height = H;
    const lctx = layer.getContext("2d");
    const data = lctx.createImageData(W, H);
    for (const m of masks) {
      if (!m.rle) continue;
      try {
        paintRle(data, m.rle, pick(m));
      } catch (err) {
        showError(`mask ${m.id ?? ""} could not be drawn: ${err.message}`);
      }
    }
    lctx.putImageData(data, 0, 0);
    return layer;
  }

  async function loadMasks() {
    const masks = await api(`/projects/${pid}/images/${iid}/masks`);
    if (!alive) return;
    // A person's edit wins over the machine's mask of the same DLO.
    const human = new Set(masks.filter((m) => m.origin === "human").map(keyOf));
    s.masks = masks.filter((m) => m.origin === "human" || !human.has(keyOf(m)));
    s.maskLayer = buildLayer(s.masks, (m) => colourFor(keyOf(m)));
    canvas.dataset.masks = String(s.masks.length);
    const list = $("#mask-list");
    list.replaceChildren();
    for (const m of masks) {
      const rgb = colourFor(keyOf(m));
      list.append(el("li", { dataset: { id: m.id } },
        el("span", { class: "swatch", style: `background:${css(rgb)}` }),
        el("span", {}, `${m.category} · ${m.source} ${m.instance_id ?? m.annotation_id ?? ""}`),
        el("span", { class: "muted small" }, ` ${m.origin}${m.score != null ? " · " + Number(m.score).toFixed(2) : ""} · ${m.area} px${m.model ? " · " + m.model : ""}`),
        el("button", { class: "btn danger small", type: "button", title: "Delete this mask",
          onclick: (ev) => guarded(async () => {
            await api(`/projects/${pid}/masks/${m.id}`, { method: "DELETE" });
            toast(`Mask ${m.id} deleted`);
            await loadMasks();
          }, ev.currentTarget) }, "×"),
      ));
    }
    $("#mask-empty").hidden = masks.length > 0;
    draw();
  }

  async function loadAnnotations() {
    const anns = await listAll(`/projects/${pid}/images/${iid}/annotations`);
    if (!alive) return;
    s.annotations = anns;
    const list = $("#annotation-list");
    list.replaceChildren();
    for (const a of anns) {
      const rgb = colourFor(`a${a.id}`);
      list.append(el("li", { class: "annotation-item", dataset: { id: a.id } },
        el("span", { class: "swatch", style: `background:${css(rgb)}` }),
        el("span", {}, `#${a.id} ${a.category}`),
        el("span", { class: "muted small" }, ` ${a.points.length} pts · ${a.width_px} px`),
        el("button", { class: "btn small correct-annotation", type: "button", title: "Correct this annotation and store its mask",
          onclick: (ev) => correctSaved(a.id, ev.currentTarget) }, "Correct"),
        el("button", { class: "btn danger small delete-annotation", type: "button", title: "Delete this annotation and its masks",
          onclick: (ev) => guarded(async () => {
            await api(`/projects/${pid}/annotations/${a.id}`, { method: "DELETE" });
            toast(`Annotation ${a.id} deleted`);
            await Promise.all([loadAnnotations(), loadMasks()]);
          }, ev.currentTarget) }, "Delete"),
      ));
    }
    $("#annotation-empty").hidden = anns.length > 0;
    canvas.dataset.annotations = String(anns.length);
    draw();
  }

  // ------------------------------------------------------------------------- drawing
  /** The pixel layer (#canvas, image resolution): the image, masks, the correction's mask. */
  function draw() {
    if (!s.img) return;
    ctx.save();
    ctx.globalAlpha = 1;
    ctx.clearRect(0, 0, W, H);
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(s.img, 0, 0);
    const alpha = Number(opacity.value) / 100;
    if ($("#show-masks").checked && s.maskLayer) {
      ctx.globalAlpha = alpha;
      ctx.drawImage(s.maskLayer, 0, 0);
      ctx.globalAlpha = 1;
    }
    if ($("#show-correction").checked && s.correction && s.correctionLayer) {
      ctx.globalAlpha = Math.max(0.25, alpha);
      ctx.drawImage(s.correctionLayer, 0, 0);
      ctx.globalAlpha = 1;
    }
    ctx.restore();
    canvas.dataset.drawn = String(Number(canvas.dataset.drawn || 0) + 1);
    drawOverlay();
  }

  function polyline(points, { stroke, lineWidth }) {
    if (points.length < 1) return;
    octx.beginPath();
    points.forEach(([u, v], i) => {
      const [x, y] = imageToScreen(s.view, u, v);
      if (i) octx.lineTo(x, y); else octx.moveTo(x, y);
    });
    octx.strokeStyle = stroke;
    octx.lineWidth = lineWidth;
    octx.lineJoin = "round";
    octx.lineCap = "round";
    octx.stroke();
  }

  function dots(points, { fill, r, outline, selected = -1 }) {
    points.forEach(([u, v], i) => {
      const [x, y] = imageToScreen(s.view, u, v);
      octx.beginPath();
      octx.arc(x, y, i === selected ? r * 1.5 : r, 0, Math.PI * 2);
      octx.fillStyle = i === selected ? "#ffffff" : fill;
      octx.fill();
      octx.lineWidth = i === selected ? 2.5 : r / 2.5;
      octx.strokeStyle = i === selected ? fill : outline;
      octx.stroke();
    });
  }

  /** The vector layer (#overlay, screen resolution): centrelines and points, crisp at any zoom. */
  function drawOverlay() {
    const dpr = overlay.width / Math.max(1, overlay.clientWidth || 1);
    octx.setTransform(1, 0, 0, 1, 0, 0);
    octx.clearRect(0, 0, overlay.width, overlay.height);
    octx.setTransform(dpr, 0, 0, dpr, 0, 0);
    if ($("#show-annotations").checked) {
      for (const a of s.annotations) {
        const rgb = colourFor(`a${a.id}`);
        polyline(a.points, { stroke: css(rgb, 0.9), lineWidth: 2 });
        dots(a.points, { fill: css(rgb), r: 2.5, outline: "white" });
      }
    }
    const showCorrection = $("#show-correction").checked && s.correction;
    if (s.points.length) {
      // The band shows the width the mask will have; hidden under a correction preview.
      const w = Number(widthInput.value) * s.view.k;
      if (!showCorrection) polyline(s.points, { stroke: "rgba(255, 196, 0, 0.35)", lineWidth: w });
      polyline(s.points, { stroke: "#ffc400", lineWidth: 1.5 });
      dots(s.points, { fill: "#ff3d00", r: 4, outline: "white", selected: s.selected });
    }
    if (showCorrection) {
      for (const m of s.correction.masks || []) {
        if (m.points?.length) {
          polyline(m.points, { stroke: "rgba(0,0,0,0.55)", lineWidth: 4 });
          polyline(m.points, { stroke: css(CORRECTION_RGB), lineWidth: 2 });
        }
      }
    }
  }

  const onResize = () => { layout(); if (s.fitted) fit(); else setView(s.view); };
  window.addEventListener("resize", onResize);
  ui.addCleanup(() => window.removeEventListener("resize", onResize));

  layout();
  fit();
  draw();
  updatePoints();
  await guarded(() => Promise.all([loadAnnotations(), loadMasks()]));
  canvas.dataset.ready = "1";
  canvas.focus({ preventScroll: true });
}

function round2(x) {
  return Math.round(x * 100) / 100;
}
