// COCO run-length encoding (pycocotools' rleToString / rleFrString), column-major masks.

/** Decode a COCO compressed counts string into an array of run lengths (numbers). */
export function countsFromString(s) {
  if (typeof s !== "string") throw new TypeError("counts must be a string");
  const counts = [];
  let p = 0;
  while (p < s.length) {
    let x = 0;
    let k = 0;
    let more = true;
    while (more) {
      if (p >= s.length) throw new Error("truncated RLE counts string");
      const c = s.charCodeAt(p) - 48;
      if (c < 0 || c > 63) throw new Error(`bad RLE character at ${p}`);
      // Arithmetic, not bit operators: no 32-bit overflow for long chunks.
      x += (c & 0x1f) * 2 ** (5 * k);
      more = (c & 0x20) !== 0;
      p += 1;
      k += 1;
      if (!more && (c & 0x10)) x -= 2 ** (5 * k); // sign-extend the last 5-bit chunk
    }
    if (counts.length > 2) x += counts[counts.length - 2];
    counts.push(x);
  }
  return counts;
}

/** Encode run lengths as a COCO compressed counts string (inverse of countsFromString). */
export function countsToString(counts) {
  let out = "";
  for (let i = 0; i < counts.length; i++) {
    let x = counts[i];
    if (i > 2) x -= counts[i - 2];
    let more = true;
    while (more) {
      let c = ((x % 32) + 32) % 32; // x & 0x1f for any sign
      x = Math.floor(x / 32); // arithmetic shift right by 5
      more = (c & 0x10) ? x !== -1 : x !== 0;
      if (more) c |= 0x20;
      out += String.fromCharCode(c + 48);
    }
  }
  return out;
}

/** Run lengths of an RLE object ({size:[h,w], counts: string | number[]}). */
export function rleCounts(rle) {
  if (!rle || !Array.isArray(rle.size) || rle.size.length !== 2) {
    throw new Error("RLE needs size [h, w]");
  }
  return Array.isArray(rle.counts) ? rle.counts.slice() : countsFromString(rle.counts);
}

/**
 * Decode an RLE into a column-major Uint8Array of length h*w (index = x*h + y), like
 * pycocotools.mask.decode(...).ravel(order="F").
 */
export function decodeRle(rle) {
  const [h, w] = rle.size;
  const n = h * w;
  const out = new Uint8Array(n);
  const counts = rleCounts(rle);
  let pos = 0;
  for (let i = 0; i < counts.length; i++) {
    const end = Math.min(n, pos + counts[i]);
    if (i % 2 === 1) out.fill(1, pos, end);
    pos = end;
  }
  return out;
}

/** Decode an RLE into a row-major Uint8Array (index = y*w + x), like decode(...).ravel(). */
export function decodeRleRowMajor(rle) {
  const [h, w] = rle.size;
  const out = new Uint8Array(h * w);
  const counts = rleCounts(rle);
  let pos = 0;
  for (let i = 0; i < counts.length; i++) {
    const c = counts[i];
    if (i % 2 === 1) {
      for (let p = pos; p < pos + c && p < h * w; p++) {
        const x = Math.floor(p / h);
        const y = p - x * h;
        out[y * w + x] = 1;
      }
    }
    pos += c;
  }
  return out;
}

/** Paint an RLE mask into RGBA ImageData (row-major, width w) with colour [r,g,b] and alpha a. */
export function paintRle(imageData, rle, rgb, alpha = 255) {
  const [h, w] = rle.size;
  if (imageData.width !== w || imageData.height !== h) {
    throw new Error(`mask size ${w}x${h} does not match the image ${imageData.width}x${imageData.height}`);
  }
  const data = imageData.data;
  const counts = rleCounts(rle);
  let pos = 0;
  for (let i = 0; i < counts.length; i++) {
    const c = counts[i];
    if (i % 2 === 1) {
      const end = Math.min(pos + c, h * w);
      for (let p = pos; p < end; p++) {
        const x = Math.floor(p / h);
        const y = p - x * h;
        const o = (y * w + x) * 4;
        data[o] = rgb[0];
        data[o + 1] = rgb[1];
        data[o + 2] = rgb[2];
        data[o + 3] = alpha;
      }
    }
    pos += c;
  }
}
