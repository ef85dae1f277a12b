// Thin fetch wrapper for the dlolab REST API (prefix /api/v1, Bearer token): error answers in
// words that say what to fix and whether anything was saved; a lost connection retried.
import {
  backoffMs, holdWrite, onConnectionChange, reportConnectionLost, reportConnectionOk,
} from "./connection.js";

export const API = "/api/v1";
const TOKEN_KEY = "dlolab.token";
// The id of the stored token when a password sign-in made it (signing out revokes it then).
const SIGNIN_KEY = "dlolab.signin-token-id";

export class ApiError extends Error {
  constructor(status, message, detail) {
    super(message);
    this.status = status;
    this.detail = detail;
  }
}

/** The stored token (or ""). */
export function getToken() {
  return localStorage.getItem(TOKEN_KEY) || "";
}

/** Store (or with "" forget) the token; `signInTokenId` is its id when a password sign-in
 * made it (a pasted token has none: signing out only forgets it, a script may still use it). */
export function setToken(token, signInTokenId = null) {
  if (token) localStorage.setItem(TOKEN_KEY, token);
  else localStorage.removeItem(TOKEN_KEY);
  if (token && signInTokenId != null) localStorage.setItem(SIGNIN_KEY, String(signInTokenId));
  else localStorage.removeItem(SIGNIN_KEY);
}

/** The id of the stored token if a password sign-in made it, else null. */
export function getSignInTokenId() {
  const id = localStorage.getItem(SIGNIN_KEY);
  return id && /^\d+$/.test(id) ? Number(id) : null;
}

/** Human text of an API error body's `detail` (a string, or a list of {loc, msg}). */
export function formatDetail(detail) {
  if (detail == null) return "";
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail.map((d) => {
      if (d && typeof d === "object") {
        const loc = Array.isArray(d.loc) ? d.loc.filter((p) => p !== "body").join(".") : "";
        return loc ? `${loc}: ${d.msg}` : String(d.msg ?? JSON.stringify(d));
      }
      return String(d);
    }).join("; ");
  }
  if (typeof detail === "object") return detail.msg || JSON.stringify(detail);
  return String(detail);
}

const IDEMPOTENT = new Set(["GET", "HEAD", "PUT", "DELETE", "OPTIONS"]);
// A proxy or a service that cannot answer now: the connection counts as lost, reads are retried.
const UNAVAILABLE = new Set([502, 503, 504]);
// How long an idempotent request keeps retrying through a lost connection before it gives up.
const RETRY_BUDGET_MS = 120000;

/** Seconds of a Retry-After header (a number of seconds or an HTTP date), or null. */
function retryAfterSeconds(res) {
  const v = res.headers.get("retry-after");
  if (!v) return null;
  if (/^\d+$/.test(v.trim())) return Number(v.trim());
  const at = Date.parse(v);
  return Number.isNaN(at) ? null : Math.max(1, Math.round((at - Date.now()) / 1000));
}

/** What an error answer means for the user's work, after the API's own words ("422: ..."):
 * what to do next, and for a write whether it was saved (a 4xx: nothing was; a 503: not;
 * another 5xx: perhaps). */
function errorText(status, msg, { write, retryAfter }) {
  const wait = retryAfter != null ? `${retryAfter} s` : "a moment";
  const head = `${status}: ${msg}.`;
  const notSaved = write ? " Nothing was saved." : "";
  const maybe = write ? " It may not have been saved: reload to check, then try again." : "";
  switch (status) {
    case 400: return `${head}${notSaved} Correct what it names and try again.`;
    case 401: return `Not signed in or token rejected (401): ${msg}. Sign in again.`;
    case 403: return `Not allowed (403): ${msg}.${notSaved} Ask the project's owner or an admin for access.`;
    case 404: return `${head}${notSaved} It may have been deleted: reload the page.`;
    case 410: return `${head}${notSaved} The stored file is gone from the server: upload it again.`;
    case 409: return `${head} Not saved: ${/version/i.test(msg)
      ? "someone changed it since you opened it; reload the page to see their change, then redo yours."
      : "it conflicts with what is stored."}`;
    case 413: return `${head} Nothing was stored: send a smaller file, or fewer at once.`;
    case 422: return `${head}${notSaved} Correct the field named and try again.`;
    case 429: return `${head}${notSaved} Too many requests: wait ${wait}, then try again.`;
    case 503: return `${head}${notSaved} The service is unavailable: try again in ${wait}.`;
    default:
      if (status >= 500) return `${head}${maybe || " Try again in a moment; if it keeps failing, tell an admin."}`;
      return `${head}${notSaved}`;
  }
}

async function errorFrom(res, write) {
  let detail = null;
  let text = "";
  try {
    text = await res.text();
    detail = JSON.parse(text).detail;
  } catch {
    detail = text || res.statusText;
  }
  const msg = (formatDetail(detail) || res.statusText || "request failed").replace(/[.\s]+$/, "");
  const retryAfter = retryAfterSeconds(res);
  const err = new ApiError(res.status, errorText(res.status, msg, { write, retryAfter }), detail);
  err.retryAfter = retryAfter;
  // false: the server says nothing was stored; null: it may have been
  err.saved = write ? (res.status < 500 || res.status === 503 ? false : null) : undefined;
  return err;
}

/** Wait `ms`, or less when the connection comes back (or `signal` aborts). */
function pause(ms, signal) {
  return new Promise((resolve) => {
    let timer = null;
    let off = () => {};
    const done = () => { clearTimeout(timer); off(); signal?.removeEventListener("abort", done); resolve(); };
    timer = setTimeout(done, ms);
    off = onConnectionChange((online) => { if (online) done(); });
    signal?.addEventListener("abort", done);
  });
}

/**
 * Call the API. `path` is relative to /api/v1. Options: method, json (body as JSON),
 * form (FormData), raw (return the Response), token (override the stored one), headers (more
 * request headers, e.g. If-Match), signal (an AbortSignal), retry (retry through a lost
 * connection; default: for the idempotent methods GET, HEAD, PUT, DELETE only).
 *
 * A network error or a 502/503/504 reports the connection lost (connection.js shows the
 * banner); an idempotent request waits with backoff and tries again, up to two minutes, and
 * any answer clears the banner. A POST is never repeated by itself: its error says that it may
 * not have been saved, and the user decides to try again.
 */
export async function api(path, {
  method = "GET", json, form, raw = false, token, headers: extra, signal, retry,
} = {}) {
  method = method.toUpperCase();
  const headers = { ...(extra || {}) };
  const tok = token ?? getToken();
  if (tok) headers.Authorization = `Bearer ${tok}`;
  let body;
  if (json !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  } else if (form) {
    body = form;
  }
  const write = !["GET", "HEAD", "OPTIONS"].includes(method);
  const retrying = retry ?? IDEMPOTENT.has(method);
  const started = Date.now();
  let held = false; // this write is counted on the connection banner as waiting to be sent
  try {
    for (let attempt = 0; ; attempt++) {
      let res = null;
      let reason;
      try {
        res = await fetch(API + path, { method, headers, body, signal });
      } catch (err) {
        if (err?.name === "AbortError") throw err;
        reason = "the server cannot be reached";
      }
      if (res && UNAVAILABLE.has(res.status)) {
        reason = `the server answers ${res.status}`;
      }
      if (reason === undefined) {
        reportConnectionOk();
        if (!res.ok) throw await errorFrom(res, write);
        if (raw) return res;
        if (res.status === 204) return null;
        const type = res.headers.get("content-type") || "";
        return type.includes("json") ? res.json() : res.text();
      }
      reportConnectionLost(reason);
      const spent = Date.now() - started;
      if (!retrying || spent > RETRY_BUDGET_MS || signal?.aborted) {
        if (res) throw await errorFrom(res, write);
        const err = new ApiError(0, write
          ? `Network error: could not reach the server, so this may not have been saved. Check the connection, then try again${retrying ? "" : " (it was not repeated by itself)"}.`
          : "Network error: could not reach the server for two minutes. Check the connection, then reload the page.", null);
        err.saved = write ? null : undefined;
        throw err;
      }
      if (write && !held) {
        held = true;
        holdWrite(1);
      }
      const after = res ? retryAfterSeconds(res) : null;
      await pause(after != null ? Math.min(after * 1000, 10000) : backoffMs(attempt), signal);
    }
  } finally {
    if (held) holdWrite(-1);
  }
}

/**
 * POST (or `method`) a FormData to `path` with upload progress: `onProgress(sent, total)` as
 * the bytes leave (XMLHttpRequest's upload events; fetch has none). Resolves to the JSON
 * answer; an error answer rejects with the ApiError api() would give (its `detail` the 422's
 * list), a lost connection with one that says the upload may not have been stored. Never
 * repeated by itself: the user decides to send again.
 */
export function uploadWithProgress(path, form, { method = "POST", onProgress, signal } = {}) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open(method, API + path);
    const tok = getToken();
    if (tok) xhr.setRequestHeader("Authorization", `Bearer ${tok}`);
    xhr.upload.onprogress = (ev) => onProgress?.(ev.loaded, ev.lengthComputable ? ev.total : null);
    xhr.onload = async () => {
      const res = new Response(xhr.status === 204 ? null : xhr.responseText, {
        status: xhr.status,
        headers: { "content-type": xhr.getResponseHeader("content-type") || "",
          "retry-after": xhr.getResponseHeader("retry-after") || "" },
      });
      if (xhr.status === 0 || UNAVAILABLE.has(xhr.status)) reportConnectionLost(`the server answers ${xhr.status}`);
      else reportConnectionOk();
      if (!res.ok) { reject(await errorFrom(res, true)); return; }
      resolve(xhr.status === 204 ? null : JSON.parse(xhr.responseText || "null"));
    };
    xhr.onerror = () => {
      reportConnectionLost("the server cannot be reached");
      const err = new ApiError(0, "Network error: the upload did not reach the server, so it may not have been stored. "
        + "Check the connection, then send it again (it was not repeated by itself).", null);
      err.saved = null;
      reject(err);
    };
    xhr.onabort = () => reject(new DOMException("upload cancelled", "AbortError"));
    signal?.addEventListener("abort", () => xhr.abort());
    xhr.send(form);
  });
}

/** Every item of a paginated list route (follows offset/limit). */
export async function listAll(path, { limit = 1000 } = {}) {
  const sep = path.includes("?") ? "&" : "?";
  const items = [];
  let offset = 0;
  for (;;) {
    const page = await api(`${path}${sep}offset=${offset}&limit=${limit}`);
    items.push(...page.items);
    offset += page.items.length;
    if (page.items.length === 0 || offset >= page.total) return items;
  }
}

/** Fetch a binary resource with the token and return a blob. */
export async function fetchBlob(path) {
  const res = await api(path, { raw: true });
  return { blob: await res.blob(), res };
}

/** Download an API resource as a file (through a blob URL). */
export async function download(path, fallbackName) {
  const { blob, res } = await fetchBlob(path);
  const cd = res.headers.get("content-disposition") || "";
  const m = /filename="?([^";]+)"?/.exec(cd);
  const name = m ? m[1] : fallbackName;
  const url = URL.createObjectURL(blob);
  const a = document.createElement("a");
  a.href = url;
  a.download = name;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
  return name;
}
