// Pure zoom/pan math of the image view. A view is {k, tx, ty}: k CSS px per image pixel, and
// (tx, ty) the CSS position, in the viewport element, of the image's top-left corner. Image
// pixel coordinates follow the contract: u right, v down, the centre of the top-left pixel is
// (0, 0), so pixel (i, j) covers [i - 0.5, i + 0.5] x [j - 0.5, j + 0.5] and its top-left
// corner is at (-0.5, -0.5). Hence screen x = tx + k * (u + 0.5), at every zoom.

export const MIN_ZOOM = 1 / 64;
export const MAX_ZOOM = 64;

/** Image pixel coordinates [u, v] of the viewport position (x, y) CSS px. */
export function screenToImage(view, x, y) {
  return [(x - view.tx) / view.k - 0.5, (y - view.ty) / view.k - 0.5];
}

/** Viewport position [x, y] CSS px of the image pixel coordinates (u, v). */
export function imageToScreen(view, u, v) {
  return [view.tx + view.k * (u + 0.5), view.ty + view.k * (v + 0.5)];
}

/** Clamp a zoom factor to [MIN_ZOOM, MAX_ZOOM]. */
export function clampZoom(k) {
  return Math.min(MAX_ZOOM, Math.max(MIN_ZOOM, k));
}

/** The view of a w x h image fitted (whole, centred) into a cw x ch CSS px viewport. */
export function fitView(w, h, cw, ch) {
  const k = clampZoom(Math.min(cw / w, ch / h));
  return { k, tx: (cw - w * k) / 2, ty: (ch - h * k) / 2 };
}

/** The view zoomed to k, keeping the image point under viewport position (x, y) in place. */
export function zoomTo(view, k, x, y) {
  const k2 = clampZoom(k);
  const r = k2 / view.k;
  return { k: k2, tx: x - (x - view.tx) * r, ty: y - (y - view.ty) * r };
}

/** The view zoomed by `factor` about viewport position (x, y). */
export function zoomBy(view, factor, x, y) {
  return zoomTo(view, view.k * factor, x, y);
}

/** The view moved by (dx, dy) CSS px. */
export function panBy(view, dx, dy) {
  return { k: view.k, tx: view.tx + dx, ty: view.ty + dy };
}

/** The view at zoom k with image point (u, v) at viewport position (x, y). */
export function centreOn(k, u, v, x, y) {
  const k2 = clampZoom(k);
  return { k: k2, tx: x - k2 * (u + 0.5), ty: y - k2 * (v + 0.5) };
}

/** Index of the point of `points` ([[u, v], ...]) within `radius` CSS px of (x, y), nearest
 * first; -1 if none. */
export function hitPoint(view, points, x, y, radius) {
  let best = -1;
  let bestD = radius * radius;
  points.forEach(([u, v], i) => {
    const [px, py] = imageToScreen(view, u, v);
    const d = (px - x) ** 2 + (py - y) ** 2;
    if (d <= bestD) { bestD = d; best = i; }
  });
  return best;
}

/** The segment of the polyline `points` nearest to image point (u, v): {index, distance}
 * (index i joins points i and i + 1; distance in image px), or null for fewer than 2 points. */
export function nearestSegment(points, u, v) {
  let best = null;
  for (let i = 0; i + 1 < points.length; i++) {
    const [au, av] = points[i];
    const [bu, bv] = points[i + 1];
    const du = bu - au;
    const dv = bv - av;
    const len2 = du * du + dv * dv;
    const t = len2 > 0 ? Math.min(1, Math.max(0, ((u - au) * du + (v - av) * dv) / len2)) : 0;
    const d = Math.hypot(au + t * du - u, av + t * dv - v);
    if (!best || d < best.distance) best = { index: i, distance: d };
  }
  return best;
}
