// dlolab annotators' app: the shell and the router. The pages are modules under views/ (each
// renders into #view and its root carries data-page); the helpers they share are in ui.js.
import { api, getSignInTokenId, getToken, setToken, ApiError } from "./api.js";
import { countsFromString, countsToString, decodeRle } from "./rle.js";
import {
  $, clearError, guarded, openIn3D, pageProjectId, runCleanups, setOnUnauthorized,
  showError, state, toast, ui, viewerUrl,
} from "./ui.js";
import { renderEvaluation } from "./views/evaluation.js";
import { renderImage } from "./views/image.js";
import { renderLogin } from "./views/login.js";
import { renderPlanningList, renderPlanningSession } from "./views/planning.js";
import { renderProject } from "./views/project.js";
import { renderProjects } from "./views/projects.js";
import { renderReview } from "./views/review.js";
import { renderSegmenters } from "./views/segmenters.js";
import { renderSetup } from "./views/setup.js";
import { renderUsers } from "./views/users.js";

let routeSeq = 0;

// Exposed for tests and the console.
window.dlolab = { state, decodeRle, countsFromString, countsToString };

window.addEventListener("unhandledrejection", (ev) => showError(ev.reason));
$("#banner-close").addEventListener("click", clearError);

$("#viewer-link").href = viewerUrl();
$("#viewer-link").addEventListener("click", (ev) => {
  if (!getToken()) return; // not signed in: the link opens the view's own sign-in
  ev.preventDefault();
  const pid = pageProjectId();
  guarded(() => openIn3D(pid != null ? { project_id: pid } : {}));
});

// ---------------------------------------------------------------------------------- auth
function renderAuth() {
  const who = $("#whoami");
  if (state.me) {
    who.textContent = `${state.me.name} · ${state.me.role}`;
    who.hidden = false;
    $("#logout").hidden = false;
    $("#logout").title = getSignInTokenId() != null
      ? "Sign out: this sign-in's token is revoked"
      : "Sign out: the pasted token is forgotten in this browser (it stays valid)";
  } else {
    who.hidden = true;
    $("#logout").hidden = true;
  }
  $("#users-link").hidden = !(state.me && state.me.role === "admin");
}

/** Forget the token; one made by a password sign-in is revoked first (DELETE of the caller's
 * own token), so it cannot be used again from a copy. A pasted token is only forgotten: it may
 * be a script's. */
async function signOut() {
  const tokenId = getSignInTokenId();
  if (tokenId != null && getToken()) {
    try {
      await api(`/users/me/tokens/${tokenId}`, { method: "DELETE" });
    } catch (err) {
      // an expired or already revoked token: there is nothing left to revoke
      if (!(err instanceof ApiError && err.status === 401)) {
        showError(err);
        return;
      }
    }
  }
  setToken("");
  state.me = null;
  renderAuth();
  clearError();
  toast("Signed out");
  location.hash = "#/";
  route();
}

$("#logout").addEventListener("click", () => guarded(signOut, $("#logout")));

/** Signed in with this token (and `me`): store it, then show where the user was going. */
function signedIn(token, me, signInTokenId = null) {
  setToken(token, signInTokenId);
  state.me = me;
  clearError();
  renderAuth();
  toast(`Signed in as ${me.name}`);
  if (location.hash === "#/login" || !location.hash) location.hash = "#/";
  route();
}

function showLogin() {
  runCleanups();
  renderLogin(ui, signedIn);
}

// A 401 from any call: the token is gone, so sign in again.
setOnUnauthorized(() => {
  renderAuth();
  showLogin();
});

// ---------------------------------------------------------------------------------- router
// The pages by URL hash, first match wins: [pattern, (match, current) => render]. `current()`
// says whether the page is still the routed one (a later hash change makes it false).
const ROUTES = [
  [/^#\/p\/(\d+)\/i\/(\d+)$/, (m, current) => renderImage(ui, +m[1], +m[2], current)],
  [/^#\/p\/(\d+)\/evaluation$/, (m, current) => renderEvaluation(ui, +m[1], current)],
  [/^#\/p\/(\d+)\/review$/, (m, current) => renderReview(ui, +m[1], current)],
  [/^#\/p\/(\d+)\/segmenters$/, (m, current) => renderSegmenters(ui, +m[1], current)],
  [/^#\/p\/(\d+)\/setup(?:\/([a-z]+))?$/, (m, current) => renderSetup(ui, +m[1], m[2] || null, current)],
  [/^#\/p\/(\d+)$/, (m, current) => renderProject(ui, +m[1], current)],
  [/^#\/users$/, (m, current) => renderUsers(ui, current)],
  [/^#\/planning\/(\d+)$/, (m, current) => renderPlanningSession(ui, +m[1], current)],
  [/^#\/planning$/, (m, current) => renderPlanningList(ui, current)],
  [/^/, (m, current) => renderProjects(ui, current)], // #/ and anything unknown
];

async function route() {
  const seq = ++routeSeq;
  runCleanups();
  if (!getToken()) {
    showLogin();
    return;
  }
  if (!state.me) {
    try {
      state.me = await api("/users/me");
      renderAuth();
    } catch (err) {
      if (err instanceof ApiError && err.status === 401) setToken("");
      showError(err);
      showLogin();
      return;
    }
  }
  if (seq !== routeSeq) return;
  const hash = location.hash || "#/";
  const current = () => seq === routeSeq;
  for (const [pattern, render] of ROUTES) {
    const m = pattern.exec(hash);
    if (m) return render(m, current);
  }
}
window.addEventListener("hashchange", route);

route();
