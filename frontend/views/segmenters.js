// The segmenter page of a project (#/p/{pid}/segmenters): train a DLO segmenter on the
// project's current masks (a `train-segmenter` job, its epochs live), list the versions with
// their validation IoU and training curve, make one the active segmenter, download one for a
// robot cell (TorchScript + manifest), and pre-label the project's images with one (a label job
// with `segmenter`: its masks enter the review queue). docs/SEGMENTER.md says what each does.
import { api, download, fetchBlob } from "../api.js";

const POLL_MS = 700;
const fmt = (x, digits = 3) => (x == null || Number.isNaN(x) ? "–" : Number(x).toFixed(digits));

/** Render the segmenter page of project `pid`; `isCurrent()` says whether it is still routed. */
export async function renderSegmenters(ui, pid, isCurrent) {
  const { $, el, crumbs, guarded, showError, clearError, toast, followJob } = ui;
  let alive = true;
  const blobs = [];
  ui.addCleanup(() => {
    alive = false;
    blobs.forEach((u) => URL.revokeObjectURL(u));
  });
  const live = () => alive && isCurrent();

  crumbs([["Projects", "#/"], [`project ${pid}`, `#/p/${pid}`], ["Segmenter"]]);
  const num = (id, value, attrs) => el("input", { id, type: "number", value: String(value), ...attrs });
  const field = (label, input, title) => el("label", { title: title || "" }, label, input);
  const page = el("section", { class: "page segmenters", dataset: { page: "segmenters" } },
    el("div", { class: "page-head" },
      el("div", { class: "row" }, el("h1", { id: "seg-title" }, "Segmenter")),
      el("a", { class: "btn ghost", href: `#/p/${pid}`, id: "seg-back" }, "← Back to the project")),
    el("div", { class: "grid-2" },
      el("form", { class: "card", id: "seg-train-form" },
        el("h2", {}, "Train a segmenter"),
        el("p", { class: "muted small" },
          "Trains on the project's current masks: a person's and accepted ones, machine masks "
          + "scored at least the minimum score; rejected masks never. The best epoch on the "
          + "held-out images is kept; the first version becomes the active one."),
        el("div", { class: "form-grid" },
          field("Name", el("input", { id: "seg-name", type: "text", maxlength: 200, placeholder: "segmenter <id>" })),
          field("Epochs", num("seg-epochs", 40, { min: 1, max: 1000, step: 1 })),
          field("Input size (px)", num("seg-input", 320, { min: 64, max: 2048, step: 1 }),
            "the longer side of the images as the network sees them: a DLO should stay 3 px wide or more"),
          field("Minimum score", num("seg-min-score", 0.5, { min: 0, max: 1, step: "any" }),
            "machine masks train only with a score at least this"),
          field("Held out (fraction)", num("seg-val", 0.2, { min: 0, max: 0.5, step: "any" }),
            "the fraction of the images kept for validation (at least one of two or more)"),
          field("Stop after (min)", num("seg-minutes", 30, { min: 0.1, max: 600, step: "any" }),
            "the best epoch so far is kept")),
        el("button", { class: "btn primary", type: "submit", id: "seg-train" }, "Train"),
        el("div", { class: "job-line", id: "seg-job", hidden: true },
          el("div", { class: "row" },
            el("span", { class: "pill", id: "seg-job-status" }, ""),
            el("span", { class: "small", id: "seg-job-progress" }, ""),
            el("span", { class: "muted small", id: "seg-job-message" }, ""),
            el("button", { class: "btn small ghost", type: "button", id: "seg-job-cancel", hidden: true }, "Cancel")),
          el("div", { class: "progress" }, el("div", { class: "progress-bar", id: "seg-job-bar" })),
          el("div", { class: "error-text small", id: "seg-job-error", hidden: true }))),
      el("div", { class: "card", id: "seg-prelabel" },
        el("h2", {}, "Pre-label"),
        el("p", { class: "muted small" },
          "Runs a version on the project's images and stores its instance masks as machine masks "
          + "with a score; they wait in the review queue. Reviewed masks stay; a rejected one is "
          + "never made again."),
        el("p", { class: "small", id: "seg-prelabel-which" }, "No segmenter yet: train one first."),
        el("button", { class: "btn", type: "button", id: "seg-prelabel-run", disabled: true }, "Pre-label all images"),
        el("div", { class: "job-line", id: "seg-pl-job", hidden: true },
          el("div", { class: "row" },
            el("span", { class: "pill", id: "seg-pl-job-status" }, ""),
            el("span", { class: "small", id: "seg-pl-job-progress" }, ""),
            el("span", { class: "muted small", id: "seg-pl-job-message" }, "")),
          el("div", { class: "progress" }, el("div", { class: "progress-bar", id: "seg-pl-job-bar" })),
          el("div", { class: "error-text small", id: "seg-pl-job-error", hidden: true })))),
    el("div", { class: "card", id: "seg-versions" },
      el("h2", {}, "Versions"),
      el("p", { class: "muted", id: "seg-empty" }, "No segmenter trained in this project yet.")));
  $("#view").replaceChildren(page);

  const project = await guarded(() => ui.getProject(pid));
  if (!project || !live()) return;
  crumbs([["Projects", "#/"], [project.name, `#/p/${pid}`], ["Segmenter"]]);
  $("#seg-title").textContent = `Segmenter · ${project.name}`;

  // ---------------------------------------------------------------------- a job's line
  /** Draw `job` into the job line whose ids start with `prefix`. */
  function showJob(prefix, job) {
    const box = $(`#${prefix}`);
    box.hidden = false;
    box.dataset.status = job.status;
    box.dataset.jobId = String(job.id);
    const pct = Math.round((job.status === "succeeded" ? 1 : job.progress || 0) * 100);
    const bar = $(`#${prefix}-bar`);
    bar.style.width = `${pct}%`;
    bar.className = `progress-bar ${job.status}`;
    const pill = $(`#${prefix}-status`);
    pill.textContent = job.status;
    pill.className = `pill ${job.status}`;
    $(`#${prefix}-progress`).textContent = `${pct}%`;
    const working = job.status === "queued" || job.status === "running";
    $(`#${prefix}-message`).textContent = `job ${job.id}${job.message ? " · " + job.message : ""}`;
    const err = $(`#${prefix}-error`);
    const failed = job.status === "failed" || job.status === "cancelled";
    err.hidden = !failed;
    err.textContent = failed ? `${job.status === "cancelled" ? "Cancelled" : "Failed"}: ${job.error || "no reason given"}` : "";
    return working;
  }

  /** Poll job `id` into the line `prefix` until it ends; then `done(job)`. */
  async function follow(prefix, id, done) {
    const onUpdate = (job) => (prefix === "seg-job" ? trainingLine(job) : showJob(prefix, job));
    const job = await followJob(id, { onUpdate, isLive: live, everyMs: POLL_MS });
    if (job) done(job);
  }

  // ---------------------------------------------------------------------- training
  const trainButton = $("#seg-train");
  const cancelButton = $("#seg-job-cancel");
  function trainingLine(job) {
    const working = showJob("seg-job", job);
    trainButton.disabled = working;
    cancelButton.hidden = !working;
    cancelButton.dataset.jobId = String(job.id);
    return working;
  }
  function followTraining(id) {
    follow("seg-job", id, (job) => {
      if (job.status === "succeeded") {
        const r = job.result || {};
        $("#seg-job-message").textContent = `job ${job.id} · version ${r.model_id}: val IoU `
          + `${fmt(r.metrics && r.metrics.val_iou)} from ${r.images} images (${r.val_images} held out) `
          + `in ${fmt(r.seconds, 0)} s`;
        toast(`Segmenter ${r.model_id} trained`);
        loadVersions();
      }
    });
  }

  $("#seg-train-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const body = {
      kind: "train-segmenter",
      epochs: Number($("#seg-epochs").value),
      input_size: Number($("#seg-input").value),
      min_score: Number($("#seg-min-score").value),
      val_fraction: Number($("#seg-val").value),
      max_minutes: Number($("#seg-minutes").value),
    };
    const name = $("#seg-name").value.trim();
    if (name) body.name = name;
    guarded(async () => {
      const job = await api(`/projects/${pid}/jobs`, { method: "POST", json: body });
      if (!live()) return;
      clearError();
      trainingLine({ progress: 0, ...job });
      followTraining(job.id);
    }, trainButton);
  });
  cancelButton.addEventListener("click", () => guarded(async () => {
    await api(`/jobs/${cancelButton.dataset.jobId}/cancel`, { method: "POST" });
    toast("Cancelling: the best epoch so far is not kept");
  }, cancelButton));

  // ---------------------------------------------------------------------- versions
  let versions = [];
  function activeVersion() {
    return versions.find((v) => v.active) || null;
  }

  async function curveImage(v) {
    const img = el("img", { class: "seg-curve", alt: `training curve of version ${v.id}`, width: 360 });
    try {
      const { blob } = await fetchBlob(`/projects/${pid}/segmenters/${v.id}/curve.png`);
      if (!live()) return img;
      const url = URL.createObjectURL(blob);
      blobs.push(url);
      img.src = url;
    } catch (err) {
      if (live()) showError(err);
    }
    return img;
  }

  function versionRow(v) {
    const m = v.metrics || {};
    const makeActive = el("button", {
      class: "btn small", type: "button", disabled: v.active, dataset: { action: "activate" },
      title: "Pre-label and planning sessions use the active version by default",
    }, v.active ? "Active" : "Make active");
    makeActive.addEventListener("click", () => guarded(async () => {
      await api(`/projects/${pid}/segmenters/${v.id}/active`, { method: "PUT" });
      toast(`Version ${v.id} is the active segmenter`);
      await loadVersions();
    }, makeActive));
    const exportButton = el("button", {
      class: "btn small ghost", type: "button", dataset: { action: "export" },
      title: "A zip: TorchScript model, postprocess.py (numpy), manifest.json, README.txt",
    }, "Download");
    exportButton.addEventListener("click", () => guarded(async () => {
      const name = await download(`/projects/${pid}/segmenters/${v.id}/export`, `segmenter_${v.id}.zip`);
      toast(`Downloaded ${name}`);
    }, exportButton));
    const curveCell = el("td", { class: "seg-curve-cell" });
    curveImage(v).then((img) => curveCell.append(img));
    return el("tr", { dataset: { id: v.id, active: v.active ? "1" : "0" } },
      el("td", {}, el("b", {}, v.name), el("div", { class: "muted small" },
        `version ${v.id} · ${new Date(v.created_at).toLocaleString()}`),
      el("div", { class: "muted small mono", title: "sha256 of the weights" }, (v.sha256 || "").slice(0, 12))),
      el("td", { class: "num seg-val-iou" }, fmt(m.val_iou)),
      el("td", { class: "num" }, fmt(m.untrained_val_iou)),
      el("td", { class: "num" }, m.best_epoch != null ? `${m.best_epoch} of ${m.epochs_run}` : "–"),
      el("td", { class: "num" }, m.train_seconds != null ? `${fmt(m.train_seconds, 0)} s` : "–"),
      curveCell,
      el("td", {}, el("div", { class: "row" }, makeActive, exportButton)));
  }

  async function loadVersions() {
    const got = await api(`/projects/${pid}/segmenters?limit=100`);
    if (!live()) return;
    versions = got.items;
    const box = $("#seg-versions");
    $("#seg-empty").hidden = versions.length > 0;
    box.querySelector("table")?.remove();
    if (versions.length) {
      box.append(el("table", { class: "table", id: "seg-table" },
        el("thead", {}, el("tr", {}, el("th", {}, "version"), el("th", { class: "num" }, "val IoU"),
          el("th", { class: "num", title: "the same held-out images before training" }, "untrained"),
          el("th", { class: "num" }, "best epoch"), el("th", { class: "num" }, "training"),
          el("th", {}, "curve (losses, val IoU)"), el("th", {}, ""))),
        el("tbody", {}, ...versions.map(versionRow))));
    }
    const active = activeVersion();
    $("#seg-prelabel-run").disabled = !active;
    $("#seg-prelabel-which").textContent = active
      ? `With the active version: ${active.name} (version ${active.id}, val IoU ${fmt(active.metrics && active.metrics.val_iou)}).`
      : "No segmenter yet: train one first.";
  }

  // ---------------------------------------------------------------------- pre-label
  $("#seg-prelabel-run").addEventListener("click", (ev) => guarded(async () => {
    const active = activeVersion();
    if (!active) return;
    const job = await api(`/projects/${pid}/jobs`, {
      method: "POST", json: { kind: "label", segmenter: active.id },
    });
    if (!live()) return;
    clearError();
    showJob("seg-pl-job", { progress: 0, ...job });
    follow("seg-pl-job", job.id, (done) => {
      if (done.status !== "succeeded") return;
      const r = done.result || {};
      const stored = r.masks ?? r.stored;
      $("#seg-pl-job-message").replaceChildren(`job ${done.id} · ${r.images} images`
        + (stored != null ? `, ${stored} masks stored` : "") + " · ",
      el("a", { href: `#/p/${pid}/review`, id: "seg-pl-review" }, "review them"));
      toast("Pre-label done: the masks are in the review queue");
    });
  }, ev.currentTarget));

  await guarded(async () => {
    await loadVersions();
    const page = await api(`/projects/${pid}/jobs?kind=train-segmenter&limit=1`);
    if (!live() || !page.items.length) return;
    const job = page.items[0];
    trainingLine(job);
    if (job.status === "queued" || job.status === "running") followTraining(job.id);
  });
}
