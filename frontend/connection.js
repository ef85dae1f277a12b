// The connection banner: "Connection lost — retrying…" while the server cannot be reached (a
// network error, or 502/503/504 from a proxy or a service that is down), cleared when a request
// gets through again. api.js reports each failure and success here; while the connection is
// down this module probes GET /api/v1/health with backoff, so the banner clears (and the views
// hear "dlolab:online") even when nothing else is asking.

const PROBE_PATH = "/api/v1/health";
const PROBE_MIN_MS = 1000;
const PROBE_MAX_MS = 8000;

const listeners = new Set();
let lost = null; // {since, reason} while the connection is down, else null
let probeTimer = null;
let probeDelay = PROBE_MIN_MS;
let probing = false;

/** Whether the server is unreachable as far as the app knows. */
export function isConnectionLost() {
  return lost !== null;
}

/** Call `fn(online: boolean)` whenever the connection is lost or comes back; returns an
 * unsubscribe function. */
export function onConnectionChange(fn) {
  listeners.add(fn);
  return () => listeners.delete(fn);
}

function banner() {
  return {
    box: document.getElementById("connection"),
    text: document.getElementById("connection-text"),
    retry: document.getElementById("connection-retry"),
  };
}

let probeAt = null; // when the next probe goes out (ms since the epoch), while one is timed
let ticker = null; // re-renders the countdown each second while the connection is down
let waitingWrites = 0; // writes (PUT, DELETE) held back, to be sent again when the server answers

/** The banner's words: what is wrong, when the next try is, and what waits to be sent. */
export function connectionText(reason, nextTryMs, writes) {
  const when = nextTryMs == null ? "Retrying…"
    : `Retrying in ${Math.max(1, Math.ceil(nextTryMs / 1000))} s…`;
  const held = writes === 0 ? ""
    : ` ${writes} change${writes === 1 ? " waits" : "s wait"} to be sent: it is saved once the server answers (keep this page open).`;
  return `Connection lost: ${reason}. ${when}${held}`;
}

function render() {
  const { box, text, retry } = banner();
  if (!box) return;
  box.hidden = lost === null;
  box.dataset.writes = String(waitingWrites);
  if (lost === null) return;
  const next = probeAt == null ? null : probeAt - Date.now();
  if (text) text.textContent = connectionText(lost.reason, next, waitingWrites);
  if (retry && !retry.dataset.wired) {
    retry.dataset.wired = "1";
    retry.addEventListener("click", () => probeNow());
  }
}

/** A write that waits for the connection (+1) or is done waiting (-1): the banner counts them,
 * so nobody has to guess whether their change was saved. */
export function holdWrite(delta) {
  waitingWrites = Math.max(0, waitingWrites + delta);
  render();
}

function emit(online) {
  for (const fn of listeners) {
    try { fn(online); } catch (err) { console.error(err); }
  }
  window.dispatchEvent(new CustomEvent(online ? "dlolab:online" : "dlolab:offline"));
}

/** A request could not reach the server (`reason` in words): show the banner and probe. */
export function reportConnectionLost(reason) {
  const first = lost === null;
  lost = { since: Date.now(), reason: reason || "the server does not answer" };
  if (first) {
    probeDelay = PROBE_MIN_MS;
    clearInterval(ticker);
    ticker = setInterval(render, 1000);
    emit(false);
  }
  render();
  if (!probeTimer && !probing) scheduleProbe();
}

/** A request got an answer from the server: the connection is back (clears the banner). */
export function reportConnectionOk() {
  if (lost === null) return;
  lost = null;
  clearTimeout(probeTimer);
  clearInterval(ticker);
  probeTimer = null;
  probeAt = null;
  render();
  emit(true);
}

function scheduleProbe() {
  clearTimeout(probeTimer);
  const delay = probeDelay;
  probeDelay = Math.min(PROBE_MAX_MS, probeDelay * 2);
  probeAt = Date.now() + delay;
  render();
  probeTimer = setTimeout(probeNow, delay);
}

/** Ask the health route now (the banner's "Retry now"). */
export async function probeNow() {
  clearTimeout(probeTimer);
  probeTimer = null;
  probeAt = null;
  if (lost === null || probing) return;
  render();
  probing = true;
  let up = false;
  try {
    const res = await fetch(PROBE_PATH, { cache: "no-store" });
    up = ![502, 503, 504].includes(res.status);
  } catch {
    up = false;
  } finally {
    probing = false;
  }
  if (up) reportConnectionOk();
  else if (lost !== null) scheduleProbe();
}

/** How long to wait before retry `attempt` (0, 1, ...) of an idempotent request, in ms:
 * 0.5, 1, 2, 4, then 5 s, a little jittered so that many tabs do not retry in step. */
export function backoffMs(attempt) {
  const base = Math.min(5000, 500 * 2 ** attempt);
  return Math.round(base * (0.85 + 0.3 * Math.random()));
}

// The browser's own word that the network is gone or back.
window.addEventListener("offline", () => reportConnectionLost("the browser is offline"));
window.addEventListener("online", () => probeNow());

// Leaving the page while changes wait to be sent would lose them: the browser asks first.
window.addEventListener("beforeunload", (ev) => {
  if (waitingWrites === 0) return;
  ev.preventDefault();
  ev.returnValue = "";
});
