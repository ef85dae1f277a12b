// The evaluation page of a project (#/p/{pid}/evaluation): upload a COCO ground-truth file
// (PUT /projects/{pid}/ground-truth), run an `evaluate` job with a live progress bar, and read
// its result: mean IoU, IoU per image and per instance (histograms drawn as SVG), the worst
// ones linked to their image, and the clicks that produced each label (a 3D instance's pen
// touches divided over the images it labelled, an annotation's 2D clicks), so that IoU per
// click of the two ways of labelling compares as the deliverable does.
import { api } from "../api.js";

const SVG_NS = "http://www.w3.org/2000/svg";
const BINS = 10;
const WORST = 10;
const POLL_MS = 500;

const SOURCE_WORDS = { instance: "3D pen", annotation: "2D clicks" };

/** An SVG element with attributes (and children). */
function svg(tag, attrs = {}, ...children) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  for (const c of children) node.append(c);
  return node;
}

const fmt = (x, digits = 3) => (x == null || Number.isNaN(x) ? "–" : Number(x).toFixed(digits));

/** Counts of `values` (0..1) in BINS equal bins, 1.0 in the last: [BINS] ints. */
export function histogram(values, bins = BINS) {
  const counts = new Array(bins).fill(0);
  for (const v of values) counts[Math.min(bins - 1, Math.max(0, Math.floor(v * bins)))] += 1;
  return counts;
}

/** A bar chart of IoU values (0..1) as an SVG: one bar per bin with its count over it. */
function histogramSvg(values, { label, id }) {
  const counts = histogram(values);
  const W = 380;
  const H = 170;
  const pad = { l: 30, r: 8, t: 16, b: 30 };
  const iw = W - pad.l - pad.r;
  const ih = H - pad.t - pad.b;
  const top = Math.max(1, ...counts);
  const bw = iw / counts.length;
  const root = svg("svg", {
    id, class: "histogram", viewBox: `0 0 ${W} ${H}`, width: W, height: H, role: "img",
    "aria-label": `${label}: ${values.length} values in ${counts.length} bins`,
  });
  root.dataset.counts = counts.join(",");
  root.append(svg("line", { x1: pad.l, y1: pad.t + ih, x2: pad.l + iw, y2: pad.t + ih, class: "axis" }));
  root.append(svg("line", { x1: pad.l, y1: pad.t, x2: pad.l, y2: pad.t + ih, class: "axis" }));
  counts.forEach((n, i) => {
    const h = (n / top) * ih;
    const x = pad.l + i * bw;
    const lowBin = i < counts.length / 2;
    root.append(svg("rect", {
      x: x + 1, y: pad.t + ih - h, width: Math.max(1, bw - 2), height: h,
      class: lowBin ? "bar low" : "bar", "data-bin": i, "data-count": n,
    }, svg("title", {}, document.createTextNode(
      `IoU ${(i / counts.length).toFixed(1)}–${((i + 1) / counts.length).toFixed(1)}: ${n}`))));
    if (n) {
      root.append(svg("text", { x: x + bw / 2, y: pad.t + ih - h - 3, class: "count" },
        document.createTextNode(String(n))));
    }
  });
  for (const t of [0, 0.5, 1]) {
    root.append(svg("text", { x: pad.l + t * iw, y: pad.t + ih + 14, class: "tick" },
      document.createTextNode(t.toFixed(1))));
  }
  root.append(svg("text", { x: pad.l + iw / 2, y: H - 2, class: "axis-label" },
    document.createTextNode("IoU")));
  root.append(svg("text", { x: 4, y: pad.t - 4, class: "tick start" },
    document.createTextNode(String(top))));
  return root;
}

/** IoU against clicks per label, a dot per matched label coloured by its source. */
function scatterSvg(rows) {
  const W = 380;
  const H = 170;
  const pad = { l: 30, r: 10, t: 12, b: 30 };
  const iw = W - pad.l - pad.r;
  const ih = H - pad.t - pad.b;
  const pts = rows.filter((r) => r.clicks != null && r.mask_id != null);
  const xmax = Math.max(1, ...pts.map((r) => r.clicks)) * 1.05;
  const root = svg("svg", {
    id: "eval-scatter", class: "scatter", viewBox: `0 0 ${W} ${H}`, width: W, height: H,
    role: "img", "aria-label": `IoU against clicks per label, ${pts.length} labels`,
  });
  root.append(svg("line", { x1: pad.l, y1: pad.t + ih, x2: pad.l + iw, y2: pad.t + ih, class: "axis" }));
  root.append(svg("line", { x1: pad.l, y1: pad.t, x2: pad.l, y2: pad.t + ih, class: "axis" }));
  for (const r of pts) {
    root.append(svg("circle", {
      cx: pad.l + (r.clicks / xmax) * iw, cy: pad.t + (1 - r.iou) * ih, r: 3.5,
      class: `dot ${r.source}`,
    }, svg("title", {}, document.createTextNode(
      `${SOURCE_WORDS[r.source] || r.source}: ${fmt(r.clicks, 1)} clicks, IoU ${fmt(r.iou)}`))));
  }
  for (const t of [0, 0.5, 1]) {
    root.append(svg("text", { x: pad.l - 4, y: pad.t + (1 - t) * ih + 4, class: "tick end" },
      document.createTextNode(t.toFixed(1))));
  }
  root.append(svg("text", { x: pad.l + iw, y: pad.t + ih + 14, class: "tick end" },
    document.createTextNode(xmax.toFixed(0))));
  root.append(svg("text", { x: pad.l, y: pad.t + ih + 14, class: "tick" }, document.createTextNode("0")));
  root.append(svg("text", { x: pad.l + iw / 2, y: H - 2, class: "axis-label" },
    document.createTextNode("clicks per label (y: IoU)")));
  return root;
}

/** Render the evaluation page of project `pid`. `ui` holds the app's shared helpers;
 * `isCurrent()` says whether this page is still the routed one. */
export async function renderEvaluation(ui, pid, isCurrent) {
  const { $, el, crumbs, guarded, clearError, toast, followJob } = ui;
  let alive = true;
  let following = null; // the job the page shows
  ui.addCleanup(() => {
    alive = false;
  });
  const live = () => alive && isCurrent();

  crumbs([["Projects", "#/"], [`project ${pid}`, `#/p/${pid}`], ["Evaluation"]]);
  const fileInput = el("input", { id: "gt-file", type: "file", accept: ".json,application/json", required: true });
  const page = el("section", { class: "page evaluation", dataset: { page: "evaluation" } },
    el("div", { class: "page-head" },
      el("div", { class: "row" }, el("h1", { id: "eval-title" }, "Evaluation")),
      el("a", { class: "btn ghost", href: `#/p/${pid}`, id: "eval-back" }, "← Back to the project")),
    el("div", { class: "grid-2" },
      el("form", { class: "card", id: "gt-form" },
        el("h2", {}, "Ground truth"),
        el("p", { class: "muted small" },
          "A COCO file (images matched by file_name, else id; segmentations as polygons or RLE). "
          + "It replaces the project's ground truth; a file that is refused leaves the one before."),
        el("label", {}, "COCO file ", fileInput),
        el("button", { class: "btn primary", type: "submit", id: "gt-upload" }, "Upload ground truth"),
        el("p", { class: "small", id: "gt-status", role: "status" })),
      el("div", { class: "card", id: "eval-job" },
        el("h2", {}, "Evaluate"),
        el("p", { class: "muted small" },
          "Scores the project's current masks (a person's where there is one, else the machine's) "
          + "against the ground truth: IoU per instance, each ground-truth DLO matched to at most one mask."),
        el("button", { class: "btn primary", type: "button", id: "eval-run" }, "Run evaluation"),
        el("div", { class: "job-line", id: "eval-box", hidden: true },
          el("div", { class: "row" },
            el("span", { class: "pill", id: "eval-status" }, ""),
            el("span", { class: "small", id: "eval-progress" }, ""),
            el("span", { class: "muted small", id: "eval-message" }, "")),
          el("div", { class: "progress" }, el("div", { class: "progress-bar", id: "eval-bar" })),
          el("div", { class: "error-text small", id: "eval-error", hidden: true })))),
    el("div", { class: "card", id: "eval-results", hidden: true }));
  $("#view").replaceChildren(page);

  const project = await guarded(() => ui.getProject(pid));
  if (!project || !live()) return;
  crumbs([["Projects", "#/"], [project.name, `#/p/${pid}`], ["Evaluation"]]);
  $("#eval-title").textContent = `Evaluation · ${project.name}`;

  // ---------------------------------------------------------------------- ground truth
  $("#gt-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const file = fileInput.files[0];
    if (!file) return;
    const status = $("#gt-status");
    status.className = "small";
    status.textContent = `Uploading ${file.name}…`;
    guarded(async () => {
      const form = new FormData();
      form.append("file", file, file.name);
      try {
        const got = await api(`/projects/${pid}/ground-truth`, { method: "PUT", form });
        if (!live()) return;
        clearError();
        status.className = "small ok-text";
        status.textContent = `Saved: ${file.name}, ${got.annotations} DLO${got.annotations === 1 ? "" : "s"} `
          + `in ${got.images} image${got.images === 1 ? "" : "s"}. Run the evaluation to score the masks against it.`;
        toast("Ground truth saved");
      } catch (err) {
        status.className = "small error-text";
        status.textContent = `Not saved: ${file.name} was refused; the ground truth before stays.`;
        throw err;
      }
    }, $("#gt-upload"));
  });

  // ---------------------------------------------------------------------- the job
  function showJob(job) {
    $("#eval-box").hidden = false;
    const pct = Math.round((job.status === "succeeded" ? 1 : job.progress || 0) * 100);
    const bar = $("#eval-bar");
    bar.style.width = `${pct}%`;
    bar.className = `progress-bar ${job.status}`;
    $("#eval-box").dataset.status = job.status;
    $("#eval-box").dataset.jobId = String(job.id);
    const pill = $("#eval-status");
    pill.textContent = job.status;
    pill.className = `pill ${job.status}`;
    $("#eval-progress").textContent = `${pct}%`;
    const working = job.status === "queued" || job.status === "running";
    $("#eval-message").textContent = `job ${job.id}${working && job.message ? " · " + job.message : ""}`
      + (job.finished_at ? ` · ${new Date(job.finished_at).toLocaleString()}` : "");
    const errBox = $("#eval-error");
    const failed = job.status === "failed" || job.status === "cancelled";
    errBox.hidden = !failed;
    errBox.textContent = failed ? `${job.status === "cancelled" ? "Cancelled" : "Failed"}: ${job.error || "no reason given"}` : "";
    $("#eval-run").disabled = job.status === "queued" || job.status === "running";
  }

  async function poll(jobId) {
    following = jobId;
    const isLive = () => live() && following === jobId;
    const job = await followJob(jobId, { onUpdate: showJob, isLive, everyMs: POLL_MS });
    if (job?.status === "succeeded") {
      showResult(job.result || {});
      toast(`Evaluation ${job.id} done`);
    }
  }

  $("#eval-run").addEventListener("click", (ev) => guarded(async () => {
    const job = await api(`/projects/${pid}/jobs`, { method: "POST", json: { kind: "evaluate" } });
    if (!live()) return;
    clearError();
    showJob({ progress: 0, ...job });
    poll(job.id);
  }, ev.currentTarget));

  // ---------------------------------------------------------------------- the result
  function sourceCell(r) {
    if (r.mask_id == null) return el("span", { class: "pill failed" }, "missed");
    const words = SOURCE_WORDS[r.source] || r.source;
    return el("span", {}, `${words} `, el("span", { class: "muted small" },
      `${r.source === "instance" ? "instance" : "annotation"} ${r.source_id}`));
  }

  function imageLink(im) {
    return el("a", { href: `#/p/${pid}/i/${im.image_id}`, class: "image-link", dataset: { imageId: im.image_id } },
      im.file_name || `image ${im.image_id}`);
  }

  function showResult(result) {
    const box = $("#eval-results");
    box.hidden = false;
    const images = result.images || [];
    const rows = images.flatMap((im) => (im.instances || []).map((i) => ({ ...i, image: im })));
    if (!rows.length) {
      box.replaceChildren(el("h2", {}, "Results"),
        el("p", { class: "muted", id: "eval-empty" },
          "No ground truth to score against: upload a COCO file, then run the evaluation."));
      return;
    }
    const bySource = result.by_source || {};
    const sourceRows = Object.entries(bySource).map(([source, s]) => el("tr", { dataset: { source } },
      el("td", {}, SOURCE_WORDS[source] || source),
      el("td", { class: "num" }, String(s.labels)),
      el("td", { class: "num" }, fmt(s.mean_iou)),
      el("td", { class: "num" }, fmt(s.mean_clicks, 1)),
      el("td", { class: "num" }, fmt(s.iou_per_click, 4))));
    const worst = rows.slice().sort((a, b) => a.iou - b.iou).slice(0, WORST);
    const worstImages = images.slice().sort((a, b) => a.mean_iou - b.mean_iou).slice(0, WORST);
    box.replaceChildren(
      el("h2", {}, "Results"),
      el("div", { class: "stats eval-stats" },
        el("div", { class: "stat" }, el("b", { id: "eval-mean" }, fmt(result.mean_iou)), el("span", {}, "mean IoU")),
        el("div", { class: "stat" }, el("b", { id: "eval-instances" }, String(result.instances)), el("span", {}, "ground-truth DLOs")),
        el("div", { class: "stat" }, el("b", { id: "eval-images" }, String(images.length)), el("span", {}, "images")),
        el("div", { class: "stat" }, el("b", { id: "eval-missed" }, String(result.missed ?? rows.filter((r) => r.mask_id == null).length)),
          el("span", {}, "missed (no mask)"))),
      el("h3", {}, "IoU per click, by how the labels were made"),
      el("p", { class: "muted small" },
        "Clicks per label: a 3D instance's pen touches divided over the images it labelled; "
        + "a 2D annotation's clicks. Missed DLOs (no mask) count in the mean IoU only."),
      sourceRows.length
        ? el("table", { class: "table", id: "eval-sources" },
          el("thead", {}, el("tr", {}, el("th", {}, "labels from"), el("th", { class: "num" }, "labels"),
            el("th", { class: "num" }, "mean IoU"), el("th", { class: "num" }, "clicks per label"),
            el("th", { class: "num" }, "IoU per click"))),
          el("tbody", {}, ...sourceRows))
        : el("p", { class: "muted small" }, "No mask matched a ground-truth DLO."),
      el("div", { class: "charts" },
        el("figure", {}, histogramSvg(rows.map((r) => r.iou), { label: "IoU per instance", id: "eval-hist-instances" }),
          el("figcaption", { class: "small muted" }, `IoU per instance (${rows.length})`)),
        el("figure", {}, histogramSvg(images.map((im) => im.mean_iou), { label: "IoU per image", id: "eval-hist-images" }),
          el("figcaption", { class: "small muted" }, `mean IoU per image (${images.length})`)),
        el("figure", {}, scatterSvg(rows),
          el("figcaption", { class: "small muted" },
            el("span", { class: "key instance" }, "●"), " 3D pen  ",
            el("span", { class: "key annotation" }, "●"), " 2D clicks"))),
      el("div", { class: "grid-2" },
        el("div", {},
          el("h3", {}, `The ${worst.length} worst instances`),
          el("table", { class: "table", id: "eval-worst" },
            el("thead", {}, el("tr", {}, el("th", {}, "image"), el("th", {}, "GT id"), el("th", {}, "label"),
              el("th", { class: "num" }, "clicks"), el("th", { class: "num" }, "IoU"))),
            el("tbody", {}, ...worst.map((r) => el("tr", { dataset: { imageId: r.image.image_id, gtId: r.gt_id ?? "" } },
              el("td", {}, imageLink(r.image)),
              el("td", {}, r.gt_id == null ? "–" : String(r.gt_id)),
              el("td", {}, sourceCell(r)),
              el("td", { class: "num" }, fmt(r.clicks, 1)),
              el("td", { class: `num iou ${r.iou < 0.5 ? "bad" : ""}` }, fmt(r.iou))))))),
        el("div", {},
          el("h3", {}, `The ${worstImages.length} worst images`),
          el("table", { class: "table", id: "eval-worst-images" },
            el("thead", {}, el("tr", {}, el("th", {}, "image"), el("th", { class: "num" }, "DLOs"),
              el("th", { class: "num" }, "mean IoU"))),
            el("tbody", {}, ...worstImages.map((im) => el("tr", { dataset: { imageId: im.image_id } },
              el("td", {}, imageLink(im)),
              el("td", { class: "num" }, String((im.instances || []).length)),
              el("td", { class: `num iou ${im.mean_iou < 0.5 ? "bad" : ""}` }, fmt(im.mean_iou)))))))));
  }

  // what ground truth the project holds, then its latest evaluation: its result, or its bar
  // while it runs
  await guarded(async () => {
    const [gt, page] = await Promise.all([
      api(`/projects/${pid}/ground-truth`),
      api(`/projects/${pid}/jobs?kind=evaluate&limit=1`),
    ]);
    if (!live()) return;
    const status = $("#gt-status");
    if (!status.textContent) { // (an upload answered meanwhile says more)
      status.textContent = gt.annotations
        ? `The project holds ${gt.annotations} ground-truth DLO${gt.annotations === 1 ? "" : "s"} in `
          + `${gt.images} image${gt.images === 1 ? "" : "s"}; a file uploaded here replaces them.`
        : "Upload the ground truth, then run the evaluation.";
    }
    const job = page.items[0];
    if (!job) return;
    showJob(job);
    if (job.status === "queued" || job.status === "running") poll(job.id);
    else if (job.status === "succeeded") showResult(job.result || {});
  });
}
