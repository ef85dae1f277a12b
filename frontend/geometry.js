// Canvas <-> image pixel mapping. Image pixel coordinates: u right, v down, the centre of the
// top-left pixel is (0, 0), so pixel (i, j) covers [i - 0.5, i + 0.5] x [j - 0.5, j + 0.5].
// The canvas backing store is exactly the image size (canvas px x covers [x, x + 1]).

/** Image pixel coordinates [u, v] of a mouse event on a canvas drawn at image resolution. */
export function eventToImage(canvas, clientX, clientY) {
  const rect = canvas.getBoundingClientRect();
  // Content box: skip borders and padding so scaling uses the drawn area only.
  const style = getComputedStyle(canvas);
  const left = rect.left + parseFloat(style.borderLeftWidth) + parseFloat(style.paddingLeft);
  const top = rect.top + parseFloat(style.borderTopWidth) + parseFloat(style.paddingTop);
  const cw = canvas.clientWidth - parseFloat(style.paddingLeft) - parseFloat(style.paddingRight);
  const ch = canvas.clientHeight - parseFloat(style.paddingTop) - parseFloat(style.paddingBottom);
  return displayToImage(clientX - left, clientY - top, cw, ch, canvas.width, canvas.height);
}

/** Map a position (x, y) in a displayed area of cw x ch CSS px showing a w x h image to [u, v]. */
export function displayToImage(x, y, cw, ch, w, h) {
  const u = (x * w) / cw - 0.5;
  const v = (y * h) / ch - 0.5;
  return [clamp(u, -0.5, w - 0.5), clamp(v, -0.5, h - 0.5)];
}

/** Canvas drawing coordinates of image pixel coordinates [u, v]. */
export function imageToCanvas(u, v) {
  return [u + 0.5, v + 0.5];
}

function clamp(x, lo, hi) {
  return Math.min(hi, Math.max(lo, x));
}
