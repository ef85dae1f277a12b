// dlolab annotators' app: sign-in (name + password, or a token), projects, images, label jobs,
// 2D annotation with masks, and the admins' users panel.
import {
  api, download, fetchBlob, formatDetail, getSignInTokenId, getToken, listAll, setToken, ApiError,
} from "./api.js";
import { countsFromString, countsToString, decodeRle } from "./rle.js";
import { renderImage } from "./views/image.js";

const $ = (sel, root = document) => root.querySelector(sel);
const view = $("#view");

// Everything a view starts (timers, listeners, blob URLs) is undone when the route changes.
let cleanups = [];
let routeSeq = 0;
const state = { me: null, projects: new Map(), images: new Map() };

// Exposed for tests and the console.
window.dlolab = { state, decodeRle, countsFromString, countsToString };

// ---------------------------------------------------------------------------------- messages
/** Show an error (ApiError, Error or text) in the banner; 401 sends the user to sign in. */
function showError(err) {
  const text = err instanceof Error ? err.message : String(err);
  $("#banner-text").textContent = text;
  $("#banner").hidden = false;
  console.error(err);
  if (err instanceof ApiError && err.status === 401 && !$("#login-form")) {
    state.me = null;
    renderAuth();
    renderLogin();
  }
}

function clearError() {
  $("#banner").hidden = true;
  $("#banner-text").textContent = "";
}

let toastTimer = null;
function toast(text) {
  const el = $("#toast");
  el.textContent = text;
  el.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { el.hidden = true; }, 2500);
}

/** Run an async UI action: errors go to the banner, the button is disabled meanwhile. */
async function guarded(fn, button) {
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

window.addEventListener("unhandledrejection", (ev) => showError(ev.reason));
$("#banner-close").addEventListener("click", clearError);

// ---------------------------------------------------------------------------------- helpers
function el(tag, attrs = {}, ...children) {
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

function mount(tplId) {
  view.replaceChildren($(tplId).content.cloneNode(true));
}

function crumbs(items) {
  const nav = $("#crumbs");
  nav.replaceChildren();
  items.forEach(([label, href], i) => {
    if (i) nav.append(el("span", { class: "sep" }, "/"));
    nav.append(href ? el("a", { href }, label) : el("span", {}, label));
  });
}

/** A distinct colour for index i: [r, g, b] 0..255. */
function colour(i) {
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
const css = (rgb, a = 1) => `rgba(${rgb[0]},${rgb[1]},${rgb[2]},${a})`;

function viewerUrl() {
  const q = new URLSearchParams(location.search).get("viewer");
  if (q) {
    if (/^\d+$/.test(q)) return `${location.protocol}//${location.hostname}:${q}/`;
    return q;
  }
  return `${location.protocol}//${location.hostname || "127.0.0.1"}:8080/`;
}
$("#viewer-link").href = viewerUrl();

/** The project the page shows (#/p/<pid>...), or null. */
function pageProjectId() {
  const m = /^#\/p\/(\d+)/.exec(location.hash || "");
  return m ? +m[1] : null;
}

/** Open the 3D view signed in as this user, on `target` ({project_id} or {session_id}; none:
 * just signed in): a single-use ticket valid for a minute (POST /viewer/tickets), never the
 * token. The tab opens at once (inside the click) and goes to the ticket's URL when it comes. */
async function openIn3D(target = {}) {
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

$("#viewer-link").addEventListener("click", (ev) => {
  if (!getToken()) return; // not signed in: the link opens the view's own sign-in
  ev.preventDefault();
  const pid = pageProjectId();
  guarded(() => openIn3D(pid != null ? { project_id: pid } : {}));
});

// ---------------------------------------------------------------------------------- auth
function renderAuth() {
  const who = $("#whoami");
  if (state.me) {
    who.textContent = `${state.me.name} · ${state.me.role}`;
    who.hidden = false;
    $("#logout").hidden = false;
    $("#logout").title = getSignInTokenId() != null
      ? "Sign out: this sign-in's token is revoked"
      : "Sign out: the pasted token is forgotten in this browser (it stays valid)";
  } else {
    who.hidden = true;
    $("#logout").hidden = true;
  }
  $("#users-link").hidden = !(state.me && state.me.role === "admin");
}

/** Forget the token; one made by a password sign-in is revoked first (DELETE of the caller's
 * own token), so it cannot be used again from a copy. A pasted token is only forgotten: it may
 * be a script's. */
async function signOut() {
  const tokenId = getSignInTokenId();
  if (tokenId != null && getToken()) {
    try {
      await api(`/users/me/tokens/${tokenId}`, { method: "DELETE" });
    } catch (err) {
      // an expired or already revoked token: there is nothing left to revoke
      if (!(err instanceof ApiError && err.status === 401)) {
        showError(err);
        return;
      }
    }
  }
  setToken("");
  state.me = null;
  renderAuth();
  clearError();
  toast("Signed out");
  location.hash = "#/";
  route();
}

$("#logout").addEventListener("click", () => guarded(signOut, $("#logout")));

/** Signed in with this token (and `me`): store it, then show where the user was going. */
function signedIn(token, me, signInTokenId = null) {
  setToken(token, signInTokenId);
  state.me = me;
  clearError();
  renderAuth();
  toast(`Signed in as ${me.name}`);
  if (location.hash === "#/login" || !location.hash) location.hash = "#/";
  route();
}

function renderLogin() {
  runCleanups();
  crumbs([["Sign in"]]);
  mount("#tpl-login");
  const name = $("#login-name");
  const password = $("#login-password");
  const error = $("#login-error");
  name.focus();
  $("#password-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    error.hidden = true;
    const button = $("#password-login-btn");
    button.disabled = true;
    try {
      const body = { name: name.value.trim(), password: password.value };
      const signed = await api("/auth/login", { method: "POST", json: body, token: "" });
      const me = await api("/users/me", { token: signed.token });
      signedIn(signed.token, me, signed.token_id);
    } catch (err) {
      // the API's own words: "wrong user name or password", "too many failed sign-ins ..."
      error.textContent = err instanceof ApiError
        ? formatDetail(err.detail) || err.message
        : String(err.message || err);
      error.hidden = false;
      password.select();
    } finally {
      button.disabled = false;
    }
  });
  const input = $("#token-input");
  $("#login-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const token = input.value.trim();
    if (!token) return;
    await guarded(async () => {
      const me = await api("/users/me", { token });
      signedIn(token, me);
    }, $("#login-btn"));
  });
}

// ---------------------------------------------------------------------------------- router
function runCleanups() {
  for (const fn of cleanups.splice(0)) {
    try { fn(); } catch (err) { console.error(err); }
  }
}

async function route() {
  const seq = ++routeSeq;
  runCleanups();
  if (!getToken()) {
    renderLogin();
    return;
  }
  if (!state.me) {
    try {
      state.me = await api("/users/me");
      renderAuth();
    } catch (err) {
      if (err instanceof ApiError && err.status === 401) setToken("");
      showError(err);
      renderLogin();
      return;
    }
  }
  if (seq !== routeSeq) return;
  const hash = location.hash || "#/";
  let m;
  if ((m = /^#\/p\/(\d+)\/i\/(\d+)$/.exec(hash))) {
    return renderImage(viewUi, +m[1], +m[2], () => seq === routeSeq);
  }
  if ((m = /^#\/p\/(\d+)$/.exec(hash))) return renderProject(+m[1], seq);
  if (hash === "#/users") return renderUsers(seq);
  return renderProjects(seq);
}
window.addEventListener("hashchange", route);

// ---------------------------------------------------------------------------------- projects
async function renderProjects(seq) {
  crumbs([["Projects"]]);
  mount("#tpl-projects");
  const list = $("#project-list");
  const load = async () => {
    const projects = await listAll("/projects");
    if (seq !== routeSeq) return;
    list.replaceChildren();
    for (const p of projects) {
      state.projects.set(p.id, p);
      list.append(el("li", { class: "project-item", dataset: { id: p.id } },
        el("a", { href: `#/p/${p.id}`, class: "project-link" }, p.name),
        el("span", { class: "tags" }, ...p.categories.map((c) => el("span", { class: "tag" }, c))),
        el("span", { class: "muted small" }, p.description || ""),
      ));
    }
    $("#project-empty").hidden = projects.length > 0;
  };
  $("#project-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const name = $("#project-name").value.trim();
    const categories = $("#project-categories").value.split(",").map((s) => s.trim()).filter(Boolean);
    const description = $("#project-description").value.trim();
    await guarded(async () => {
      const body = { name, description };
      if (categories.length) body.categories = categories;
      const p = await api("/projects", { method: "POST", json: body });
      toast(`Project “${p.name}” created`);
      location.hash = `#/p/${p.id}`;
    }, $("#project-create"));
  });
  await guarded(load);
}

// ---------------------------------------------------------------------------------- users
/** The admins' panel: every user (name, role, whether they have a password), a new user (with
 * an optional password; their first token is shown once), a user's new password. */
async function renderUsers(seq) {
  crumbs([["Users"]]);
  mount("#tpl-users");
  if (!state.me || state.me.role !== "admin") {
    $("#view").replaceChildren(el("section", { class: "card narrow", dataset: { page: "users" } },
      el("h1", {}, "Users"), el("p", { class: "muted" }, "Only admins manage users.")));
    return;
  }
  const rows = $("#user-rows");
  const pick = $("#setpw-user");
  const choose = (uid) => {
    pick.value = String(uid);
    $("#setpw-password").focus();
  };
  const load = async () => {
    const users = await listAll("/users");
    if (seq !== routeSeq) return;
    const chosen = pick.value;
    rows.replaceChildren();
    pick.replaceChildren();
    for (const u of users) {
      rows.append(el("tr", { dataset: { id: u.id, name: u.name } },
        el("td", { class: "user-name" }, u.name),
        el("td", {}, el("span", { class: "pill" }, u.role)),
        el("td", { class: "user-password" }, u.has_password ? "yes" : el("span", { class: "muted" }, "no")),
        el("td", {}, el("button", {
          class: "btn small", type: "button", title: `Set ${u.name}'s password`,
          onclick: () => choose(u.id),
        }, "Set password"))));
      pick.append(el("option", { value: u.id }, `${u.name} (${u.role})`));
    }
    if (chosen) pick.value = chosen;
  };
  $("#user-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    await guarded(async () => {
      const body = { name: $("#user-name").value.trim(), role: $("#user-role").value };
      const password = $("#user-password").value;
      if (password) body.password = password;
      const made = await api("/users", { method: "POST", json: body });
      $("#user-form").reset();
      $("#new-user-name").textContent = made.name;
      $("#new-user-token").value = made.token;
      $("#new-user").hidden = false;
      toast(`User “${made.name}” created`);
      await load();
    }, $("#user-create"));
  });
  $("#new-user-copy").addEventListener("click", async () => {
    const field = $("#new-user-token");
    field.select();
    try {
      await navigator.clipboard.writeText(field.value);
      toast("Token copied");
    } catch {
      toast("Select the token and copy it (Ctrl-C)");
    }
  });
  $("#setpw-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    await guarded(async () => {
      const uid = Number(pick.value);
      const password = $("#setpw-password").value;
      await api(`/users/${uid}/password`, { method: "PUT", json: { password } });
      $("#setpw-password").value = "";
      const name = pick.selectedOptions[0]?.textContent || `user ${uid}`;
      toast(`Password set for ${name}`);
      await load();
    }, $("#setpw-btn"));
  });
  await guarded(load);
}

async function getProject(pid) {
  const p = await api(`/projects/${pid}`);
  state.projects.set(pid, p);
  return p;
}

// ---------------------------------------------------------------------------------- project
async function renderProject(pid, seq) {
  mount("#tpl-project");
  crumbs([["Projects", "#/"], [`project ${pid}`]]);
  const blobUrls = [];
  let alive = true;
  let pollTimer = null;
  cleanups.push(() => {
    alive = false;
    clearTimeout(pollTimer);
    blobUrls.forEach((u) => URL.revokeObjectURL(u));
  });

  const project = await guarded(() => getProject(pid));
  if (!project || seq !== routeSeq) return;
  $("#project-title").textContent = project.name;
  crumbs([["Projects", "#/"], [project.name]]);
  $("#project-3d").addEventListener("click", () =>
    guarded(() => openIn3D({ project_id: pid }), $("#project-3d")));

  async function loadStats(nImages) {
    const [anns, inst] = await Promise.all([
      listAll(`/projects/${pid}/annotations`),
      api(`/projects/${pid}/instances?limit=1`),
    ]);
    const perImage = new Map();
    for (const a of anns) perImage.set(a.image_id, (perImage.get(a.image_id) || 0) + 1);
    const stats = $("#project-stats");
    stats.replaceChildren(
      el("span", { class: "stat", id: "stat-images" }, el("b", {}, String(nImages)), " images"),
      el("span", { class: "stat", id: "stat-instances" }, el("b", {}, String(inst.total)), " 3D instances"),
      el("span", { class: "stat", id: "stat-annotations" }, el("b", {}, String(anns.length)), " 2D annotations"),
      el("span", { class: "tags" }, ...project.categories.map((c) => el("span", { class: "tag" }, c))),
    );
    return perImage;
  }

  // The gallery: one page of images at a time, each a small cached JPEG from the thumbnail
  // route (fetched with the token as a blob), never the full-size file.
  const PAGE = 48;
  const THUMB_SIZE = 256;
  let galleryOffset = 0;
  let galleryBlobs = [];
  const dropGalleryBlobs = () => { galleryBlobs.forEach((u) => URL.revokeObjectURL(u)); galleryBlobs = []; };
  cleanups.push(dropGalleryBlobs);

  async function loadImages() {
    const page = await api(`/projects/${pid}/images?offset=${galleryOffset}&limit=${PAGE}`);
    if (!alive) return;
    if (page.total > 0 && galleryOffset >= page.total) {
      galleryOffset = Math.max(0, Math.floor((page.total - 1) / PAGE) * PAGE);
      return loadImages();
    }
    const images = page.items;
    state.images.delete(pid); // the image view lists every image itself (prev / next)
    const perImage = await loadStats(page.total);
    if (!alive) return;
    const grid = $("#image-grid");
    const gen = (grid.dataset.gen = String(Number(grid.dataset.gen || 0) + 1));
    dropGalleryBlobs();
    grid.replaceChildren();
    grid.dataset.offset = String(galleryOffset);
    grid.dataset.total = String(page.total);
    $("#image-empty").hidden = page.total > 0;
    const pager = $("#image-pager");
    pager.hidden = page.total <= PAGE;
    const first = page.total ? galleryOffset + 1 : 0;
    const last = galleryOffset + images.length;
    $("#image-range").textContent = page.total
      ? `${first}–${last} of ${page.total} image${page.total === 1 ? "" : "s"}`
      : "";
    $("#image-prev").disabled = galleryOffset <= 0;
    $("#image-next").disabled = last >= page.total;
    const thumbs = [];
    for (const im of images) {
      const img = el("img", { alt: im.file_name, loading: "lazy" });
      const n = perImage.get(im.id) || 0;
      grid.append(el("a", { class: "thumb", href: `#/p/${pid}/i/${im.id}`, dataset: { id: im.id } },
        el("div", { class: "thumb-img" }, img),
        el("div", { class: "thumb-meta" },
          el("span", { class: "thumb-name", title: im.file_name }, im.file_name),
          el("span", { class: "muted small" }, `${im.width}×${im.height} · ${n} annotation${n === 1 ? "" : "s"}`,
            im.camera_id ? " · posed" : ""),
        )));
      thumbs.push([im, img]);
    }
    // Thumbnails need the Authorization header: fetch as blobs, a few at a time.
    let next = 0;
    const stale = () => !alive || grid.dataset.gen !== gen;
    const worker = async () => {
      while (!stale() && next < thumbs.length) {
        const [im, img] = thumbs[next++];
        try {
          const { blob } = await fetchBlob(`/projects/${pid}/images/${im.id}/thumbnail?size=${THUMB_SIZE}`);
          if (stale()) return;
          const url = URL.createObjectURL(blob);
          galleryBlobs.push(url);
          img.src = url;
        } catch (err) {
          if (!stale()) {
            img.replaceWith(el("span", { class: "muted small thumb-missing" },
              err instanceof ApiError && err.status === 410 ? "file gone" : "no thumbnail"));
            showError(err);
          }
        }
      }
    };
    await Promise.all([worker(), worker(), worker(), worker()]);
  }
  // (loadImages sets the buttons' disabled state: guarded is not given them to re-enable)
  $("#image-prev").addEventListener("click", () => {
    galleryOffset = Math.max(0, galleryOffset - PAGE);
    guarded(loadImages);
  });
  $("#image-next").addEventListener("click", () => {
    galleryOffset += PAGE;
    guarded(loadImages);
  });

  // upload (the file input, or files dropped on the upload card)
  const uploadForm = $("#upload-form");
  uploadForm.addEventListener("dragover", (ev) => { ev.preventDefault(); uploadForm.classList.add("drop"); });
  uploadForm.addEventListener("dragleave", () => uploadForm.classList.remove("drop"));
  uploadForm.addEventListener("drop", (ev) => {
    ev.preventDefault();
    uploadForm.classList.remove("drop");
    const files = [...ev.dataTransfer.files].filter((f) => /^image\/(png|jpeg)$/.test(f.type));
    if (!files.length) { showError("Drop PNG or JPEG files to upload them."); return; }
    upload(files);
  });
  uploadForm.addEventListener("submit", (ev) => {
    ev.preventDefault();
    upload([...$("#upload-files").files]);
  });
  async function upload(files) {
    const meta = $("#upload-meta").value.trim();
    if (meta) {
      try { JSON.parse(meta); } catch (err) { showError(`meta is not valid JSON: ${err.message}`); return; }
    }
    const status = $("#upload-status");
    await guarded(async () => {
      let done = 0;
      for (const f of files) {
        status.textContent = `Uploading ${f.name} (${done + 1}/${files.length})…`;
        const form = new FormData();
        form.append("file", f, f.name);
        if (meta) form.append("meta", meta);
        await api(`/projects/${pid}/images`, { method: "POST", form });
        done += 1;
      }
      status.textContent = `Uploaded ${done} image${done === 1 ? "" : "s"}.`;
      $("#upload-files").value = "";
      toast(status.textContent);
      await loadImages();
    }, $("#upload-btn")).finally(() => {
      if (status.textContent.startsWith("Uploading")) status.textContent = "Upload stopped.";
    });
  }

  // jobs
  function showJob(job) {
    const box = $("#job-box");
    box.hidden = false;
    box.dataset.status = job.status;
    box.dataset.jobId = job.id;
    const pct = Math.round((job.status === "succeeded" ? 1 : job.progress || 0) * 100);
    const bar = $("#job-bar");
    bar.style.width = `${pct}%`;
    bar.className = `progress-bar ${job.status}`;
    bar.setAttribute("aria-valuenow", String(pct));
    const pill = $("#job-status");
    pill.textContent = job.status;
    pill.className = `pill ${job.status}`;
    $("#job-progress").textContent = `${pct}%`;
    $("#job-message").textContent = `job ${job.id}${job.message ? " · " + job.message : ""}`;
    const errBox = $("#job-error");
    const failed = job.status === "failed" || job.status === "cancelled";
    errBox.hidden = !(job.error || failed);
    errBox.textContent = job.error
      ? `${job.status === "cancelled" ? "Cancelled" : "Failed"}: ${job.error}`
      : failed ? (job.status === "cancelled" ? "Cancelled." : "Failed (no reason given).") : "";
    const active = job.status === "queued" || job.status === "running";
    $("#job-cancel").hidden = !active;
    $("#job-cancel").dataset.jobId = String(job.id);
    const res = $("#job-result");
    const words = job.kind && job.kind !== "label" ? [] : resultWords(job);
    res.hidden = !words.length;
    res.replaceChildren(...words.map((w) => el("div", {}, w)));
  }

  /** A label job's result in words: images, masks, the correction used, the refinement (its
   * largest pose correction), a fallback and why. */
  function resultWords(job) {
    const r = job.result || {};
    if (job.status !== "succeeded" || r.images === undefined) return [];
    const plural = (n, w) => `${n} ${w}${n === 1 ? "" : "s"}`;
    const out = [`${plural(r.images, "image")}, ${plural(r.masks ?? 0, "mask")} in ${Number(r.seconds ?? 0).toFixed(1)} s.`];
    let corr = `Correction: ${r.correction ?? "?"}`;
    if (r.correction_requested && r.correction_requested !== r.correction) {
      corr += ` (asked for ${r.correction_requested}: no corrector could be loaded)`;
    }
    if (r.model) corr += ` · model ${r.model}`;
    out.push(corr + ".");
    const f = r.refinement || {};
    if (r.refined && Object.keys(f).length) {
      const mm = Number(f.max_view_correction_mm ?? 0);
      const deg = Number(f.max_view_correction_deg ?? 0);
      out.push(`Refined across ${plural(f.views ?? 0, "view")} in ${plural(f.rounds ?? 0, "round")}` +
        `; largest pose correction ${mm.toFixed(1)} mm / ${deg.toFixed(2)}°` +
        (f.median_view_rms_px != null ? `; median view error ${Number(f.median_view_rms_px).toFixed(2)} px` : "") +
        (f.inlier_fraction != null ? `; ${Math.round(100 * f.inlier_fraction)} % inliers` : "") +
        (f.polished ? "; polished by the CNN." : "; tube masks."));
      if (f.fallback) out.push(`Fallback: ${f.fallback} (the refinement was not used; each view got its own CNN correction).`);
    } else {
      out.push(job.params?.refine === false ? "No refinement (turned off)."
        : r.correction !== "cnn" ? "No refinement (it needs the cnn correction)."
        : "No refinement (it needs posed images with a camera, and 3D instances).");
    }
    return out;
  }

  $("#job-cancel").addEventListener("click", (ev) => guarded(async () => {
    const id = ev.currentTarget.dataset.jobId;
    const job = await api(`/jobs/${id}/cancel`, { method: "POST" });
    showJob(job);
    toast(job.status === "cancelled" ? `Label job ${job.id} cancelled`
      : `Label job ${job.id}: cancel asked (it stops at its next progress report)`);
    await loadJobs();
  }, ev.currentTarget));

  async function poll(jobId) {
    clearTimeout(pollTimer);
    if (!alive) return;
    let job;
    try {
      job = await api(`/jobs/${jobId}`);
    } catch (err) {
      showError(err);
      return;
    }
    if (!alive) return;
    showJob(job);
    if (job.status === "queued" || job.status === "running") {
      pollTimer = setTimeout(() => poll(jobId), 500);
    } else {
      if (job.status === "failed") showError(`Label job ${job.id} failed: ${job.error || "no error text"}`);
      else if (job.status === "succeeded") toast(`Label job ${job.id} done`);
      await guarded(loadJobs);
      await guarded(loadImages);
    }
  }

  async function loadJobs() {
    const page = await api(`/projects/${pid}/jobs?limit=5`);
    if (!alive) return page;
    const list = $("#job-list");
    list.replaceChildren();
    for (const j of page.items) {
      list.append(el("li", {},
        el("span", { class: `pill ${j.status}` }, j.status),
        ` #${j.id} ${j.kind}`,
        el("span", { class: "muted small" }, ` ${j.params?.correction ? "· " + j.params.correction : ""} ${new Date(j.created_at).toLocaleString()}`),
        j.error ? el("div", { class: "error-text small" }, j.error) : null,
      ));
    }
    if (!page.items.length) list.append(el("li", { class: "muted small" }, "No jobs yet."));
    return page;
  }

  /** The label job's options as the form holds them (LabelJobParams; its defaults shown). */
  function jobBody() {
    const num = (id) => {
      const input = $(id);
      const v = input.value.trim() === "" ? Number(input.dataset.default) : Number(input.value);
      return Math.round(v);
    };
    return {
      kind: "label",
      correction: $("#job-correction").value,
      refine: $("#job-refine").checked,
      polish: $("#job-polish").checked,
      refine_views: num("#job-refine-views"),
      refine_rounds: num("#job-refine-rounds"),
      refine_extra_rounds: num("#job-refine-extra"),
    };
  }

  $("#job-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    await guarded(async () => {
      const job = await api(`/projects/${pid}/jobs`, {
        method: "POST", json: jobBody() });
      showJob({ progress: 0, ...job });
      await loadJobs();
      poll(job.id);
    }, $("#job-run"));
  });

  $("#export-coco").addEventListener("click", (ev) => guarded(async () => {
    const name = await download(`/projects/${pid}/export/coco`, `project_${pid}_coco.json`);
    toast(`Downloaded ${name}`);
  }, ev.currentTarget));
  $("#export-zip").addEventListener("click", (ev) => guarded(async () => {
    const name = await download(`/projects/${pid}/export/zip`, `project_${pid}.zip`);
    toast(`Downloaded ${name}`);
  }, ev.currentTarget));

  await guarded(async () => {
    const page = await loadJobs();
    const active = page.items.find((j) => j.status === "queued" || j.status === "running");
    if (active) { showJob(active); poll(active.id); }
  });
  await guarded(loadImages);
}

// What a view module gets from the app: the shared helpers and its cleanup list.
const viewUi = {
  $, el, mount, crumbs, guarded, showError, clearError, toast, colour, css, getProject, state,
  addCleanup: (fn) => cleanups.push(fn),
};

route();
