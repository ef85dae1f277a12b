// The sign-in page: a user name and password (POST /auth/login), or a pasted API token.
import { api, ApiError, formatDetail } from "../api.js";

/** Render the sign-in page; `signedIn(token, me, signInTokenId)` is called once signed in
 * (signInTokenId: the token's id when a password sign-in made it, else null). */
export function renderLogin(ui, signedIn) {
  const { $, mount, crumbs, guarded } = ui;
  crumbs([["Sign in"]]);
  mount("#tpl-login");
  const name = $("#login-name");
  const password = $("#login-password");
  const error = $("#login-error");
  name.focus();
  $("#password-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    error.hidden = true;
    const button = $("#password-login-btn");
    button.disabled = true;
    try {
      const body = { name: name.value.trim(), password: password.value };
      const signed = await api("/auth/login", { method: "POST", json: body, token: "" });
      const me = await api("/users/me", { token: signed.token });
      signedIn(signed.token, me, signed.token_id);
    } catch (err) {
      // the API's own words: "wrong user name or password", "too many failed sign-ins ..."
      error.textContent = err instanceof ApiError
        ? formatDetail(err.detail) || err.message
        : String(err.message || err);
      error.hidden = false;
      password.select();
    } finally {
      button.disabled = false;
    }
  });
  const input = $("#token-input");
  $("#login-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const token = input.value.trim();
    if (!token) return;
    await guarded(async () => {
      const me = await api("/users/me", { token });
      signedIn(token, me);
    }, $("#login-btn"));
  });
}
