// The helpers every view shares: the error banner and toast, guarded actions, DOM building,
// mounting a template, breadcrumbs, colours, the cleanup list of the routed view, and the 3D
// view's signed-in link. The shell (app.js) owns the router; views get these through `ui`.
import { api, ApiError } from "./api.js";

export const $ = (sel, root = document) => root.querySelector(sel);

/** The app's state, shared by the views (and exposed for tests as window.dlolab.state). */
export const state = { me: null, projects: new Map(), images: new Map() };

// What the shell does when the API says the token is gone (401): set by app.js.
let onUnauthorized = () => {};
export function setOnUnauthorized(fn) {
  onUnauthorized = fn;
}

// ---------------------------------------------------------------------------------- messages
/** Show an error (ApiError, Error or text) in the banner; 401 sends the user to sign in. */
export function showError(err) {
  const text = err instanceof Error ? err.message : String(err);
  $("#banner-text").textContent = text;
  $("#banner").hidden = false;
  console.error(err);
  if (err instanceof ApiError && err.status === 401 && !$("#login-form")) {
    state.me = null;
    onUnauthorized();
  }
}

export function clearError() {
  $("#banner").hidden = true;
  $("#banner-text").textContent = "";
}

let toastTimer = null;
export function toast(text) {
  const node = $("#toast");
  node.textContent = text;
  node.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { node.hidden = true; }, 2500);
}

/** Run an async UI action: errors go to the banner, the button is disabled meanwhile. */
export async function guarded(fn, button) {
  if (button) button.disabled = true;
  try {
    return await fn();
  } catch (err) {
    showError(err);
    return undefined;
  } finally {
    if (button) button.disabled = false;
  }
}

// ---------------------------------------------------------------------------------- DOM
/** A new element: attrs (class, dataset, on<event> listeners, attributes) and children. */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else if (v !== undefined && v !== null && v !== false) node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) if (c !== null && c !== undefined) node.append(c);
  return node;
}

/** Replace the view with a clone of template `tplId` (e.g. "#tpl-project"). */
export function mount(tplId) {
  $("#view").replaceChildren($(tplId).content.cloneNode(true));
}

/** The breadcrumbs: [[label, href?], ...] (the last one usually without a link). */
export function crumbs(items) {
  const nav = $("#crumbs");
  nav.replaceChildren();
  items.forEach(([label, href], i) => {
    if (i) nav.append(el("span", { class: "sep" }, "/"));
    nav.append(href ? el("a", { href }, label) : el("span", {}, label));
  });
}

/** A distinct colour for index i: [r, g, b] 0..255. */
export function colour(i) {
  const h = ((i * 137.508) % 360) / 360;
  const s = 0.8;
  const l = 0.52;
  const f = (n) => {
    const k = (n + h * 12) % 12;
    const a = s * Math.min(l, 1 - l);
    return Math.round(255 * (l - a * Math.max(-1, Math.min(k - 3, 9 - k, 1))));
  };
  return [f(0), f(8), f(4)];
}
export const css = (rgb, a = 1) => `rgba(${rgb[0]},${rgb[1]},${rgb[2]},${a})`;

// ---------------------------------------------------------------------------------- cleanups
// Everything a view starts (timers, listeners, blob URLs) is undone when the route changes.
const cleanups = [];
export function addCleanup(fn) {
  cleanups.push(fn);
}
export function runCleanups() {
  for (const fn of cleanups.splice(0)) {
    try { fn(); } catch (err) { console.error(err); }
  }
}

// ---------------------------------------------------------------------------------- jobs
/** Follow job `id` (GET /jobs/{id} every `everyMs`), calling `onUpdate(job)` with each read,
 * until it ends -> the ended job; null where `isLive()` turned false first (the page was left,
 * or it follows another job now) or a read failed (said in the error banner). */
export function followJob(id, { onUpdate, isLive = () => true, everyMs = 500 }) {
  return new Promise((resolve) => {
    let timer = null;
    addCleanup(() => { clearTimeout(timer); resolve(null); });
    const tick = async () => {
      if (!isLive()) return resolve(null);
      let job;
      try {
        job = await api(`/jobs/${id}`);
      } catch (err) {
        if (isLive()) showError(err);
        return resolve(null);
      }
      if (!isLive()) return resolve(null);
      onUpdate(job);
      if (job.status === "queued" || job.status === "running") timer = setTimeout(tick, everyMs);
      else resolve(job);
    };
    tick();
  });
}

// ---------------------------------------------------------------------------------- data
export async function getProject(pid) {
  const p = await api(`/projects/${pid}`);
  state.projects.set(pid, p);
  return p;
}

// ---------------------------------------------------------------------------------- 3D view
/** The 3D view's address: ?viewer=<port or URL> overrides the default port 8080. */
export function viewerUrl() {
  const q = new URLSearchParams(location.search).get("viewer");
  if (q) {
    if (/^\d+$/.test(q)) return `${location.protocol}//${location.hostname}:${q}/`;
    return q;
  }
  return `${location.protocol}//${location.hostname || "127.0.0.1"}:8080/`;
}

/** The project the page shows (#/p/<pid>...), or null. */
export function pageProjectId() {
  const m = /^#\/p\/(\d+)/.exec(location.hash || "");
  return m ? +m[1] : null;
}

/** Open the 3D view signed in as this user, on `target` ({project_id} or {session_id}; none:
 * just signed in): a single-use ticket valid for a minute (POST /viewer/tickets), never the
 * token. The tab opens at once (inside the click) and goes to the ticket's URL when it comes. */
export async function openIn3D(target = {}) {
  const tab = window.open("about:blank", "_blank");
  if (tab) tab.opener = null;
  try {
    const { url } = await api("/viewer/tickets", { method: "POST", json: target });
    if (tab) tab.location.href = url;
    else location.assign(url);
  } catch (err) {
    if (tab) tab.close();
    throw err;
  }
}

/** What a view module gets from the app: the shared helpers and its cleanup list. */
export const ui = {
  $, el, mount, crumbs, guarded, showError, clearError, toast, colour, css, getProject, state,
  addCleanup, openIn3D, followJob,
};
