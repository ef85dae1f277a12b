// The review queue of a project (#/p/{pid}/review): every machine mask, lowest score first
// (GET /projects/{pid}/review), each drawn on a crop of its image with the DLO's centreline;
// one key to accept (A), one to reject (R), U to undo, O or Enter to open the image view and
// fix it; J / K (or the arrows) move between masks. Decisions are stored with who and when
// (PUT .../masks/{mid}/review) and shown on each tile; the counts say how many images are done.
import { api, fetchBlob, listAll } from "../api.js";
import { decodeRle } from "../rle.js";

const PAGE = 24;
const TILE_W = 260;
const TILE_H = 180;
const WORDS = { pending: "pending", accepted: "accepted", rejected: "rejected" };

/** The crop of an image that shows a mask's bbox [x, y, w, h] with a margin, widened to the
 * tile's aspect and kept inside the image: {sx, sy, sw, sh} in whole pixels. */
export function cropFor(bbox, width, height, aspect = TILE_W / TILE_H) {
  const [x, y, w, h] = bbox;
  const pad = Math.max(16, 0.25 * Math.max(w, h));
  let sw = Math.min(width, w + 2 * pad);
  let sh = Math.min(height, h + 2 * pad);
  if (sw / sh < aspect) sw = Math.min(width, sh * aspect);
  else sh = Math.min(height, sw / aspect);
  sw = Math.max(1, Math.round(sw));
  sh = Math.max(1, Math.round(sh));
  const sx = Math.round(Math.min(Math.max(0, x + w / 2 - sw / 2), width - sw));
  const sy = Math.round(Math.min(Math.max(0, y + h / 2 - sh / 2), height - sh));
  return { sx, sy, sw, sh };
}

/** Draw a mask's crop on `canvas`: the image, the mask in `rgb` and its centreline (pixel
 * coordinates as the contract says: the top-left pixel's centre is (0, 0)). */
function drawTile(canvas, bitmap, item, rgb) {
  const [H, W] = item.rle.size;
  const { sx, sy, sw, sh } = cropFor(item.bbox, W, H);
  const k = Math.min(canvas.width / sw, canvas.height / sh);
  const ox = (canvas.width - sw * k) / 2;
  const oy = (canvas.height - sh * k) / 2;
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#222";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  // the stored file and the mask have the same pixel grid (a thumbnail would be scaled)
  const fx = bitmap.width / W;
  const fy = bitmap.height / H;
  ctx.imageSmoothingEnabled = k < 1;
  ctx.drawImage(bitmap, sx * fx, sy * fy, sw * fx, sh * fy, ox, oy, sw * k, sh * k);
  const bits = decodeRle(item.rle);
  const over = document.createElement("canvas");
  over.width = sw;
  over.height = sh;
  const octx = over.getContext("2d");
  const data = octx.createImageData(sw, sh);
  for (let u = 0; u < sw; u++) {
    const col = (sx + u) * H;
    for (let v = 0; v < sh; v++) {
      if (!bits[col + sy + v]) continue;
      const p = (v * sw + u) * 4;
      data.data[p] = rgb[0];
      data.data[p + 1] = rgb[1];
      data.data[p + 2] = rgb[2];
      data.data[p + 3] = 110;
    }
  }
  octx.putImageData(data, 0, 0);
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(over, ox, oy, sw * k, sh * k);
  const line = item.centreline_px;
  if (line && line.length >= 2) {
    const at = ([u, v]) => [ox + (u + 0.5 - sx) * k, oy + (v + 0.5 - sy) * k];
    for (const [width, colour] of [[4, "rgba(0,0,0,0.6)"], [2, "#ffe14d"]]) {
      ctx.beginPath();
      line.forEach((p, i) => (i ? ctx.lineTo(...at(p)) : ctx.moveTo(...at(p))));
      ctx.lineWidth = width;
      ctx.strokeStyle = colour;
      ctx.stroke();
    }
  }
}

/** The counts in words: images done of those with masks, masks by decision. */
function countsText(c) {
  const m = c.masks;
  return `${c.images_done} of ${c.images_with_masks} image${c.images_with_masks === 1 ? "" : "s"} with masks done`
    + ` (${c.images} in the project) · ${m.pending} pending · ${m.accepted} accepted · ${m.rejected} rejected`;
}

/** Render the review queue of project `pid`; `current()` says whether it is still routed. */
export async function renderReview(ui, pid, current) {
  const { $, el, crumbs, guarded, showError, toast, getProject, colour, addCleanup } = ui;
  let alive = true;
  const bitmaps = new Map(); // image id -> Promise<ImageBitmap>
  addCleanup(() => {
    alive = false;
    for (const p of bitmaps.values()) p.then((b) => b.close?.(), () => {});
  });
  const live = () => alive && current();

  crumbs([["Projects", "#/"], [`project ${pid}`, `#/p/${pid}`], ["Review"]]);
  const select = (id, label) => el("label", {}, `${label} `, el("select", { id }, el("option", { value: "" }, "all")));
  const page = el("section", { class: "page review", dataset: { page: "review" } },
    el("div", { class: "page-head" },
      el("div", {},
        el("h1", { id: "review-title" }, "Review"),
        el("p", { class: "muted small", id: "review-counts", role: "status" }, "")),
      el("a", { class: "btn ghost", href: `#/p/${pid}`, id: "review-back" }, "← Back to the project")),
    el("form", { class: "card review-filters", id: "review-filters" },
      select("review-image", "Image"),
      select("review-instance", "3D instance"),
      select("review-job", "Label job"),
      el("label", {}, "Decision ", el("select", { id: "review-decision" },
        el("option", { value: "" }, "all"),
        ...Object.keys(WORDS).map((d) => el("option", { value: d }, d)))),
      el("p", { class: "muted small review-keys" },
        "Keys: A accept · R reject · U undo · O or Enter open in the image view · J / K or ← → next / previous. "
        + "Lowest score first.")),
    el("div", { class: "row review-pager" },
      el("button", { class: "btn small", type: "button", id: "review-prev" }, "← Prev"),
      el("span", { class: "muted small", id: "review-range" }, ""),
      el("button", { class: "btn small", type: "button", id: "review-next" }, "Next →")),
    el("div", { class: "review-grid", id: "review-grid" }),
    el("p", { class: "muted", id: "review-empty", hidden: true }, "No masks to review here: run a label job first."));
  $("#view").replaceChildren(page);

  const project = await guarded(() => getProject(pid));
  if (!project || !live()) return;
  crumbs([["Projects", "#/"], [project.name, `#/p/${pid}`], ["Review"]]);
  $("#review-title").textContent = `Review · ${project.name}`;

  // the filters' choices: images, instances, label jobs
  const names = new Map();
  await guarded(async () => {
    const [images, instances, jobs] = await Promise.all([
      listAll(`/projects/${pid}/images`),
      listAll(`/projects/${pid}/instances`),
      api(`/projects/${pid}/jobs?kind=label&limit=100`),
    ]);
    for (const im of images) {
      names.set(im.id, im.file_name);
      $("#review-image").append(el("option", { value: im.id }, `${im.file_name} (#${im.id})`));
    }
    for (const inst of instances) {
      $("#review-instance").append(el("option", { value: inst.id }, `#${inst.id} ${inst.category}`));
    }
    for (const job of jobs.items) {
      $("#review-job").append(el("option", { value: job.id }, `#${job.id} ${job.status}`));
    }
  });
  if (!live()) return;

  let offset = 0;
  let items = [];
  let selected = 0;
  let gen = 0;

  /** The stored file of an image as a bitmap (once per image: masks share it). */
  function bitmapOf(imageId) {
    if (!bitmaps.has(imageId)) {
      bitmaps.set(imageId, fetchBlob(`/projects/${pid}/images/${imageId}/file`)
        .then(({ blob }) => createImageBitmap(blob)));
    }
    return bitmaps.get(imageId);
  }

  function query() {
    const q = new URLSearchParams({ offset: String(offset), limit: String(PAGE) });
    for (const [id, key] of [["review-image", "image_id"], ["review-instance", "instance_id"],
      ["review-job", "job_id"], ["review-decision", "review"]]) {
      const v = $(`#${id}`).value;
      if (v) q.set(key, v);
    }
    return q.toString();
  }

  function select_(i) {
    const tiles = [...$("#review-grid").children];
    if (!tiles.length) return;
    selected = Math.max(0, Math.min(tiles.length - 1, i));
    tiles.forEach((t, k) => t.classList.toggle("selected", k === selected));
    $("#review-grid").dataset.selected = String(items[selected].id);
    tiles[selected].scrollIntoView({ block: "nearest" });
  }

  function showDecision(tile, item) {
    tile.dataset.review = item.review;
    const state = tile.querySelector(".review-state");
    state.className = `pill review-state ${item.review}`;
    state.textContent = WORDS[item.review] || item.review;
    const who = item.review === "pending" ? ""
      : ` ${item.reviewed_by != null ? `by user ${item.reviewed_by}` : "by the admin token"}`
        + (item.reviewed_at ? ` at ${new Date(item.reviewed_at).toLocaleString()}` : "");
    tile.querySelector(".review-who").textContent = who;
  }

  function tileFor(item, i) {
    const canvas = el("canvas", { class: "review-crop", width: TILE_W, height: TILE_H });
    const button = (label, cls, decision, title) => el("button", {
      class: `btn small ${cls}`, type: "button", title,
      onclick: () => { select_(i); decide(decision); },
    }, label);
    const tile = el("div", { class: "review-tile", dataset: { id: item.id, image: item.image_id } },
      canvas,
      el("div", { class: "review-meta small" },
        el("span", { class: "pill review-state" }, ""),
        el("b", {}, item.score == null ? "no score" : `score ${item.score.toFixed(3)}`),
        el("span", { class: "muted" },
          ` · ${item.source === "instance" ? `3D #${item.instance_id}` : item.source === "annotation"
            ? `2D #${item.annotation_id}` : item.source} · ${names.get(item.image_id) || `image ${item.image_id}`}`),
        el("span", { class: "muted review-who" }, "")),
      el("div", { class: "row review-actions" },
        button("Accept (A)", "primary accept", "accepted", "Accept this mask"),
        button("Reject (R)", "danger reject", "rejected", "Reject it: left out of the export, kept by later jobs"),
        el("a", { class: "btn small ghost open", href: `#/p/${pid}/i/${item.image_id}`, title: "Open the image to fix it (O)" }, "Open (O)")));
    tile.addEventListener("click", (ev) => { if (ev.target === canvas) select_(i); });
    showDecision(tile, item);
    bitmapOf(item.image_id).then((bitmap) => {
      if (!live()) return;
      drawTile(canvas, bitmap, item, colour(item.id));
      canvas.dataset.drawn = "1";
    }, (err) => {
      if (!live()) return;
      canvas.replaceWith(el("p", { class: "muted small review-crop" }, "image not available"));
      showError(err);
    });
    return tile;
  }

  async function load() {
    const mine = ++gen;
    const got = await api(`/projects/${pid}/review?${query()}`);
    if (!live() || mine !== gen) return;
    if (got.total > 0 && offset >= got.total) {
      offset = Math.max(0, Math.floor((got.total - 1) / PAGE) * PAGE);
      return load();
    }
    items = got.items;
    $("#review-counts").textContent = countsText(got.counts);
    const grid = $("#review-grid");
    grid.replaceChildren(...items.map(tileFor));
    grid.dataset.total = String(got.total);
    $("#review-empty").hidden = got.total > 0;
    const first = got.total ? offset + 1 : 0;
    $("#review-range").textContent = got.total ? `${first}–${offset + items.length} of ${got.total} masks` : "";
    $("#review-prev").disabled = offset <= 0;
    $("#review-next").disabled = offset + items.length >= got.total;
    select_(Math.min(selected, items.length - 1));
  }

  let busy = false;
  /** Store a decision on the selected mask; the tile shows it once the server has it. */
  async function decide(decision) {
    const item = items[selected];
    if (!item || busy) return;
    const tile = $("#review-grid").children[selected];
    busy = true;
    tile.classList.add("saving");
    try {
      await guarded(async () => {
        const mask = await api(`/projects/${pid}/masks/${item.id}/review`, {
          method: "PUT", json: { decision, version: item.version },
        });
        Object.assign(item, {
          review: mask.review, reviewed_by: mask.reviewed_by, reviewed_at: mask.reviewed_at,
          version: mask.version,
        });
        if (!live()) return;
        showDecision(tile, item);
        toast(`Mask ${item.id} ${WORDS[mask.review]}`);
        const counts = await api(`/projects/${pid}/review?limit=1`);
        if (live()) $("#review-counts").textContent = countsText(counts.counts);
        if (decision !== "pending") select_(selected + 1);
      });
    } finally {
      busy = false;
      tile.classList.remove("saving");
    }
  }

  function onKey(ev) {
    if (!live() || ev.ctrlKey || ev.metaKey || ev.altKey) return;
    if (ev.target.closest?.("input, select, textarea")) return;
    const key = ev.key.toLowerCase();
    if (key === "enter" && ev.target.closest?.("button, a")) return; // (the button's own click)
    if (key === "a") decide("accepted");
    else if (key === "r") decide("rejected");
    else if (key === "u") decide("pending");
    else if ((key === "o" || key === "enter") && items[selected]) location.hash = `#/p/${pid}/i/${items[selected].image_id}`;
    else if (key === "j" || key === "arrowright" || key === "arrowdown") select_(selected + 1);
    else if (key === "k" || key === "arrowleft" || key === "arrowup") select_(selected - 1);
    else return;
    ev.preventDefault();
  }
  document.addEventListener("keydown", onKey);
  addCleanup(() => document.removeEventListener("keydown", onKey));

  $("#review-filters").addEventListener("change", () => { offset = 0; selected = 0; guarded(load); });
  $("#review-filters").addEventListener("submit", (ev) => ev.preventDefault());
  $("#review-prev").addEventListener("click", () => { offset = Math.max(0, offset - PAGE); selected = 0; guarded(load); });
  $("#review-next").addEventListener("click", () => { offset += PAGE; selected = 0; guarded(load); });
  await guarded(load);
}
