// Thin fetch wrapper for the dlolab REST API (prefix /api/v1, Bearer token).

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

async function errorFrom(res) {
  let detail = null;
  let text = "";
  try {
    text = await res.text();
    detail = JSON.parse(text).detail;
  } catch {
    detail = text || res.statusText;
  }
  let msg = formatDetail(detail) || res.statusText || "request failed";
  if (res.status === 401) msg = `Not signed in or token rejected (401): ${msg}`;
  else if (res.status === 403) msg = `Not allowed (403): ${msg}`;
  else msg = `${res.status}: ${msg}`;
  return new ApiError(res.status, msg, detail);
}

/**
 * Call the API. `path` is relative to /api/v1. Options: method, json (body as JSON),
 * form (FormData), raw (return the Response), token (override the stored one).
 */
export async function api(path, { method = "GET", json, form, raw = false, token } = {}) {
  const headers = {};
  const tok = token ?? getToken();
  if (tok) headers.Authorization = `Bearer ${tok}`;
  let body;
  if (json !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  } else if (form) {
    body = form;
  }
  let res;
  try {
    res = await fetch(API + path, { method, headers, body });
  } catch (err) {
    throw new ApiError(0, `Network error: could not reach the server (${err.message})`, null);
  }
  if (!res.ok) throw await errorFrom(res);
  if (raw) return res;
  if (res.status === 204) return null;
  const type = res.headers.get("content-type") || "";
  return type.includes("json") ? res.json() : res.text();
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
