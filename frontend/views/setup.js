// The project set-up page (#/p/{pid}/setup, one step alone: #/p/{pid}/setup/<step>): a card per
// step, each saying what it needs and what it produced so far.
// - cameras: intrinsics typed in or edited, or estimated from checkerboard photos (the server
//   finds the corners; each photo is drawn with its corners and its reprojection error; photos
//   without a board are refused by name);
// - calibration: tracker to robot from point pairs (CSV pasted or uploaded; RMS and each pair's
//   residual), hand-eye from board poses (JSON), the table height;
// - trajectory: the ellipsoid's parameters in, the poses out (table, JSON download, the 3D view);
// - import: a recording's zip with an upload progress bar, and the 422's list when refused;
// - instances: pen points as CSV or JSON with diameter and category; list, edit, delete.
import { api, ApiError, listAll, uploadWithProgress } from "../api.js";

export const STEPS = [
  ["cameras", "Cameras"],
  ["calibration", "Calibration"],
  ["trajectory", "Trajectory"],
  ["import", "Import a recording"],
  ["instances", "3D instances"],
];
const DEG = Math.PI / 180;
const RECORDINGS_PATH = "/api/v1/projects/{project_id}/recordings";

const fmt = (x, d = 3) => (x == null || !Number.isFinite(+x) ? "–" : Number(x).toFixed(d));
const plural = (n, word) => `${n} ${word}${n === 1 ? "" : "s"}`;

// ---------------------------------------------------------------------------------- parsing
/** Rows of numbers from CSV-like text (commas, semicolons, tabs or spaces); a first row that is
 * not numbers is a header and skipped, as are blank lines and # comments. Each row:
 * {line, values}. Throws naming the line of a cell that is not a number. */
export function parseRows(text) {
  const rows = [];
  const lines = String(text).split(/\r?\n/);
  lines.forEach((raw, i) => {
    const line = raw.trim();
    if (!line || line.startsWith("#")) return;
    const cells = line.split(/[,;\t ]+/).filter((c) => c !== "");
    const values = cells.map(Number);
    const bad = values.findIndex((v) => !Number.isFinite(v));
    if (bad >= 0) {
      if (rows.length === 0 && values.every((v) => !Number.isFinite(v))) return; // a header
      throw new Error(`line ${i + 1}: "${cells[bad]}" is not a number`);
    }
    rows.push({ line: i + 1, values });
  });
  return rows;
}

/** Point pairs from CSV rows of 6 numbers (tracker x y z, robot x y z; m). */
export function parsePairs(text) {
  const rows = parseRows(text);
  for (const r of rows) {
    if (r.values.length !== 6) {
      throw new Error(`line ${r.line}: expected 6 numbers (tracker x, y, z, robot x, y, z), got ${r.values.length}`);
    }
  }
  if (rows.length < 3) throw new Error(`need at least 3 point pairs, got ${rows.length}`);
  return {
    tracker_points: rows.map((r) => r.values.slice(0, 3)),
    robot_points: rows.map((r) => r.values.slice(3, 6)),
  };
}

/** Pen points as one or more polylines ([[x, y, z], ...] each, m) from CSV (x, y, z rows: one
 * DLO; instance, x, y, z rows: a DLO per instance number) or JSON ([[x, y, z], ...], a list of
 * such lists, {"points": ...} or a list of such objects). */
export function parsePenPoints(text) {
  const t = String(text).trim();
  if (!t) throw new Error("no points: choose a CSV or JSON file or paste the points");
  if (t.startsWith("[") || t.startsWith("{")) {
    let data;
    try { data = JSON.parse(t); } catch (err) { throw new Error(`not valid JSON: ${err.message}`); }
    const asLine = (x, where) => {
      const pts = Array.isArray(x) ? x : x && x.points;
      if (!Array.isArray(pts) || !pts.every((p) => Array.isArray(p) && p.length === 3 && p.every(Number.isFinite))) {
        throw new Error(`${where}: expected a list of [x, y, z] points`);
      }
      return pts;
    };
    if (!Array.isArray(data)) return [asLine(data, "JSON")];
    if (data.length && Array.isArray(data[0]) && typeof data[0][0] === "number") return [asLine(data, "JSON")];
    return data.map((x, k) => asLine(x, `DLO ${k + 1}`));
  }
  const rows = parseRows(t);
  if (!rows.length) throw new Error("no points found");
  const n = rows[0].values.length;
  if (n !== 3 && n !== 4) throw new Error(`line ${rows[0].line}: expected x, y, z or instance, x, y, z, got ${n} numbers`);
  const groups = new Map();
  for (const r of rows) {
    if (r.values.length !== n) throw new Error(`line ${r.line}: expected ${n} numbers like the first row, got ${r.values.length}`);
    const key = n === 4 ? r.values[0] : 0;
    if (!groups.has(key)) groups.set(key, []);
    groups.get(key).push(r.values.slice(n - 3));
  }
  return [...groups.values()];
}

/** A polyline's length (m). */
function lengthOf(points) {
  let s = 0;
  for (let i = 1; i < points.length; i++) {
    s += Math.hypot(...points[i].map((v, k) => v - points[i - 1][k]));
  }
  return s;
}

/** A 4x4's translation and its third column (a camera's viewing direction). */
const position = (T) => [T[0][3], T[1][3], T[2][3]];
const zAxis = (T) => [T[0][2], T[1][2], T[2][2]];
const vec = (v, d = 3) => `(${v.map((x) => fmt(x, d)).join(", ")})`;

/** Whether the server serves recordings (another part of the app may not be there yet): read
 * from its OpenAPI description, so that no missing route is ever called. */
let recordingsServed = null;
async function servesRecordings() {
  if (recordingsServed == null) {
    try {
      const res = await fetch("/openapi.json");
      recordingsServed = res.ok && RECORDINGS_PATH in ((await res.json()).paths || {});
    } catch {
      recordingsServed = false;
    }
  }
  return recordingsServed;
}

/** The detail list of a 422 as lines "where: what" (else the error's own words). */
function problems(err) {
  if (err instanceof ApiError && Array.isArray(err.detail)) {
    return err.detail.map((d) => {
      const loc = Array.isArray(d.loc) ? d.loc.filter((p) => p !== "body").join(".") : "";
      return loc ? `${loc}: ${d.msg}` : String(d.msg);
    });
  }
  if (err instanceof ApiError && typeof err.detail === "string") return [err.detail];
  return [err instanceof Error ? err.message : String(err)];
}

// ---------------------------------------------------------------------------------- the page
/** Render the set-up page of project `pid` (`step`: one step alone, or null for all). */
export async function renderSetup(ui, pid, step, isCurrent) {
  const { $, el, crumbs, guarded, clearError, toast, openIn3D } = ui;
  let alive = true;
  const blobUrls = [];
  ui.addCleanup(() => {
    alive = false;
    blobUrls.forEach((u) => URL.revokeObjectURL(u));
  });
  const live = () => alive && isCurrent();
  const only = STEPS.some(([k]) => k === step) ? step : null;

  const field = (label, input, hint) =>
    el("label", {}, label, hint ? el("span", { class: "small muted" }, ` ${hint}`) : null, input);
  const num = (id, value, attrs = {}) => el("input", { id, type: "number", step: "any", value, required: true, ...attrs });
  const needs = (text) => el("p", { class: "small needs" }, el("b", {}, "Needs: "), text);
  const produced = (id) => el("p", { class: "small produced", id }, el("b", {}, "Produced: "), "…");
  const bar = (id) => el("div", { class: "progress", hidden: true, id: `${id}-box` },
    el("div", { class: "progress-bar", id: `${id}-bar` }));
  const card = (key, title, ...children) => el("section", {
    class: "card setup-step", id: `step-${key}`, dataset: { step: key }, hidden: only != null && only !== key,
  }, el("div", { class: "row" },
    el("h2", {}, `${STEPS.findIndex(([k]) => k === key) + 1} · ${title}`),
    el("span", { class: "spacer" }),
    only ? null : el("a", { class: "small", href: `#/p/${pid}/setup/${key}` }, "this step alone")), ...children);

  crumbs([["Projects", "#/"], [`project ${pid}`, `#/p/${pid}`], ["Set-up"]]);
  const page = el("section", { class: "page setup", dataset: { page: "setup", step: only || "all" } },
    el("div", { class: "page-head" },
      el("h1", { id: "setup-title" }, "Set-up"),
      el("nav", { class: "row wrap setup-nav", id: "setup-nav" },
        el("a", { class: `btn small${only ? "" : " primary"}`, href: `#/p/${pid}/setup` }, "All steps"),
        ...STEPS.map(([k, label], i) => el("a", {
          class: `btn small${only === k ? " primary" : ""}`, href: `#/p/${pid}/setup/${k}`, dataset: { step: k },
        }, `${i + 1} ${label}`)),
        el("a", { class: "btn ghost small", href: `#/p/${pid}`, id: "setup-back" }, "← Project"))),

    // ------------------------------------------------------------------ cameras
    card("cameras", "Cameras",
      needs("the camera's intrinsics, or 3 or more photos of a checkerboard (the whole board in each, "
        + "from different angles, all of one size)."),
      produced("cameras-produced"),
      el("div", { class: "grid-2" },
        el("form", { id: "board-form", class: "sub" },
          el("h3", {}, "From checkerboard photos"),
          el("p", { class: "small muted" }, "The server finds the inner corners itself (OpenCV) and stores a new camera; "
            + "the board is counted by its inner corners (a board of 8 × 6 squares has 7 × 5)."),
          field("Photos (PNG / JPEG)", el("input", { id: "board-files", type: "file", accept: "image/png,image/jpeg", multiple: true, required: true })),
          el("div", { class: "row" },
            field("Inner corners across", num("board-cols", 7, { min: 3, max: 100, step: 1 })),
            field("down", num("board-rows", 5, { min: 3, max: 100, step: 1 })),
            field("Square", num("board-square", 25, { min: 0.1, max: 1000 }), "mm")),
          field("Camera name", el("input", { id: "board-name", value: "calibrated", maxlength: 200 })),
          el("button", { class: "btn primary", type: "submit", id: "board-run" }, "Find corners and calibrate"),
          bar("board"),
          el("p", { class: "small", id: "board-status", role: "status" })),
        el("form", { id: "camera-form", class: "sub" },
          el("h3", { id: "camera-form-title" }, "Intrinsics by hand"),
          field("Name", el("input", { id: "cam-name", maxlength: 200, placeholder: "e.g. wrist camera" })),
          el("div", { class: "row" },
            field("Width", num("cam-width", 640, { min: 1, step: 1 }), "px"),
            field("Height", num("cam-height", 480, { min: 1, step: 1 }), "px")),
          el("div", { class: "row" },
            field("fx", num("cam-fx", 600, { min: 0 }), "px"), field("fy", num("cam-fy", 600, { min: 0 }), "px"),
            field("cx", num("cam-cx", 320), "px"), field("cy", num("cam-cy", 240), "px")),
          field("Distortion", el("input", { id: "cam-dist", placeholder: "k1, k2, p1, p2, k3 (empty: none)" }), "OpenCV order"),
          el("div", { class: "row" },
            el("button", { class: "btn primary", type: "submit", id: "cam-save" }, "Add camera"),
            el("button", { class: "btn", type: "button", id: "cam-cancel", hidden: true }, "Cancel edit")))),
      el("div", { id: "board-result", hidden: true }),
      el("div", { id: "board-refused", class: "refused", hidden: true }),
      el("table", { class: "table", id: "camera-table" },
        el("thead", {}, el("tr", {}, ...["id", "Name", "Size", "fx", "fy", "cx", "cy", "Distortion", ""].map((h) => el("th", {}, h)))),
        el("tbody", { id: "camera-rows" }))),

    // ------------------------------------------------------------------ calibration
    card("calibration", "Calibration",
      needs("point pairs touched with the tracker's pen at known robot positions (tracker to robot); "
        + "the robot's flange poses and the board's poses seen by the camera (hand-eye); the table's height."),
      produced("calibration-produced"),
      el("div", { class: "grid-3" },
        el("form", { id: "tracker-form", class: "sub" },
          el("h3", {}, "Tracker to robot"),
          el("p", { class: "small muted" }, "A pair a line: tracker x, y, z, robot x, y, z (m), commas or spaces; "
            + "a header line is skipped. At least 3 pairs, not on one line."),
          el("textarea", { id: "tracker-csv", rows: 6, wrap: "off", placeholder: "tx,ty,tz,rx,ry,rz\n0,0,0,0.5,0,0\n…", "aria-label": "point pairs (CSV)" }),
          field("or a CSV file", el("input", { id: "tracker-file", type: "file", accept: ".csv,.txt,text/csv,text/plain" })),
          el("button", { class: "btn primary", type: "submit", id: "tracker-fit" }, "Fit T_robot_tracker"),
          el("div", { id: "tracker-result", class: "small", hidden: true })),
        el("form", { id: "handeye-form", class: "sub" },
          el("h3", {}, "Hand-eye (flange to camera)"),
          el("p", { class: "small muted" }, 'JSON: {"T_robot_flange": [4x4, …], "T_camera_board": [4x4, …]}, a pair per view '
            + "(3 or more, rotating about two axes)."),
          el("textarea", { id: "handeye-json", rows: 6, wrap: "off", "aria-label": "board poses (JSON)",
            placeholder: '{"T_robot_flange": [[[1,0,0,0.4],…],…],\n "T_camera_board": [[[1,0,0,0],…],…]}' }),
          field("or a JSON file", el("input", { id: "handeye-file", type: "file", accept: ".json,application/json" })),
          el("button", { class: "btn primary", type: "submit", id: "handeye-fit" }, "Fit T_flange_camera"),
          el("div", { id: "handeye-result", class: "small", hidden: true })),
        el("form", { id: "table-form", class: "sub" },
          el("h3", {}, "Table height"),
          el("p", { class: "small muted" }, "The table's plane z in the robot frame; the transforms stay as they are."),
          field("Table z", num("table-z", 0, { min: -100, max: 100 }), "m"),
          el("button", { class: "btn primary", type: "submit", id: "table-save" }, "Save table height"),
          el("p", { class: "small", id: "table-status", role: "status" }))),
      el("div", { id: "calibration-current", class: "small" })),

    // ------------------------------------------------------------------ trajectory
    card("trajectory", "Trajectory",
      needs("the hand-eye calibration (the camera poses follow from the flange poses through it), "
        + "and the ellipsoid the camera moves on, looking at its centre."),
      produced("trajectory-produced"),
      el("form", { id: "traj-form", class: "sub" },
        el("p", { class: "small muted" }, "Poses on x = a sin(zenith) sin(azimuth) + x0, y = −b sin(zenith) cos(azimuth) + y0, "
          + "z = c cos(zenith) + z0, the angles going evenly from start to end."),
        el("div", { class: "row wrap" },
          field("Centre x", num("traj-x", 0.5), "m"), field("y", num("traj-y", 0), "m"), field("z", num("traj-z", 0), "m"),
          field("Semi-axis a", num("traj-a", 0.3, { min: 0 }), "m"), field("b", num("traj-b", 0.3, { min: 0 }), "m"),
          field("c", num("traj-c", 0.3, { min: 0 }), "m")),
        el("div", { class: "row wrap" },
          field("Zenith from", num("traj-zen0", 20), "°"), field("to", num("traj-zen1", 50), "°"),
          field("Azimuth from", num("traj-az0", -60), "°"), field("to", num("traj-az1", 60), "°"),
          field("Poses", num("traj-count", 8, { min: 1, max: 10000, step: 1 }))),
        el("div", { class: "row wrap" },
          el("button", { class: "btn primary", type: "submit", id: "traj-plan" }, "Plan poses"),
          el("button", { class: "btn", type: "button", id: "traj-save", disabled: true,
            title: "Store these as the project's trajectory: the 3D view shows them" }, "Save as the project's trajectory"),
          el("button", { class: "btn", type: "button", id: "traj-download", disabled: true }, "Download JSON"),
          el("button", { class: "btn", type: "button", id: "traj-3d",
            title: "Open the project in the 3D view (the stored trajectory's camera frustums), signed in" }, "Show in 3D ↗"))),
      el("p", { class: "small", id: "traj-status", role: "status" }),
      el("div", { class: "scroll" }, el("table", { class: "table", id: "traj-table", hidden: true },
        el("thead", {}, el("tr", {}, ...["#", "Camera position (m)", "Looking along", "Flange position (m)"].map((h) => el("th", {}, h)))),
        el("tbody", { id: "traj-rows" })))),

    // ------------------------------------------------------------------ import
    card("import", "Import a recording",
      needs('a zip of the images with a poses.json: {"camera_id": id, "images": [{"file": "a.png", '
        + '"T_robot_flange": 4x4}, …]} (or {"a.png": 4x4, …}); the camera must be one of the project\'s. '
        + "All of it is checked before anything is stored."),
      produced("import-produced"),
      el("form", { id: "import-form", class: "sub" },
        el("div", { class: "row wrap" },
          field("Recording (zip)", el("input", { id: "import-file", type: "file", accept: ".zip,application/zip", required: true })),
          el("label", { id: "import-recording-box", hidden: true }, "Into recording ",
            el("select", { id: "import-recording" })),
          el("button", { class: "btn primary", type: "submit", id: "import-run" }, "Import")),
        bar("import"),
        el("p", { class: "small", id: "import-status", role: "status" }),
        el("div", { id: "import-errors", class: "refused", hidden: true }),
        el("ul", { id: "import-result", class: "list compact", hidden: true }))),

    // ------------------------------------------------------------------ instances
    card("instances", "3D instances",
      needs("the pen's points along each DLO (m; in the tracker frame they are mapped with T_robot_tracker), "
        + "its diameter and category."),
      produced("instances-produced"),
      el("form", { id: "inst-form", class: "sub" },
        el("div", { class: "grid-2" },
          el("div", {},
            field("Pen points (CSV or JSON)", el("input", { id: "inst-file", type: "file", accept: ".csv,.txt,.json,text/csv,application/json" })),
            el("textarea", { id: "inst-text", rows: 5, wrap: "off", "aria-label": "pen points",
              placeholder: "x,y,z a line (one DLO), or instance,x,y,z (a DLO per instance), or JSON [[x,y,z],…]" })),
          el("div", {},
            el("div", { class: "row wrap" },
              field("Category", el("select", { id: "inst-category" })),
              field("Diameter", num("inst-diameter", 8, { min: 0.01, max: 200 }), "mm"),
              field("Frame", el("select", { id: "inst-frame" },
                el("option", { value: "tracker", title: "the pen's own frame: mapped with T_robot_tracker" }, "tracker"), el("option", { value: "robot" }, "robot")))),
            el("label", { id: "inst-recording-box", hidden: true }, "Recording ", el("select", { id: "inst-recording" })),
            el("button", { class: "btn primary", type: "submit", id: "inst-add" }, "Add instances"),
            el("p", { class: "small", id: "inst-status", role: "status" })))),
      el("table", { class: "table", id: "inst-table" },
        el("thead", {}, el("tr", {}, ...["id", "Category", "Diameter (mm)", "Frame", "Points", "Length (m)", "Recording", ""].map((h) => el("th", {}, h)))),
        el("tbody", { id: "inst-rows" })),
      el("p", { class: "muted small", id: "inst-empty", hidden: true }, "No 3D instances yet.")));
  $("#view").replaceChildren(page);

  const project = await guarded(() => ui.getProject(pid));
  if (!project || !live()) return;
  crumbs([["Projects", "#/"], [project.name, `#/p/${pid}`], ["Set-up"]]);
  $("#setup-title").textContent = `Set-up · ${project.name}`;
  $("#inst-category").replaceChildren(...project.categories.map((c) => el("option", { value: c }, c)));

  const setProduced = (id, ...parts) =>
    $(`#${id}`).replaceChildren(el("b", {}, "Produced: "), ...parts);
  const withFile = async (input, textarea) => {
    const f = input.files[0];
    if (f) { textarea.value = await f.text(); input.value = ""; }
    return textarea.value;
  };
  const showBar = (id, frac, status = "running") => {
    $(`#${id}-box`).hidden = false;
    $(`#${id}-bar`).style.width = `${Math.round(frac * 100)}%`;
    $(`#${id}-bar`).className = `progress-bar ${status}`;
    $(`#${id}-box`).dataset.progress = String(Math.round(frac * 100));
  };
  const refusedList = (box, title, lines) => {
    box.hidden = false;
    box.replaceChildren(el("p", { class: "error-text small" }, title),
      el("ul", { class: "small" }, ...lines.map((t) => el("li", {}, t))));
  };

  // ---------------------------------------------------------------------- recordings
  let recordings = null; // null: the server serves none
  async function loadRecordings() {
    if (!(await servesRecordings())) return;
    const got = await api(`/projects/${pid}/recordings?limit=100`);
    recordings = got.items;
    for (const id of ["import-recording", "inst-recording"]) {
      const sel = $(`#${id}`);
      const keep = sel.value;
      sel.replaceChildren(el("option", { value: "" }, "the project's default recording"),
        ...recordings.map((r) => el("option", { value: String(r.id) }, `${r.name} (${plural(r.images, "image")})`)));
      if ([...sel.options].some((o) => o.value === keep)) sel.value = keep;
      $(`#${id}-box`).hidden = false;
    }
  }
  const recordingName = (id) => (id == null ? "default" : (recordings || []).find((r) => r.id === id)?.name ?? `#${id}`);

  // ---------------------------------------------------------------------- cameras
  let editing = null; // the camera being edited, or null: a new one
  let cameras = [];
  function resetCameraForm() {
    editing = null;
    $("#camera-form-title").textContent = "Intrinsics by hand";
    $("#cam-save").textContent = "Add camera";
    $("#cam-cancel").hidden = true;
  }
  async function loadCameras() {
    cameras = await listAll(`/projects/${pid}/cameras`);
    if (!live()) return;
    $("#camera-rows").replaceChildren(...cameras.map((c) => el("tr", { dataset: { id: String(c.id) } },
      el("td", {}, String(c.id)), el("td", {}, c.name || "–"), el("td", {}, `${c.width} × ${c.height}`),
      el("td", {}, fmt(c.fx, 1)), el("td", {}, fmt(c.fy, 1)), el("td", {}, fmt(c.cx, 1)), el("td", {}, fmt(c.cy, 1)),
      el("td", { class: "small" }, c.dist.map((d) => fmt(d, 4)).join(", ")),
      el("td", {},
        el("button", { class: "btn small", type: "button", onclick: () => editCamera(c) }, "Edit"),
        el("button", { class: "btn small danger", type: "button", onclick: (ev) => deleteCamera(c, ev.currentTarget) }, "Delete")))));
    $("#camera-table").hidden = cameras.length === 0;
    setProduced("cameras-produced", cameras.length
      ? `${plural(cameras.length, "camera")}: ${cameras.map((c) => `${c.name || "camera"} (id ${c.id}, ${c.width} × ${c.height})`).join(", ")}.`
      : "no camera yet.");
  }
  function editCamera(c) {
    editing = c;
    $("#camera-form-title").textContent = `Edit camera ${c.id}`;
    $("#cam-save").textContent = "Save camera";
    $("#cam-cancel").hidden = false;
    for (const k of ["name", "width", "height", "fx", "fy", "cx", "cy"]) $(`#cam-${k}`).value = c[k];
    $("#cam-dist").value = c.dist.some((d) => d !== 0) ? c.dist.join(", ") : "";
    $("#cam-name").focus();
  }
  async function deleteCamera(c, button) {
    if (!confirm(`Delete camera ${c.id} (${c.name || "unnamed"})?`)) return;
    await guarded(async () => {
      await api(`/projects/${pid}/cameras/${c.id}`, { method: "DELETE" });
      toast(`Camera ${c.id} deleted`);
      if (editing?.id === c.id) resetCameraForm();
      await loadCameras();
    }, button);
  }
  $("#cam-cancel").addEventListener("click", resetCameraForm);
  $("#camera-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    guarded(async () => {
      const distText = $("#cam-dist").value.trim();
      const dist = distText ? distText.split(/[,;\s]+/).map(Number) : null;
      if (dist && !dist.every(Number.isFinite)) throw new Error("Distortion: give numbers separated by commas (k1, k2, p1, p2, k3), or leave it empty.");
      const body = { name: $("#cam-name").value.trim() };
      for (const k of ["width", "height"]) body[k] = Math.round(+$(`#cam-${k}`).value);
      for (const k of ["fx", "fy", "cx", "cy"]) body[k] = +$(`#cam-${k}`).value;
      body.dist = dist;
      if (editing) {
        await api(`/projects/${pid}/cameras/${editing.id}`, { method: "PATCH", json: body });
        toast(`Camera ${editing.id} saved`);
      } else {
        const cam = await api(`/projects/${pid}/cameras`, { method: "POST", json: body });
        toast(`Camera ${cam.id} added`);
      }
      clearError();
      resetCameraForm();
      await loadCameras();
    }, $("#cam-save"));
  });

  /** The photo `file` drawn with its detected corners (the first one ringed: the board's
   * origin), about 300 px wide. */
  async function photoFigure(file, photo, k) {
    const url = URL.createObjectURL(file);
    blobUrls.push(url);
    const img = new Image();
    img.src = url;
    await img.decode();
    const scale = Math.min(1, 300 / img.naturalWidth);
    const canvas = el("canvas", {
      id: `board-photo-${k}`, width: Math.round(img.naturalWidth * scale), height: Math.round(img.naturalHeight * scale),
      dataset: { corners: String(photo.corners_px.length) },
    });
    const g = canvas.getContext("2d");
    g.drawImage(img, 0, 0, canvas.width, canvas.height);
    g.strokeStyle = "rgba(255,140,0,0.9)";
    g.lineWidth = 1.5;
    g.beginPath();
    photo.corners_px.forEach(([u, v], i) => {
      // pixel centres at integer coordinates (CONTRACT section 1): +0.5 to the canvas' grid
      const x = (u + 0.5) * scale;
      const y = (v + 0.5) * scale;
      if (i) g.lineTo(x, y); else g.moveTo(x, y);
    });
    g.stroke();
    photo.corners_px.forEach(([u, v], i) => {
      g.fillStyle = i === 0 ? "#e5484d" : "#1f9d55";
      g.beginPath();
      g.arc((u + 0.5) * scale, (v + 0.5) * scale, i === 0 ? 4 : 2.5, 0, 2 * Math.PI);
      g.fill();
    });
    return el("figure", { class: "board-photo", dataset: { file: photo.file_name } }, canvas,
      el("figcaption", { class: "small" }, el("b", {}, photo.file_name), ` · ${photo.corners_px.length} corners · `,
        el("span", { class: "reproj" }, `${fmt(photo.reprojection_rms_px, 3)} px`), " reprojection RMS"));
  }

  $("#board-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const files = [...$("#board-files").files];
    const status = $("#board-status");
    $("#board-refused").hidden = true;
    guarded(async () => {
      const form = new FormData();
      for (const f of files) form.append("files", f, f.name);
      form.append("board_cols", String(Math.round(+$("#board-cols").value)));
      form.append("board_rows", String(Math.round(+$("#board-rows").value)));
      form.append("square_m", String(+$("#board-square").value / 1000));
      form.append("name", $("#board-name").value.trim() || "calibrated");
      status.className = "small";
      status.textContent = `Sending ${plural(files.length, "photo")}…`;
      showBar("board", 0);
      let cam;
      try {
        cam = await uploadWithProgress(`/projects/${pid}/cameras/calibrate/photos`, form, {
          onProgress: (sent, total) => {
            if (total) showBar("board", sent / total);
            if (total && sent >= total) status.textContent = "Finding the corners and calibrating…";
          },
        });
      } catch (err) {
        showBar("board", 1, "failed");
        status.className = "small error-text";
        status.textContent = "Not calibrated: nothing was stored.";
        if (err instanceof ApiError && err.status === 422) {
          const named = (err.detail || []).filter((d) => Array.isArray(d.loc) && d.loc[1] === "files" && d.loc.length === 3);
          if (named.length) status.textContent = `Not calibrated: ${plural(named.length, "photo")} refused (below); nothing was stored. `
            + "Leave them out, or check the board's corner counts.";
          refusedList($("#board-refused"), "What was wrong:", problems(err));
        }
        throw err;
      }
      if (!live()) return;
      clearError();
      showBar("board", 1, "succeeded");
      status.className = "small ok-text";
      status.textContent = `Camera ${cam.camera_id} “${cam.name}” stored: ${cam.width} × ${cam.height} px, `
        + `fx ${fmt(cam.fx, 1)}, fy ${fmt(cam.fy, 1)}, cx ${fmt(cam.cx, 1)}, cy ${fmt(cam.cy, 1)}; RMS ${fmt(cam.rms_px, 3)} px.`;
      const byName = new Map(files.map((f) => [f.name, f]));
      const figures = await Promise.all(cam.photos.map((p, k) => photoFigure(byName.get(p.file_name) || files[k], p, k)));
      if (!live()) return;
      const result = $("#board-result");
      result.hidden = false;
      result.dataset.cameraId = String(cam.camera_id);
      result.replaceChildren(
        el("h3", {}, `Corners found, camera ${cam.camera_id} · overall RMS `, el("span", { id: "board-rms" }, `${fmt(cam.rms_px, 3)} px`)),
        el("div", { class: "board-photos" }, ...figures));
      toast(`Camera ${cam.camera_id} calibrated`);
      await loadCameras();
    }, $("#board-run"));
  });

  // ---------------------------------------------------------------------- calibration
  let calibration = null;
  async function loadCalibration() {
    calibration = await api(`/projects/${pid}/calibration`);
    if (!live()) return;
    const info = calibration.info || {};
    const tr = info.tracker;
    const he = info.hand_eye;
    const isEye = (T) => T.every((row, i) => row.every((v, j) => v === (i === j ? 1 : 0)));
    const words = [];
    words.push(tr ? `T_robot_tracker fitted to ${plural(tr.pairs, "pair")}, RMS ${fmt(tr.rms_error * 1000, 2)} mm`
      : isEye(calibration.T_robot_tracker) ? "T_robot_tracker: not set (identity)" : "T_robot_tracker set");
    words.push(he ? `T_flange_camera from ${plural(he.views, "view")}, ${fmt(he.rotation_error_deg, 3)}° / ${fmt(he.translation_error_m * 1000, 2)} mm`
      : isEye(calibration.T_flange_camera) ? "T_flange_camera: not set (identity)" : "T_flange_camera set");
    words.push(`table z ${fmt(calibration.table_z, 4)} m`);
    setProduced("calibration-produced", `${words.join("; ")}.`);
    $("#table-z").value = String(calibration.table_z);
    const matrix = (T) => el("pre", { class: "matrix" }, T.map((r) => r.map((v) => fmt(v, 4).padStart(8)).join(" ")).join("\n"));
    $("#calibration-current").replaceChildren(
      el("div", { class: "row wrap matrices" },
        el("div", {}, el("b", {}, "T_robot_tracker"), matrix(calibration.T_robot_tracker)),
        el("div", {}, el("b", {}, "T_flange_camera"), matrix(calibration.T_flange_camera))));
  }
  $("#tracker-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    guarded(async () => {
      const text = await withFile($("#tracker-file"), $("#tracker-csv"));
      let body;
      try { body = parsePairs(text); } catch (err) { throw new Error(`Point pairs: ${err.message}. Nothing was sent.`); }
      const fit = await api(`/projects/${pid}/calibration/tracker`, { method: "POST", json: body });
      if (!live()) return;
      clearError();
      const worst = fit.residuals.indexOf(Math.max(...fit.residuals));
      const box = $("#tracker-result");
      box.hidden = false;
      box.replaceChildren(
        el("p", {}, "Stored. RMS error ", el("b", { id: "tracker-rms" }, `${fmt(fit.rms_error * 1000, 3)} mm`),
          ` over ${plural(fit.residuals.length, "pair")}; the largest residual is pair ${worst + 1}.`),
        el("table", { class: "table", id: "tracker-residuals" },
          el("thead", {}, el("tr", {}, el("th", {}, "Pair"), el("th", {}, "Tracker (m)"), el("th", {}, "Robot (m)"), el("th", {}, "Residual (mm)"))),
          el("tbody", {}, ...fit.residuals.map((r, i) => el("tr", { class: i === worst ? "worst" : "", dataset: { pair: String(i + 1) } },
            el("td", {}, String(i + 1)), el("td", {}, vec(body.tracker_points[i])), el("td", {}, vec(body.robot_points[i])),
            el("td", { class: "residual" }, fmt(r * 1000, 3)))))));
      toast(`T_robot_tracker fitted: RMS ${fmt(fit.rms_error * 1000, 2)} mm`);
      await loadCalibration();
    }, $("#tracker-fit"));
  });
  $("#handeye-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    guarded(async () => {
      const text = await withFile($("#handeye-file"), $("#handeye-json"));
      let body;
      try { body = JSON.parse(text); } catch (err) { throw new Error(`Board poses: not valid JSON (${err.message}). Nothing was sent.`); }
      const got = await api(`/projects/${pid}/calibration/hand-eye`, { method: "POST", json: body });
      if (!live()) return;
      clearError();
      const box = $("#handeye-result");
      box.hidden = false;
      box.replaceChildren(el("p", {}, "Stored. Rotation error ", el("b", { id: "handeye-rotation" }, `${fmt(got.rotation_error_deg, 3)}°`),
        ", translation error ", el("b", {}, `${fmt(got.translation_error_m * 1000, 2)} mm`),
        got.reprojection_rms_px != null ? `, reprojection RMS ${fmt(got.reprojection_rms_px, 2)} px` : "", "."));
      toast("T_flange_camera fitted");
      await loadCalibration();
    }, $("#handeye-fit"));
  });
  $("#table-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    guarded(async () => {
      const body = {
        T_robot_tracker: calibration.T_robot_tracker,
        T_flange_camera: calibration.T_flange_camera,
        table_z: +$("#table-z").value,
      };
      await api(`/projects/${pid}/calibration`, {
        method: "PUT", json: body, headers: { "If-Match": String(calibration.version) },
      });
      if (!live()) return;
      clearError();
      $("#table-status").textContent = `Saved: the table is at z = ${fmt(body.table_z, 4)} m.`;
      toast("Table height saved");
      await loadCalibration();
    }, $("#table-save"));
  });

  // ---------------------------------------------------------------------- trajectory
  let planned = null; // {request, poses} of the last plan
  function trajectoryRequest() {
    const v = (id) => +$(`#${id}`).value;
    return {
      center: [v("traj-x"), v("traj-y"), v("traj-z")],
      axes: [v("traj-a"), v("traj-b"), v("traj-c")],
      zenith: [v("traj-zen0") * DEG, v("traj-zen1") * DEG],
      azimuth: [v("traj-az0") * DEG, v("traj-az1") * DEG],
      count: Math.round(v("traj-count")),
    };
  }
  function showPoses(poses) {
    $("#traj-table").hidden = poses.length === 0;
    $("#traj-table").dataset.count = String(poses.length);
    $("#traj-rows").replaceChildren(...poses.map((p, i) => el("tr", {},
      el("td", {}, String(i + 1)), el("td", {}, vec(position(p.T_robot_camera))),
      el("td", {}, vec(zAxis(p.T_robot_camera), 2)), el("td", {}, vec(position(p.T_robot_flange))))));
  }
  async function loadTrajectory() {
    const stored = await api(`/projects/${pid}/trajectory`);
    if (!live()) return;
    setProduced("trajectory-produced", stored.poses.length
      ? `the project's trajectory: ${plural(stored.poses.length, "pose")}${stored.request ? " planned on an ellipsoid" : " given"}.`
      : "no trajectory stored yet (plan one, then save it).");
    if (!planned && stored.poses.length) showPoses(stored.poses);
    return stored;
  }
  $("#traj-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    guarded(async () => {
      const request = trajectoryRequest();
      const got = await api(`/projects/${pid}/trajectory`, { method: "POST", json: request });
      if (!live()) return;
      clearError();
      planned = { request, poses: got.poses };
      showPoses(got.poses);
      $("#traj-save").disabled = false;
      $("#traj-download").disabled = false;
      $("#traj-status").textContent = `Planned ${plural(got.poses.length, "pose")} (not stored yet: save them to see them in the 3D view).`;
    }, $("#traj-plan"));
  });
  $("#traj-save").addEventListener("click", () => guarded(async () => {
    await api(`/projects/${pid}/trajectory`, { method: "PUT", json: planned.request });
    if (!live()) return;
    $("#traj-status").textContent = `Saved: the project's trajectory is these ${plural(planned.poses.length, "pose")}; `
      + "“Show in 3D” opens them.";
    toast("Trajectory saved");
    await loadTrajectory();
  }, $("#traj-save")));
  $("#traj-download").addEventListener("click", () => {
    const blob = new Blob([JSON.stringify(planned, null, 1)], { type: "application/json" });
    const url = URL.createObjectURL(blob);
    const a = el("a", { href: url, download: `trajectory-project-${pid}.json` });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  });
  $("#traj-3d").addEventListener("click", () => guarded(() => openIn3D({ project_id: pid }), $("#traj-3d")));

  // ---------------------------------------------------------------------- import
  async function loadImageCount() {
    const got = await api(`/projects/${pid}/images?limit=1`);
    if (!live()) return;
    setProduced("import-produced", `${plural(got.total, "image")} in the project`,
      recordings?.length ? ` (${recordings.map((r) => `${r.name}: ${r.images}`).join(", ")})` : "", ".");
  }
  $("#import-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const file = $("#import-file").files[0];
    if (!file) return;
    const status = $("#import-status");
    $("#import-errors").hidden = true;
    $("#import-result").hidden = true;
    guarded(async () => {
      const form = new FormData();
      form.append("file", file, file.name);
      const rec = $("#import-recording").value;
      if (rec) form.append("recording_id", rec);
      status.className = "small";
      status.textContent = `Uploading ${file.name}…`;
      showBar("import", 0);
      let got;
      try {
        got = await uploadWithProgress(`/projects/${pid}/images/import`, form, {
          onProgress: (sent, total) => {
            if (!total) return;
            showBar("import", sent / total);
            status.textContent = sent < total
              ? `Uploading ${file.name}: ${Math.round((100 * sent) / total)} % of ${(total / 1e6).toFixed(1)} MB…`
              : `Uploaded ${file.name}; the server checks every image and pose…`;
          },
        });
      } catch (err) {
        showBar("import", 1, "failed");
        status.className = "small error-text";
        status.textContent = `Not imported: ${file.name} was refused, nothing of it was stored.`;
        if (err instanceof ApiError && err.status >= 400 && err.status < 500) {
          refusedList($("#import-errors"), "What was wrong (fix it in the zip, then import again):", problems(err));
        }
        throw err;
      }
      if (!live()) return;
      clearError();
      showBar("import", 1, "succeeded");
      status.className = "small ok-text";
      status.textContent = `Imported ${plural(got.images.length, "image")} from ${file.name}`
        + (recordings ? ` into ${rec ? recordingName(+rec) : "the default recording"}` : "") + ".";
      const list = $("#import-result");
      list.hidden = false;
      list.replaceChildren(...got.images.map((im) => el("li", { dataset: { id: String(im.id) } },
        el("a", { href: `#/p/${pid}/i/${im.id}` }, im.file_name),
        el("span", { class: "small muted" }, ` ${im.width} × ${im.height}, camera ${im.camera_id ?? "–"}, `
          + (im.T_robot_flange ? "posed" : "no pose")))));
      $("#import-file").value = "";
      toast(status.textContent);
      await loadRecordings();
      await loadImageCount();
    }, $("#import-run"));
  });

  // ---------------------------------------------------------------------- instances
  let instances = [];
  async function loadInstances() {
    instances = await listAll(`/projects/${pid}/instances`);
    if (!live()) return;
    $("#inst-rows").replaceChildren(...instances.map(instanceRow));
    $("#inst-table").hidden = instances.length === 0;
    $("#inst-empty").hidden = instances.length > 0;
    setProduced("instances-produced", instances.length
      ? `${plural(instances.length, "3D instance")}, ${instances.reduce((s, i) => s + i.points.length, 0)} pen points in all.`
      : "no 3D instance yet.");
  }
  function instanceRow(inst) {
    const tr = el("tr", { dataset: { id: String(inst.id) } },
      el("td", {}, String(inst.id)), el("td", { class: "category" }, inst.category),
      el("td", { class: "diameter" }, fmt(inst.diameter * 1000, 2)), el("td", {}, inst.frame),
      el("td", {}, String(inst.points.length)), el("td", {}, fmt(lengthOf(inst.points), 3)),
      el("td", {}, recordings ? recordingName(inst.recording_id ?? null) : "–"),
      el("td", {},
        el("button", { class: "btn small", type: "button", onclick: () => tr.replaceWith(editRow(inst)) }, "Edit"),
        el("button", { class: "btn small danger", type: "button", onclick: (ev) => deleteInstance(inst, ev.currentTarget) }, "Delete")));
    return tr;
  }
  function editRow(inst) {
    const cat = el("select", { class: "edit-category" },
      ...[...new Set([...project.categories, inst.category])].map((c) => el("option", { value: c, selected: c === inst.category }, c)));
    const dia = el("input", { class: "edit-diameter", type: "number", step: "any", min: 0.01, max: 200, value: +(inst.diameter * 1000).toFixed(4) });
    const frame = el("select", { class: "edit-frame" }, ...["tracker", "robot"].map((f) => el("option", { value: f, selected: f === inst.frame }, f)));
    const tr = el("tr", { dataset: { id: String(inst.id) }, class: "editing" },
      el("td", {}, String(inst.id)), el("td", {}, cat), el("td", {}, dia), el("td", {}, frame),
      el("td", {}, String(inst.points.length)), el("td", {}, fmt(lengthOf(inst.points), 3)),
      el("td", {}, recordings ? recordingName(inst.recording_id ?? null) : "–"),
      el("td", {},
        el("button", { class: "btn small primary", type: "button", onclick: (ev) => guarded(async () => {
          const body = { category: cat.value, diameter: +dia.value / 1000, frame: frame.value, version: inst.version };
          await api(`/projects/${pid}/instances/${inst.id}`, { method: "PATCH", json: body });
          clearError();
          toast(`Instance ${inst.id} saved`);
          await loadInstances();
        }, ev.currentTarget) }, "Save"),
        el("button", { class: "btn small", type: "button", onclick: () => tr.replaceWith(instanceRow(inst)) }, "Cancel")));
    return tr;
  }
  async function deleteInstance(inst, button) {
    if (!confirm(`Delete 3D instance ${inst.id} (${inst.category})? Its machine masks go with it.`)) return;
    await guarded(async () => {
      await api(`/projects/${pid}/instances/${inst.id}`, { method: "DELETE" });
      toast(`Instance ${inst.id} deleted`);
      await loadInstances();
    }, button);
  }
  $("#inst-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const status = $("#inst-status");
    guarded(async () => {
      const text = await withFile($("#inst-file"), $("#inst-text"));
      let lines;
      try { lines = parsePenPoints(text); } catch (err) { throw new Error(`Pen points: ${err.message}. Nothing was sent.`); }
      const rec = $("#inst-recording").value;
      const base = { category: $("#inst-category").value, diameter: +$("#inst-diameter").value / 1000, frame: $("#inst-frame").value };
      if (rec) base.recording_id = +rec;
      const made = [];
      try {
        for (const [k, points] of lines.entries()) {
          status.textContent = `Adding DLO ${k + 1} of ${lines.length}…`;
          made.push(await api(`/projects/${pid}/instances`, { method: "POST", json: { ...base, points } }));
        }
      } catch (err) {
        status.className = "small error-text";
        status.textContent = `Stopped at DLO ${made.length + 1} of ${lines.length}: ${made.length ? `the ${made.length} before it are stored` : "nothing was stored"}; see the message above.`;
        if (made.length) await loadInstances();
        throw err;
      }
      if (!live()) return;
      clearError();
      status.className = "small ok-text";
      status.textContent = `Added ${plural(made.length, "3D instance")} (id${made.length === 1 ? "" : "s"} ${made.map((m) => m.id).join(", ")}).`;
      toast(status.textContent);
      await loadInstances();
    }, $("#inst-add"));
  });

  // ---------------------------------------------------------------------- first load
  await guarded(async () => {
    await loadRecordings();
    await Promise.all([loadCameras(), loadCalibration(), loadTrajectory(), loadImageCount(), loadInstances()]);
  });
  if (live()) page.dataset.ready = "1";
}
