// The project page: its counts, the thumbnail gallery (a page at a time), image upload, the
// label job panel (options, live progress, result in words, cancel), recent jobs and export.
import { api, ApiError, download, fetchBlob, listAll } from "../api.js";

/** Render project `pid`; `current()` says whether this view is still the routed one. */
export async function renderProject(ui, pid, current) {
  const { $, el, mount, crumbs, guarded, showError, toast, getProject, openIn3D, addCleanup, state, followJob } = ui;
  mount("#tpl-project");
  crumbs([["Projects", "#/"], [`project ${pid}`]]);
  const blobUrls = [];
  let alive = true;
  let following = null; // the label job the panel shows
  addCleanup(() => {
    alive = false;
    blobUrls.forEach((u) => URL.revokeObjectURL(u));
  });

  const project = await guarded(() => getProject(pid));
  if (!project || !current()) return;
  $("#project-title").textContent = project.name;
  crumbs([["Projects", "#/"], [project.name]]);
  $("#project-3d").after(el("a", {
    class: "btn", id: "project-review", href: `#/p/${pid}/review`,
    title: "Accept or reject the machine masks, lowest score first",
  }, "Review"));
  $("#project-3d").before(el("a", {
    class: "btn", id: "project-setup", href: `#/p/${pid}/setup`,
    title: "Cameras, calibration, trajectory, importing a recording, 3D instances from the pen",
  }, "Set-up"));
  $("#project-3d").addEventListener("click", () =>
    guarded(() => openIn3D({ project_id: pid }), $("#project-3d")));
  $("#project-3d").parentElement.append(el("a", {
    class: "btn", id: "project-evaluation", href: `#/p/${pid}/evaluation`,
    title: "Upload ground truth, evaluate the masks: IoU per image and instance, IoU per click",
  }, "Evaluation"));
  $("#project-3d").parentElement.append(el("a", {
    class: "btn", id: "project-segmenters", href: `#/p/${pid}/segmenters`,
    title: "Train a DLO segmenter on the project's masks, pre-label images with it, download it",
  }, "Segmenter"));

  // The recordings (contract: images and instances without one form the default recording),
  // each a tag with its counts; the default one where it holds anything.
  let recordingNames = new Map(); // id -> name, for the gallery's cards
  function recordingsStat(recs) {
    recordingNames = new Map(recs.items.map((r) => [r.id, r.name]));
    const d = recs.default;
    const rows = recs.items.map((r) => ({ id: String(r.id), ...r }));
    if (d.images || d.instances) rows.push({ id: "default", name: "default", ...d });
    const plural = (n, word) => `${n} ${word}${n === 1 ? "" : "s"}`;
    const n = recs.total + (d.images || d.instances ? 1 : 0);
    return el("span", { class: "stat", id: "stat-recordings" },
      el("b", {}, String(n)), ` ${n === 1 ? "recording" : "recordings"}`,
      ...rows.map((r) => el("span", {
        class: "tag rec-tag", "data-recording": r.id,
        title: `${r.name}: ${plural(r.images, "image")}, ${plural(r.instances, "3D instance")}`
          + (r.own_calibration ? ", its own calibration" : ""),
      }, `${r.name} · ${plural(r.images, "image")}`)));
  }

  async function loadStats(nImages) {
    const [anns, inst, review, recs] = await Promise.all([
      listAll(`/projects/${pid}/annotations`),
      api(`/projects/${pid}/instances?limit=1`),
      api(`/projects/${pid}/review?limit=1`),
      api(`/projects/${pid}/recordings?limit=100`),
    ]);
    const perImage = new Map();
    for (const a of anns) perImage.set(a.image_id, (perImage.get(a.image_id) || 0) + 1);
    if (!alive) return perImage; // (the page was left while the counts came)
    const stats = $("#project-stats");
    stats.replaceChildren(
      el("span", { class: "stat", id: "stat-images" }, el("b", {}, String(nImages)), " images"),
      el("span", { class: "stat", id: "stat-instances" }, el("b", {}, String(inst.total)), " 3D instances"),
      el("span", { class: "stat", id: "stat-annotations" }, el("b", {}, String(anns.length)), " 2D annotations"),
      el("a", {
        class: "stat", id: "stat-done", href: `#/p/${pid}/review`,
        title: "images whose every mask is decided (accepted or rejected; a person's mask counts as accepted)",
      }, el("b", {}, String(review.counts.images_done)), ` of ${review.counts.images_with_masks} images reviewed`),
      recordingsStat(recs),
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
  addCleanup(dropGalleryBlobs);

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
            im.camera_id ? " · posed" : "",
            im.recording_id ? ` · ${recordingNames.get(im.recording_id) || `recording ${im.recording_id}`}` : ""),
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
    let done = 0;
    let stoppedAt = null; // the file being sent: if the upload stops there, what was saved is said
    await guarded(async () => {
      for (const f of files) {
        stoppedAt = f.name;
        status.textContent = `Uploading ${f.name} (${done + 1}/${files.length})…`;
        const form = new FormData();
        form.append("file", f, f.name);
        if (meta) form.append("meta", meta);
        await api(`/projects/${pid}/images`, { method: "POST", form });
        done += 1;
      }
      stoppedAt = null;
      status.textContent = `Uploaded ${done} image${done === 1 ? "" : "s"}.`;
      $("#upload-files").value = "";
      toast(status.textContent);
      await loadImages();
    }, $("#upload-btn")).finally(() => {
      if (stoppedAt === null) return;
      const rest = files.length - done - 1;
      status.textContent = `Upload stopped at ${stoppedAt}: the ${done} before it ${done === 1 ? "is" : "are"} saved; `
        + `${stoppedAt}${rest ? ` and the ${rest} after it` : ""} not (see the message above). Choose those files again.`;
      if (done) guarded(loadImages);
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
    const working = job.status === "queued" || job.status === "running";
    $("#job-message").textContent = `job ${job.id}${working && job.message ? " · " + job.message : ""}`;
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
    following = jobId;
    const job = await followJob(jobId, { onUpdate: showJob, isLive: () => alive && following === jobId });
    if (!job) return;
    if (job.status === "failed") showError(`Label job ${job.id} failed: ${job.error || "no error text"}`);
    else if (job.status === "succeeded") toast(`Label job ${job.id} done`);
    await guarded(loadJobs);
    await guarded(loadImages);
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
