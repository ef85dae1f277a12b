// The planning pages: the list of planning sessions with a form that creates one (target I, L,
// S, U or drawn by clicking on the table), and one session: its shapes to scale on the table
// (current = last observed, target, predicted), the next action as an arrow with its gripper
// poses, plots of the error and of the kd / kb estimates per step, each step's observation (its
// mask with the line graph on it), the upload of a new observation and the simulated closed loop
// (the experiment job) with its progress and plot. No libraries: canvas and inline SVG.
//
// Table coordinates are the robot frame's x, y in metres; the table canvas draws +x to the right
// and +y up, one scale for both axes.
import { api, ApiError, fetchBlob, listAll } from "../api.js";

const TARGETS = ["I", "L", "S", "U"];
const DRAW_BOX = { x0: 0.1, x1: 0.8, y0: -0.28, y1: 0.28 }; // the drawing canvas's table region, m
const COLOURS = {
  current: "#2f6fed", target: "#1f9d55", predicted: "#e07b00", edge: "#d93a3a",
  band: "rgba(47,111,237,0.16)", grid: "#e6e9ef", ink: "#1d2330", muted: "#6b7385",
};
const SVG_NS = "http://www.w3.org/2000/svg";

// ---------------------------------------------------------------------------------- helpers
const mm = (m) => (m == null ? "–" : `${(1000 * m).toFixed(1)} mm`);
const fmt = (v, d = 3) => (v == null || !Number.isFinite(Number(v)) ? "–" : Number(v).toFixed(d));
const deg = (rad) => `${((Number(rad) * 180) / Math.PI).toFixed(1)}°`;

/** An SVG element with attributes. */
function svg(tag, attrs = {}, ...children) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) if (v != null) node.setAttribute(k, String(v));
  for (const c of children) if (c != null) node.append(c);
  return node;
}

/** Arc length of a polyline [[x, y], ...] (m). */
function arcLength(pts) {
  let s = 0;
  for (let i = 1; i < pts.length; i++) s += Math.hypot(pts[i][0] - pts[i - 1][0], pts[i][1] - pts[i - 1][1]);
  return s;
}

/** The polyline scaled about its centroid to arc length `length` (a drawn target is the rope's
 * length: the session checks it within 10 %). */
function scaledTo(pts, length) {
  const L = arcLength(pts);
  if (L <= 0) return pts;
  const cx = pts.reduce((a, p) => a + p[0], 0) / pts.length;
  const cy = pts.reduce((a, p) => a + p[1], 0) / pts.length;
  const k = length / L;
  return pts.map(([x, y]) => [+(cx + (x - cx) * k).toFixed(5), +(cy + (y - cy) * k).toFixed(5)]);
}

/** An API error as the banner's text, with what to fix: the field it names and a hint. */
function explain(err, what) {
  if (!(err instanceof ApiError)) return err;
  const first = Array.isArray(err.detail) ? err.detail[0] : null;
  const loc = first && Array.isArray(first.loc) ? first.loc.filter((p) => p !== "body").join(".") : "";
  const hints = {
    file: "send a mask or photo that shows one DLO of the session's length, the size the intrinsics say",
    "meta.colour_key": "set the DLO's and the table's colours",
    "meta.intrinsics": "fix the camera JSON's intrinsics (width, height, fx, fy, cx, cy)",
    "meta.T_robot_camera": "fix the camera JSON's T_robot_camera (a rigid 4x4)",
    meta: "fix the camera JSON",
    shape: "give [[x, y], ...] in metres with the session's length (within 10 %)",
    target: "draw the target again (at least 2 points)",
    length: "the rope length is 0.15 to 0.50 m",
    mass: "the mass is 0.01 to 0.10 kg",
  };
  const key = Object.keys(hints).find((k) => loc === k || loc.startsWith(`${k}.`));
  const hint = key ? ` — to fix: ${hints[key]}.` : "";
  const e = new ApiError(err.status, `${what}: ${err.message}${hint}`, err.detail);
  return e;
}

/** Open the 3D view on session `sid` with a single-use ticket (POST /viewer/tickets), never the
 * token; the tab opens inside the click and goes to the ticket's URL when it comes. */
async function openIn3D(sid) {
  const tab = window.open("about:blank", "_blank");
  if (tab) tab.opener = null;
  try {
    const { url } = await api("/viewer/tickets", { method: "POST", json: { session_id: sid } });
    if (tab) tab.location.href = url;
    else location.assign(url);
  } catch (err) {
    if (tab) tab.close();
    throw err;
  }
}

/** A canvas sized to its CSS box at the device's pixel ratio -> [ctx, width, height] in CSS px. */
function fitCanvas(canvas, cssHeight) {
  const w = Math.max(200, canvas.clientWidth || canvas.parentElement.clientWidth || 600);
  const dpr = window.devicePixelRatio || 1;
  canvas.width = Math.round(w * dpr);
  canvas.height = Math.round(cssHeight * dpr);
  canvas.style.height = `${cssHeight}px`;
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return [ctx, w, cssHeight];
}

/** A table-to-canvas mapping that fits box {x0, x1, y0, y1} (m) in w x h px, one scale. */
function tableView(box, w, h, pad = 28) {
  const k = Math.min((w - 2 * pad) / (box.x1 - box.x0), (h - 2 * pad) / (box.y1 - box.y0));
  const ox = (w - k * (box.x1 - box.x0)) / 2;
  const oy = (h - k * (box.y1 - box.y0)) / 2;
  return {
    k,
    toPx: ([x, y]) => [ox + (x - box.x0) * k, h - oy - (y - box.y0) * k],
    toM: (px, py) => [box.x0 + (px - ox) / k, box.y0 + (h - oy - py) / k],
  };
}

/** A 5 cm grid over the canvas and a 10 cm scale bar in its bottom-left corner. */
function drawGrid(ctx, v, w, h) {
  const [x0, y1] = v.toM(0, 0);
  const [x1, y0] = v.toM(w, h);
  ctx.strokeStyle = COLOURS.grid;
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (let x = Math.ceil(x0 / 0.05) * 0.05; x <= x1; x += 0.05) {
    const [px] = v.toPx([x, 0]);
    ctx.moveTo(px, 0); ctx.lineTo(px, h);
  }
  for (let y = Math.ceil(y0 / 0.05) * 0.05; y <= y1; y += 0.05) {
    const [, py] = v.toPx([0, y]);
    ctx.moveTo(0, py); ctx.lineTo(w, py);
  }
  ctx.stroke();
  // table coordinates every 10 cm along the bottom and the left edge
  ctx.fillStyle = COLOURS.muted;
  ctx.font = "10px system-ui, sans-serif";
  for (let x = Math.ceil(x0 / 0.1) * 0.1; x <= x1; x += 0.1) {
    const [px] = v.toPx([x, 0]);
    if (px > 110 && px < w - 40) ctx.fillText(`${x.toFixed(1)}`, px + 2, h - 4);
  }
  for (let y = Math.ceil(y0 / 0.1) * 0.1; y <= y1; y += 0.1) {
    const [, py] = v.toPx([0, y]);
    if (py > 24 && py < h - 34) ctx.fillText(`${Math.abs(y) < 1e-9 ? "0.0" : y.toFixed(1)}`, 3, py - 2);
  }
  const bar = 0.1 * v.k;
  ctx.strokeStyle = COLOURS.ink;
  ctx.fillStyle = COLOURS.ink;
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(12, h - 12); ctx.lineTo(12 + bar, h - 12);
  ctx.moveTo(12, h - 17); ctx.lineTo(12, h - 7);
  ctx.moveTo(12 + bar, h - 17); ctx.lineTo(12 + bar, h - 7);
  ctx.stroke();
  ctx.font = "12px system-ui, sans-serif";
  ctx.fillText("10 cm", 16, h - 20);
  ctx.fillStyle = COLOURS.muted;
  ctx.fillText("x →", w - 34, h - 8);
  ctx.fillText("y ↑", 6, 14);
}

function drawPolyline(ctx, v, pts, colour, { width = 3, dash = [], nodes = false } = {}) {
  if (!pts || pts.length < 2) return;
  ctx.strokeStyle = colour;
  ctx.lineWidth = width;
  ctx.setLineDash(dash);
  ctx.lineJoin = "round";
  ctx.lineCap = "round";
  ctx.beginPath();
  pts.forEach((p, i) => { const [x, y] = v.toPx(p); if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
  ctx.stroke();
  ctx.setLineDash([]);
  if (nodes) {
    ctx.fillStyle = colour;
    for (const p of pts) { const [x, y] = v.toPx(p); ctx.beginPath(); ctx.arc(x, y, 2.5, 0, 2 * Math.PI); ctx.fill(); }
    const [x, y] = v.toPx(pts[0]);
    ctx.beginPath(); ctx.arc(x, y, 5, 0, 2 * Math.PI); ctx.stroke(); // node 0
  }
}

function drawArrow(ctx, a, b, colour) {
  const ang = Math.atan2(b[1] - a[1], b[0] - a[0]);
  ctx.strokeStyle = colour;
  ctx.fillStyle = colour;
  ctx.lineWidth = 2.5;
  ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  ctx.beginPath();
  ctx.moveTo(b[0], b[1]);
  ctx.lineTo(b[0] - 12 * Math.cos(ang - 0.4), b[1] - 12 * Math.sin(ang - 0.4));
  ctx.lineTo(b[0] - 12 * Math.cos(ang + 0.4), b[1] - 12 * Math.sin(ang + 0.4));
  ctx.closePath(); ctx.fill();
}

/** The grasped edge (nodes edge, edge + 1) moved by an action: translated by (dx, dy) and turned
 * by dtheta about its midpoint -> [[x, y], [x, y]]. */
function movedEdge(shape, action) {
  const a = shape[action.edge];
  const b = shape[action.edge + 1];
  const mx = (a[0] + b[0]) / 2;
  const my = (a[1] + b[1]) / 2;
  const c = Math.cos(action.dtheta);
  const s = Math.sin(action.dtheta);
  return [a, b].map(([x, y]) => {
    const rx = x - mx;
    const ry = y - my;
    return [mx + action.dx + c * rx - s * ry, my + action.dy + s * rx + c * ry];
  });
}

/** Translation and yaw (about +z, of the gripper's x axis) of a 4x4 pose. */
function poseXyzYaw(T) {
  return { x: T[0][3], y: T[1][3], z: T[2][3], yaw: Math.atan2(T[1][0], T[0][0]) };
}

/** A line chart as inline SVG: `series` [{name, colour, pts: [[x, y]], dash, band: [[x, lo,
 * hi]]}], `hlines` [{y, label, colour}]; x are step indices. */
function lineChart({ title, yLabel, series, hlines = [], width = 460, height = 210, id }) {
  const pad = { l: 52, r: 12, t: 40, b: 30 }; // (the legend is the row between title and plot)
  const all = [];
  for (const s of series) {
    for (const p of s.pts) all.push(p);
    for (const b of s.band || []) all.push([b[0], b[1]], [b[0], b[2]]);
  }
  for (const h of hlines) all.push([null, h.y]);
  const xs = all.map((p) => p[0]).filter((x) => x != null);
  const ys = all.map((p) => p[1]).filter(Number.isFinite);
  let [x0, x1] = xs.length ? [Math.min(...xs), Math.max(...xs)] : [0, 1];
  if (x1 - x0 < 1) x1 = x0 + 1;
  let [y0, y1] = ys.length ? [Math.min(...ys), Math.max(...ys)] : [0, 1];
  if (y0 > 0 && y0 < 0.4 * y1) y0 = 0;
  if (y1 - y0 < 1e-9) { y0 -= Math.abs(y0) * 0.1 + 1e-3; y1 += Math.abs(y1) * 0.1 + 1e-3; }
  const span = y1 - y0;
  y1 += 0.06 * span;
  if (y0 !== 0) y0 -= 0.06 * span;
  const X = (x) => pad.l + ((x - x0) / (x1 - x0)) * (width - pad.l - pad.r);
  const Y = (y) => height - pad.b - ((y - y0) / (y1 - y0)) * (height - pad.t - pad.b);
  const root = svg("svg", {
    viewBox: `0 0 ${width} ${height}`, class: "pl-chart", id, role: "img", "aria-label": title,
    "data-points": series[0] ? series[0].pts.length : 0,
  });
  root.append(svg("text", { x: pad.l, y: 16, class: "pl-chart-title" }, title));
  // axes and ticks
  const g = svg("g", { class: "pl-axes" });
  g.append(svg("line", { x1: pad.l, y1: height - pad.b, x2: width - pad.r, y2: height - pad.b }));
  g.append(svg("line", { x1: pad.l, y1: pad.t, x2: pad.l, y2: height - pad.b }));
  for (let i = 0; i <= 4; i++) {
    const y = y0 + ((y1 - y0) * i) / 4;
    g.append(svg("line", { class: "pl-tick", x1: pad.l, x2: width - pad.r, y1: Y(y), y2: Y(y) }));
    g.append(svg("text", { x: pad.l - 6, y: Y(y) + 4, "text-anchor": "end" }, y.toPrecision(3)));
  }
  const stepEvery = Math.max(1, Math.ceil((x1 - x0) / 10));
  for (let x = Math.ceil(x0); x <= x1; x += stepEvery) {
    g.append(svg("text", { x: X(x), y: height - pad.b + 16, "text-anchor": "middle" }, String(x)));
  }
  g.append(svg("text", { x: width - pad.r, y: height - 4, "text-anchor": "end" }, "step"));
  g.append(svg("text", { x: 12, y: pad.t + (height - pad.t - pad.b) / 2, "text-anchor": "middle",
    transform: `rotate(-90 12 ${pad.t + (height - pad.t - pad.b) / 2})` }, yLabel));
  root.append(g);
  for (const h of hlines) {
    root.append(svg("line", { x1: pad.l, x2: width - pad.r, y1: Y(h.y), y2: Y(h.y), stroke: h.colour,
      "stroke-dasharray": "4 4", "stroke-width": 1.2 }));
    root.append(svg("text", { x: width - pad.r - 2, y: Y(h.y) - 4, "text-anchor": "end", fill: h.colour,
      class: "pl-chart-note" }, h.label));
  }
  for (const s of series) {
    const band = (s.band || []).filter((b) => Number.isFinite(b[1]) && Number.isFinite(b[2]));
    if (band.length) {
      const d = band.map((b, i) => `${i ? "L" : "M"}${X(b[0])},${Y(b[2])}`).join("")
        + [...band].reverse().map((b) => `L${X(b[0])},${Y(b[1])}`).join("") + "Z";
      root.append(svg("path", { d, fill: s.bandColour || COLOURS.band, stroke: "none", class: "pl-band" }));
    }
    const pts = s.pts.filter((p) => Number.isFinite(p[1]));
    if (pts.length) {
      root.append(svg("polyline", {
        points: pts.map((p) => `${X(p[0])},${Y(p[1])}`).join(" "), fill: "none", stroke: s.colour,
        "stroke-width": 2, "stroke-dasharray": s.dash || null,
      }));
      for (const p of pts) root.append(svg("circle", { cx: X(p[0]), cy: Y(p[1]), r: 3, fill: s.colour }));
    }
  }
  // legend
  let lx = pad.l + 4;
  for (const s of series) {
    const label = svg("text", { x: lx + 16, y: pad.t - 10, class: "pl-chart-note" }, s.name);
    root.append(svg("line", { x1: lx, x2: lx + 12, y1: pad.t - 14, y2: pad.t - 14, stroke: s.colour,
      "stroke-width": 2, "stroke-dasharray": s.dash || null }));
    root.append(label);
    lx += 26 + 6.5 * s.name.length;
  }
  return root;
}

// ---------------------------------------------------------------------------------- list
/** The planning sessions the user may see, and the form that creates one. `isCurrent()` says
 * whether this view is still the routed one. */
export async function renderPlanningList(ui, isCurrent) {
  const { el, crumbs, guarded, toast } = ui;
  crumbs([["Planning"]]);
  const view = document.querySelector("#view");
  const drawn = [];
  const num = (name, value, attrs = {}) => el("input", { id: `pl-${name}`, type: "number", value, step: "any", ...attrs });
  const targetSel = el("select", { id: "pl-target" },
    ...TARGETS.map((t) => el("option", { value: t, selected: t === "U" }, t)),
    el("option", { value: "draw" }, "drawn on the table"));
  const projectSel = el("select", { id: "pl-project" }, el("option", { value: "" }, "none (only me)"));
  const drawCanvas = el("canvas", { id: "pl-draw", class: "pl-draw", tabindex: "0",
    title: "Click to add the target's points in order, from one end to the other" });
  const drawInfo = el("span", { id: "pl-draw-info", class: "muted small" });
  const drawBox = el("div", { id: "pl-draw-box", hidden: true },
    el("p", { class: "muted small" }, "Click on the table to place the target's points from one end to the other (5 cm grid). It is scaled to the rope's length about its middle."),
    drawCanvas,
    el("div", { class: "row" }, drawInfo, el("span", { class: "spacer" }),
      el("button", { class: "btn small", type: "button", id: "pl-draw-undo", onclick: () => { drawn.pop(); paintDraw(); } }, "Undo point"),
      el("button", { class: "btn small", type: "button", id: "pl-draw-clear", onclick: () => { drawn.length = 0; paintDraw(); } }, "Clear")));
  const centreBox = el("div", { class: "row", id: "pl-centre-box" },
    el("label", {}, "Target centre x (m)", num("centre-x", "0.45", { min: -10, max: 10 })),
    el("label", {}, "y (m)", num("centre-y", "0", { min: -10, max: 10 })),
    el("label", {}, "angle (°)", num("angle", "0", { min: -360, max: 360 })));
  const list = el("tbody", { id: "pl-rows" });
  const form = el("form", { class: "card", id: "pl-create-form" },
    el("h2", {}, "New planning session"),
    el("div", { class: "row" },
      el("label", {}, "Name", el("input", { id: "pl-name", maxlength: 200, placeholder: "(optional)" })),
      el("label", {}, "Project", projectSel)),
    el("div", { class: "row" },
      el("label", {}, "Rope length (m)", num("length", "0.3", { min: 0.15, max: 0.5, required: true })),
      el("label", {}, "Mass (kg)", num("mass", "0.05", { min: 0.01, max: 0.1, required: true }))),
    el("label", {}, "Target shape", targetSel),
    centreBox,
    drawBox,
    el("div", { class: "row" },
      el("label", {}, "Tolerance (mm)", num("tolerance", "5", { min: 0, max: 100 })),
      el("label", {}, "Horizon (actions)", num("horizon", "1", { min: 1, max: 3, step: 1 })),
      el("label", {}, "Explore first", num("explore", "0", { min: 0, max: 10, step: 1 }))),
    el("button", { class: "btn primary", type: "submit", id: "pl-create" }, "Create session"));
  view.replaceChildren(el("section", { class: "page", dataset: { page: "planning" } },
    el("div", { class: "page-head" }, el("h1", {}, "Planning sessions"),
      el("span", { class: "muted small" }, "A robot cell's loop: observe the rope, learn kd and kb from its response, plan the next action toward a target.")),
    el("div", { class: "grid-2" },
      el("div", { class: "card" }, el("h2", {}, "Sessions"),
        el("table", { class: "table", id: "pl-sessions" },
          el("thead", {}, el("tr", {}, ...["#", "Name", "Target", "Rope", "kd / kb", "Project", "Status"].map((h) => el("th", {}, h)))),
          list),
        el("p", { id: "pl-empty", class: "muted small", hidden: true }, "No planning sessions yet: create one.")),
      form)));

  // the drawing canvas
  let dv = null;
  function paintDraw() {
    if (drawBox.hidden) return;
    const [ctx, w, h] = fitCanvas(drawCanvas, 300);
    dv = tableView(DRAW_BOX, w, h, 16);
    ctx.clearRect(0, 0, w, h);
    drawGrid(ctx, dv, w, h);
    drawPolyline(ctx, dv, drawn, COLOURS.target, { nodes: true });
    if (drawn.length === 1) drawPolyline(ctx, dv, [drawn[0], drawn[0]], COLOURS.target, { nodes: true });
    const L = arcLength(drawn);
    drawCanvas.dataset.points = String(drawn.length);
    drawInfo.textContent = `${drawn.length} point${drawn.length === 1 ? "" : "s"}, ${(100 * L).toFixed(1)} cm drawn`;
  }
  drawCanvas.addEventListener("click", (ev) => {
    const r = drawCanvas.getBoundingClientRect();
    const [x, y] = dv.toM(ev.clientX - r.left, ev.clientY - r.top);
    drawn.push([+x.toFixed(4), +y.toFixed(4)]);
    paintDraw();
  });
  targetSel.addEventListener("change", () => {
    drawBox.hidden = targetSel.value !== "draw";
    centreBox.hidden = targetSel.value === "draw";
    paintDraw();
  });
  const onResize = () => paintDraw();
  window.addEventListener("resize", onResize);
  ui.addCleanup(() => window.removeEventListener("resize", onResize));

  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    guarded(async () => {
      const v = (id) => document.getElementById(`pl-${id}`).value.trim();
      const body = {
        name: v("name"),
        length: Number(v("length")),
        mass: Number(v("mass")),
        tolerance: Number(v("tolerance") || 5) / 1000,
        horizon: Math.round(Number(v("horizon") || 1)),
        explore: Math.round(Number(v("explore") || 0)),
      };
      if (v("project")) body.project_id = Number(v("project"));
      if (targetSel.value === "draw") {
        if (drawn.length < 2) throw new Error("Target: click at least 2 points on the table (or pick I, L, S or U).");
        body.target = scaledTo(drawn, body.length);
      } else {
        body.target = targetSel.value;
        body.target_centre = [Number(v("centre-x")), Number(v("centre-y"))];
        body.target_angle = (Number(v("angle")) * Math.PI) / 180;
      }
      let made;
      try {
        made = await api("/planning/sessions", { method: "POST", json: body });
      } catch (err) {
        throw explain(err, "Session not created");
      }
      toast(`Planning session ${made.id} created`);
      location.hash = `#/planning/${made.id}`;
    }, document.getElementById("pl-create"));
  });

  await guarded(async () => {
    const [sessions, projects] = await Promise.all([listAll("/planning/sessions"), listAll("/projects")]);
    if (!isCurrent()) return;
    const names = new Map(projects.map((p) => [p.id, p.name]));
    for (const p of projects) projectSel.append(el("option", { value: p.id }, p.name));
    list.replaceChildren(...sessions.map((s) => el("tr", { dataset: { id: s.id } },
      el("td", {}, String(s.id)),
      el("td", {}, el("a", { href: `#/planning/${s.id}`, class: "project-link" }, s.name || `session ${s.id}`)),
      el("td", {}, s.target_kind),
      el("td", {}, `${(100 * s.length).toFixed(0)} cm · ${(1000 * s.mass).toFixed(0)} g`),
      el("td", {}, `${fmt(s.kd, 2)} / ${fmt(s.kb, 3)} `, el("span", { class: "muted small" }, s.params_source)),
      el("td", {}, s.project_id ? names.get(s.project_id) || `project ${s.project_id}` : el("span", { class: "muted" }, "–")),
      el("td", {}, el("span", { class: `pill ${s.status}` }, s.status)))));
    document.getElementById("pl-sessions").dataset.count = String(sessions.length);
    document.getElementById("pl-empty").hidden = sessions.length > 0;
  });
}

// ---------------------------------------------------------------------------------- session
/** One planning session `sid`: its table, next action, plots, steps, observation upload and
 * the experiment job. */
export async function renderPlanningSession(ui, sid, isCurrent) {
  const { el, crumbs, guarded, toast, state, followJob } = ui;
  crumbs([["Planning", "#/planning"], [`session ${sid}`]]);
  const view = document.querySelector("#view");
  let alive = true;
  let following = null; // the experiment job the page shows
  const blobUrls = [];
  const s = { session: null, steps: [], job: null };
  state.planning = s;
  ui.addCleanup(() => {
    alive = false;
    blobUrls.forEach((u) => URL.revokeObjectURL(u));
  });
  const live = () => alive && isCurrent();
  const byId = (id) => document.getElementById(id);

  // layout
  const table = el("canvas", { id: "pl-table", class: "pl-table" });
  const legend = el("div", { class: "pl-legend small" },
    ...[["current (observed)", COLOURS.current, ""], ["target", COLOURS.target, "dash"],
      ["predicted", COLOURS.predicted, "dash"], ["grasped edge, action", COLOURS.edge, ""]]
      .map(([name, c, cls]) => el("span", {}, el("i", { class: `pl-key ${cls}`, style: `border-color:${c}` }), name)));
  const kindSel = el("select", { id: "pl-obs-kind" },
    el("option", { value: "image" }, "photo (RGB, with the colour key)"),
    el("option", { value: "mask" }, "mask (binary PNG)"),
    el("option", { value: "cloud" }, "point cloud (PLY / JSON / XYZ)"),
    el("option", { value: "shape" }, "shape (JSON [[x, y], ...] m)"));
  const uploadForm = el("form", { class: "card", id: "pl-obs-form" },
    el("h2", {}, "New observation"),
    el("label", {}, "What it is", kindSel),
    el("label", { id: "pl-obs-file-label" }, "File", el("input", { id: "pl-obs-file", type: "file" })),
    el("div", { id: "pl-obs-camera-box" },
      el("label", {}, "Camera (JSON: intrinsics, T_robot_camera, table_z)",
        el("textarea", { id: "pl-obs-camera", rows: 4, spellcheck: "false",
          placeholder: '{"intrinsics": {"width": 640, "height": 480, "fx": 600, "fy": 600, "cx": 319.5, "cy": 239.5}, "T_robot_camera": [[1,0,0,0.45],[0,-1,0,0],[0,0,-1,0.8],[0,0,0,1]], "table_z": 0}' }))),
    el("div", { id: "pl-obs-key-box", class: "row" },
      el("label", {}, "DLO colour", el("input", { id: "pl-obs-dlo", type: "color", value: "#c8281e" })),
      el("label", {}, "Table colour", el("input", { id: "pl-obs-table", type: "color", value: "#aa8c64" }))),
    el("div", { id: "pl-obs-shape-box", hidden: true },
      el("label", {}, "Shape JSON (or a .json file above)", el("textarea", { id: "pl-obs-shape", rows: 3, spellcheck: "false", placeholder: "[[0.30, 0.0], [0.32, 0.0], ...]" }))),
    el("details", {}, el("summary", {}, "The action the robot actually ran (optional)"),
      el("textarea", { id: "pl-obs-executed", rows: 2, spellcheck: "false", placeholder: 'empty: the planned one; null: none ran; {"edge": 7, "dx": 0.02, "dy": 0.0, "dtheta": 0.1}' })),
    el("button", { class: "btn primary", type: "submit", id: "pl-obs-send" }, "Send observation"),
    el("div", { id: "pl-obs-result", class: "small pl-result", hidden: true }));
  const expForm = el("form", { class: "card", id: "pl-exp-form" },
    el("h2", {}, "Simulated closed loop"),
    el("p", { class: "muted small" }, "The experiment job: hidden ropes in the simulator, observed through rendered masks, each planned from estimated and from mid-range parameters."),
    el("div", { class: "row" },
      el("label", {}, "Targets", el("input", { id: "pl-exp-shapes", value: "ILSU", pattern: "[ILSU]{1,4}", maxlength: 4 })),
      el("label", {}, "Steps", el("input", { id: "pl-exp-steps", type: "number", value: "10", min: 1, max: 50, step: 1 }))),
    el("div", { class: "row" },
      el("label", {}, "Rope lengths (m, comma separated)", el("input", { id: "pl-exp-lengths", value: "0.30" })),
      el("label", {}, "Seed", el("input", { id: "pl-exp-seed", type: "number", value: "0", min: 0, step: 1 }))),
    el("button", { class: "btn primary", type: "submit", id: "pl-exp-run" }, "Run experiment"),
    el("div", { class: "job", id: "pl-exp-box", hidden: true },
      el("div", { class: "progress" }, el("div", { class: "progress-bar", id: "pl-exp-bar", role: "progressbar", "aria-valuemin": 0, "aria-valuemax": 100 })),
      el("div", { class: "job-line" }, el("span", { id: "pl-exp-status", class: "pill" }),
        el("span", { id: "pl-exp-progress" }), el("span", { id: "pl-exp-message", class: "muted small" })),
      el("div", { id: "pl-exp-summary", class: "small" }),
      el("img", { id: "pl-exp-plot", class: "pl-exp-plot", alt: "experiment: error per step", hidden: true })));
  view.replaceChildren(el("section", { class: "page", dataset: { page: "planning", sid } },
    el("div", { class: "page-head" },
      el("div", { class: "row" }, el("h1", { id: "pl-title" }, `Planning session ${sid}`),
        el("span", { id: "pl-status", class: "pill" }),
        el("button", { class: "btn", type: "button", id: "pl-3d",
          title: "Open this session in the 3D view, signed in (a one-minute, single-use link)",
          onclick: (ev) => guarded(() => (ui.openIn3D ? ui.openIn3D({ session_id: sid }) : openIn3D(sid)), ev.currentTarget) }, "Open in 3D ↗")),
      el("div", { id: "pl-facts", class: "stats" })),
    el("div", { class: "pl-main" },
      el("div", { class: "card" }, el("h2", {}, "On the table"), table, legend),
      el("div", { class: "card", id: "pl-next" }, el("h2", {}, "Next action"), el("div", { id: "pl-action" }))),
    el("div", { class: "card" }, el("h2", {}, "Per step"), el("div", { class: "pl-charts", id: "pl-charts" })),
    el("div", { class: "grid-2" },
      el("div", { class: "card" }, el("h2", {}, "Observations"),
        el("div", { id: "pl-steps", class: "pl-steps" }),
        el("p", { id: "pl-steps-empty", class: "muted small" }, "No observations yet: send the first one.")),
      el("div", {}, uploadForm, expForm))));

  // ---------------------------------------------------------------- drawing
  function paintTable() {
    const sess = s.session;
    if (!sess) return;
    const [ctx, w, h] = fitCanvas(table, 420);
    const last = s.steps[s.steps.length - 1];
    const shapes = [sess.target, last?.observed, last?.predicted].filter(Boolean);
    const xs = shapes.flat().map((p) => p[0]);
    const ys = shapes.flat().map((p) => p[1]);
    const m = 0.04;
    const box = { x0: Math.min(...xs) - m, x1: Math.max(...xs) + m, y0: Math.min(...ys) - m, y1: Math.max(...ys) + m };
    const v = tableView(box, w, h);
    ctx.clearRect(0, 0, w, h);
    drawGrid(ctx, v, w, h);
    drawPolyline(ctx, v, sess.target, COLOURS.target, { width: 3, dash: [8, 6], nodes: true });
    if (last?.predicted) drawPolyline(ctx, v, last.predicted, COLOURS.predicted, { width: 2.5, dash: [4, 5] });
    if (last) drawPolyline(ctx, v, last.observed, COLOURS.current, { width: 4, nodes: true });
    table.dataset.steps = String(s.steps.length);
    table.dataset.scale = String(v.k); // px a metre
    table.dataset.actionEdge = last?.action ? String(last.action.edge) : "";
    if (last?.action) {
      const a = last.action;
      const edge = [last.observed[a.edge], last.observed[a.edge + 1]];
      drawPolyline(ctx, v, edge, COLOURS.edge, { width: 8 });
      const moved = movedEdge(last.observed, a);
      drawPolyline(ctx, v, moved, COLOURS.edge, { width: 4, dash: [3, 3] });
      const mid = (e) => [(e[0][0] + e[1][0]) / 2, (e[0][1] + e[1][1]) / 2];
      const from = v.toPx(mid(edge));
      const to = v.toPx(mid(moved));
      table.dataset.arrow = JSON.stringify([from, to].map((p) => p.map((c) => +c.toFixed(1))));
      if (Math.hypot(to[0] - from[0], to[1] - from[1]) > 3) drawArrow(ctx, from, to, COLOURS.edge);
    } else {
      table.dataset.arrow = "";
    }
    if (!last) {
      ctx.fillStyle = COLOURS.muted;
      ctx.font = "14px system-ui, sans-serif";
      ctx.fillText("Only the target so far: send an observation of the rope.", 70, 24);
    }
  }

  function renderAction() {
    const box = byId("pl-action");
    const last = s.steps[s.steps.length - 1];
    box.dataset.steps = String(s.steps.length);
    if (!last) {
      box.replaceChildren(el("p", { class: "muted" }, "The first observation gives the first action."));
      return;
    }
    const head = el("p", {}, `After step ${last.index}: error `, el("b", { id: "pl-error" }, mm(last.error)),
      last.predicted_error != null ? ` → predicted ${mm(last.predicted_error)}` : "");
    if (!last.action) {
      box.dataset.edge = "";
      box.replaceChildren(head, el("p", { class: "pl-hold", id: "pl-hold" },
        s.session.status === "reached" ? "Reached: the error is under the tolerance. " : "Hold: no action is sent. ",
        el("span", { class: "muted" }, last.hold_reason || "")));
      return;
    }
    const a = last.action;
    box.dataset.edge = String(a.edge);
    const mode = last.info?.mode
      ? el("span", { class: "pill", title: "how the action was chosen" }, `mode: ${last.info.mode}`) : null;
    const rows = [];
    const plan = last.plan;
    if (plan) {
      for (const k of ["pre_grasp", "grasp", "place", "retreat"]) {
        if (!plan[k]) continue;
        const p = poseXyzYaw(plan[k]);
        rows.push(el("tr", { dataset: { pose: k } }, el("td", {}, k.replace("_", "-")),
          el("td", {}, fmt(p.x)), el("td", {}, fmt(p.y)), el("td", {}, fmt(p.z)), el("td", {}, deg(p.yaw))));
      }
    }
    box.replaceChildren(head,
      el("p", { id: "pl-action-text" }, mode, ` edge ${a.edge} (nodes ${a.edge}–${a.edge + 1}) moved by `,
        el("b", {}, `dx ${mm(a.dx)}, dy ${mm(a.dy)}`), `, turned ${deg(a.dtheta)}`),
      plan ? el("table", { class: "table pl-poses", id: "pl-poses" },
        el("thead", {}, el("tr", {}, ...["gripper", "x (m)", "y (m)", "z (m)", "yaw"].map((t) => el("th", {}, t)))),
        el("tbody", {}, ...rows)) : null,
      plan ? el("p", { class: "muted small" }, `frame ${plan.frame}; opening ${mm(plan.gripper_width)}; `
        + `motion ${fmt(plan.duration_s, 1)} s${plan.model?.name ? `; model ${plan.model.name}` : ""}`) : null);
  }

  function renderCharts() {
    const box = byId("pl-charts");
    const st = s.steps;
    const tol = s.session.options?.tolerance;
    const err = lineChart({
      title: "Error to the target", yLabel: "mm", id: "pl-chart-error",
      series: [
        { name: "observed", colour: COLOURS.current, pts: st.map((x) => [x.index, 1000 * x.error]) },
        { name: "predicted (for the next step)", colour: COLOURS.predicted, dash: "5 4",
          pts: st.filter((x) => x.predicted_error != null).map((x) => [x.index + 1, 1000 * x.predicted_error]) },
      ],
      hlines: tol != null ? [{ y: 1000 * tol, label: "tolerance", colour: COLOURS.target }] : [],
    });
    const est = st.filter((x) => x.estimate);
    const ratio = lineChart({
      title: "kb / kd estimate (±1σ)", yLabel: "m²/s", id: "pl-chart-ratio",
      series: [{
        name: "kb/kd", colour: COLOURS.current, pts: est.map((x) => [x.index, x.estimate.ratio]),
        band: est.filter((x) => x.estimate.ratio_uncertainty != null).map((x) => {
          const sg = x.estimate.ratio_uncertainty;
          return [x.index, x.estimate.ratio * Math.exp(-sg), x.estimate.ratio * Math.exp(sg)];
        }),
      }],
    });
    const kd = lineChart({
      title: "kd estimate", yLabel: "N·s/m", id: "pl-chart-kd",
      series: [{ name: "kd", colour: "#7a4fd6", pts: est.map((x) => [x.index, x.estimate.kd]) }],
    });
    const kb = lineChart({
      title: "kb estimate", yLabel: "N·m/rad", id: "pl-chart-kb",
      series: [{ name: "kb", colour: "#0e9f8e", pts: est.map((x) => [x.index, x.estimate.kb]) }],
    });
    box.replaceChildren(err, ratio, kd, kb);
    box.dataset.steps = String(st.length);
  }

  /** One step's card: its mask (GET .../mask.png) with the line graph on it, or the shape. */
  function stepCard(step) {
    const obs = step.observation;
    const canvas = el("canvas", { class: "pl-mask", dataset: { index: step.index } });
    const facts = el("div", { class: "small" },
      el("b", {}, `Step ${step.index}`), ` · error ${mm(step.error)}`,
      step.action ? ` · next: edge ${step.action.edge}` : ` · ${step.hold_reason ? "hold" : "no action"}`,
      step.estimate ? el("div", { class: "muted" }, `kd ${fmt(step.estimate.kd, 2)}, kb ${fmt(step.estimate.kb, 3)} (${step.estimate.source}, ${step.estimate.n_observations} obs.)`) : null,
      obs ? el("div", { class: "muted" }, `${obs.kind}, ${obs.size[0]}×${obs.size[1]} px, seen ${(100 * obs.length).toFixed(1)} cm`) : el("div", { class: "muted" }, "observed as a shape"));
    const card = el("div", { class: "pl-step", dataset: { index: step.index, kind: obs ? obs.kind : "shape" } }, obs ? canvas : null, facts);
    if (obs) {
      guarded(async () => {
        const { blob } = await fetchBlob(`/planning/sessions/${sid}/steps/${step.index}/mask.png`);
        if (!live()) return;
        const bmp = await createImageBitmap(blob);
        const [w, h] = obs.size;
        canvas.width = w;
        canvas.height = h;
        const ctx = canvas.getContext("2d");
        ctx.drawImage(bmp, 0, 0); // the mask: white DLO pixels on black
        ctx.globalCompositeOperation = "multiply"; // white -> a light blue, black stays
        ctx.fillStyle = "#9fc2ff";
        ctx.fillRect(0, 0, w, h);
        ctx.globalCompositeOperation = "source-over";
        const d = obs.dense_px || [];
        ctx.strokeStyle = "#ff5a1a";
        ctx.lineWidth = Math.max(2, w / 160);
        ctx.beginPath();
        d.forEach(([u, vv], i) => (i ? ctx.lineTo(u + 0.5, vv + 0.5) : ctx.moveTo(u + 0.5, vv + 0.5)));
        ctx.stroke();
        if (d.length) {
          ctx.fillStyle = "#ffd21a";
          ctx.beginPath();
          ctx.arc(d[0][0] + 0.5, d[0][1] + 0.5, Math.max(4, w / 120), 0, 2 * Math.PI);
          ctx.fill();
        }
        canvas.dataset.ready = "1";
        canvas.dataset.graphPoints = String(d.length);
      });
    }
    return card;
  }

  function renderSteps() {
    const box = byId("pl-steps");
    box.replaceChildren(...[...s.steps].reverse().map(stepCard));
    box.dataset.count = String(s.steps.length);
    byId("pl-steps-empty").hidden = s.steps.length > 0;
  }

  function renderHead() {
    const sess = s.session;
    byId("pl-title").textContent = sess.name || `Planning session ${sid}`;
    crumbs([["Planning", "#/planning"], [sess.name || `session ${sid}`]]);
    const pill = byId("pl-status");
    pill.textContent = sess.status;
    pill.className = `pill ${sess.status}`;
    const fact = (label, value) => el("span", { class: "stat" }, `${label} `, el("b", {}, value));
    byId("pl-facts").replaceChildren(
      fact("rope", `${(100 * sess.length).toFixed(0)} cm, ${(1000 * sess.mass).toFixed(0)} g`),
      fact("target", sess.target_kind),
      fact("kd", fmt(sess.kd, 2)), fact("kb", fmt(sess.kb, 3)),
      el("span", { class: "muted small" }, `(${sess.params_source})`),
      fact("tolerance", mm(sess.options?.tolerance)),
      fact("steps", String(s.steps.length)));
  }

  function renderAll() {
    renderHead();
    paintTable();
    renderAction();
    renderCharts();
    renderSteps();
    view.querySelector("[data-page='planning']").dataset.steps = String(s.steps.length);
  }

  async function load() {
    const [sess, steps] = await Promise.all([
      api(`/planning/sessions/${sid}`), api(`/planning/sessions/${sid}/steps`)]);
    if (!live()) return;
    s.session = sess;
    s.steps = steps;
    renderAll();
    prefillUpload();
    if (TARGETS.includes(sess.target_kind)) byId("pl-exp-shapes").value = sess.target_kind;
    byId("pl-exp-lengths").value = String(sess.length);
  }

  // ---------------------------------------------------------------- observation upload
  const hex = (rgb) => `#${rgb.map((c) => Number(c).toString(16).padStart(2, "0")).join("")}`;
  const rgb = (h) => [1, 3, 5].map((i) => parseInt(h.slice(i, i + 2), 16));
  /** The camera and colour key of the last observation (or the session's key), so the next
   * photo from the same cell needs only its file. */
  function prefillUpload() {
    const last = [...s.steps].reverse().find((x) => x.observation);
    const cam = byId("pl-obs-camera");
    if (last && !cam.value.trim()) {
      const o = last.observation;
      cam.value = JSON.stringify({ intrinsics: o.intrinsics, T_robot_camera: o.T_robot_camera, table_z: o.table_z });
    }
    const key = last?.observation?.colour_key || s.session.options?.colour_key;
    if (key) {
      byId("pl-obs-dlo").value = hex(key.dlo);
      byId("pl-obs-table").value = hex(key.table);
    }
    if (last) kindSel.value = last.observation.kind;
    syncKind();
  }
  function syncKind() {
    const k = kindSel.value;
    byId("pl-obs-key-box").hidden = k !== "image";
    byId("pl-obs-camera-box").hidden = k === "shape";
    byId("pl-obs-shape-box").hidden = k !== "shape";
    byId("pl-obs-file").accept = { image: "image/png,image/jpeg", mask: "image/png", cloud: ".ply,.json,.xyz,.txt", shape: ".json,application/json" }[k];
  }
  kindSel.addEventListener("change", syncKind);

  function parseJson(text, field, what) {
    try {
      return JSON.parse(text);
    } catch (err) {
      throw new Error(`${field}: not valid JSON (${err.message}) — to fix: ${what}.`);
    }
  }

  async function sendObservation() {
    const k = kindSel.value;
    const file = byId("pl-obs-file").files[0];
    const executedText = byId("pl-obs-executed").value.trim();
    const extra = {};
    if (executedText) extra.executed_action = parseJson(executedText, "executed action", 'give {"edge", "dx", "dy", "dtheta"} or null');
    let step;
    try {
      if (k === "shape") {
        let text = byId("pl-obs-shape").value.trim();
        if (!text && file) text = await file.text();
        if (!text) throw new Error("Shape: paste [[x, y], ...] in metres or choose a .json file.");
        let shape = parseJson(text, "shape", "paste [[x, y], ...] in metres");
        if (shape && !Array.isArray(shape) && shape.shape) shape = shape.shape;
        step = await api(`/planning/sessions/${sid}/observations`, { method: "POST", json: { shape, ...extra } });
      } else {
        if (!file) throw new Error("File: choose the observed photo, mask or cloud.");
        const camText = byId("pl-obs-camera").value.trim();
        if (!camText) throw new Error("Camera: paste the camera JSON (intrinsics, T_robot_camera, table_z) — the page keeps the last one.");
        const meta = { ...parseJson(camText, "camera", "paste {\"intrinsics\": {...}, \"T_robot_camera\": 4x4, \"table_z\": m}"), kind: k, ...extra };
        if (k === "image") meta.colour_key = { dlo: rgb(byId("pl-obs-dlo").value), table: rgb(byId("pl-obs-table").value) };
        const form = new FormData();
        form.append("file", file, file.name);
        form.append("meta", JSON.stringify(meta));
        step = await api(`/planning/sessions/${sid}/observations`, { method: "POST", form });
      }
    } catch (err) {
      throw explain(err, "Observation not recorded");
    }
    const res = byId("pl-obs-result");
    res.hidden = false;
    res.dataset.index = String(step.index);
    res.textContent = `Step ${step.index} recorded: error ${mm(step.error)}; `
      + (step.action ? `next: edge ${step.action.edge}, dx ${mm(step.action.dx)}, dy ${mm(step.action.dy)}, turn ${deg(step.action.dtheta)}`
        : `no action (${step.hold_reason || "none"})`)
      + (step.estimate ? `; kb/kd ${fmt(step.estimate.ratio, 4)}` : "") + ".";
    byId("pl-obs-file").value = "";
    toast(`Step ${step.index} recorded`);
    await load();
  }
  uploadForm.addEventListener("submit", (ev) => {
    ev.preventDefault();
    guarded(sendObservation, byId("pl-obs-send"));
  });

  // ---------------------------------------------------------------- experiment job
  function showJob(job) {
    s.job = job;
    const box = byId("pl-exp-box");
    box.hidden = false;
    box.dataset.status = job.status;
    box.dataset.jobId = String(job.id);
    const pct = Math.round((job.status === "succeeded" ? 1 : job.progress || 0) * 100);
    const bar = byId("pl-exp-bar");
    bar.style.width = `${pct}%`;
    bar.className = `progress-bar ${job.status}`;
    bar.setAttribute("aria-valuenow", String(pct));
    const pill = byId("pl-exp-status");
    pill.textContent = job.status;
    pill.className = `pill ${job.status}`;
    byId("pl-exp-progress").textContent = `${pct}%`;
    byId("pl-exp-message").textContent = `job ${job.id}${job.message ? ` · ${job.message}` : ""}`;
    const sum = job.result?.summary;
    const rope = job.result?.rope;
    const ropeLine = rope ? el("div", { class: "muted", id: "pl-exp-rope" },
      `rope simulated apart from the model: ${1000 * rope.dt} ms steps, ${15 * rope.nodes_per_link + 1} nodes`
      + `${rope.friction ? `, table friction ${rope.friction}` : ""}; seen ${rope.perception === "mask"
        ? "through rendered masks" : "with node noise"}`
      + (job.result.perception_error_mm != null ? ` (perception error ${fmt(job.result.perception_error_mm, 1)} mm)` : "")) : null;
    byId("pl-exp-summary").replaceChildren(...(sum ? Object.entries(sum).map(([k, v]) =>
      el("div", {}, `${k} parameters: mean final error ${mm(v.mean_final_error)}, worst ${mm(v.max_final_error)}`)) : []),
    ...(ropeLine ? [ropeLine] : []));
  }

  async function showPlot(jobId) {
    const { blob } = await fetchBlob(`/planning/experiments/${jobId}/plot.png`);
    if (!live()) return;
    const url = URL.createObjectURL(blob);
    blobUrls.push(url);
    const img = byId("pl-exp-plot");
    img.onload = () => { img.dataset.ready = "1"; };
    img.src = url;
    img.hidden = false;
  }

  /** Follow the experiment job into its bar; its plot when it succeeds, the reason otherwise. */
  function poll(jobId) {
    following = jobId;
    return guarded(async () => {
      const job = await followJob(jobId, { onUpdate: showJob, isLive: () => live() && following === jobId });
      if (!job) return;
      if (job.status === "succeeded") {
        toast(`Experiment ${job.id} done`);
        await showPlot(job.id);
      } else {
        throw new Error(`Experiment job ${job.id} ${job.status}: ${job.error || "no reason given"} — to fix: run it again (fewer steps or targets take less time).`);
      }
    });
  }

  expForm.addEventListener("submit", (ev) => {
    ev.preventDefault();
    guarded(async () => {
      const lengths = byId("pl-exp-lengths").value.split(",").map((x) => x.trim()).filter(Boolean).map(Number);
      const body = {
        lengths,
        shapes: byId("pl-exp-shapes").value.trim().toUpperCase(),
        steps: Math.round(Number(byId("pl-exp-steps").value)),
        seed: Math.round(Number(byId("pl-exp-seed").value || 0)),
        horizon: s.session?.options?.horizon || 1,
      };
      byId("pl-exp-plot").hidden = true;
      let job;
      try {
        job = await api("/planning/experiments", { method: "POST", json: body });
      } catch (err) {
        const e = explain(err, "Experiment not started");
        if (err instanceof ApiError && err.status === 422) {
          e.message += " (targets: 1-4 of I, L, S, U; steps 1-50; 1-4 lengths of 0.15-0.50 m)";
        }
        throw e;
      }
      showJob({ progress: 0, ...job });
      poll(job.id); // (followed apart: the button is free again at once, as before)
    }, byId("pl-exp-run"));
  });

  const onResize = () => paintTable();
  window.addEventListener("resize", onResize);
  ui.addCleanup(() => window.removeEventListener("resize", onResize));

  await guarded(load);
  if (s.session == null && live()) {
    byId("pl-action").replaceChildren(el("p", { class: "muted" }, "This session could not be loaded (see the message above)."));
  }
}
