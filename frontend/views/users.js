// The admins' users page: every user, a new user (their first token shown once), a new password.
import { api, listAll } from "../api.js";

/** The admins' panel: every user (name, role, whether they have a password), a new user (with
 * an optional password; their first token is shown once), a user's new password. `current()`
 * says whether this view is still the routed one. */
export async function renderUsers(ui, current) {
  const { $, el, mount, crumbs, guarded, toast, state } = ui;
  crumbs([["Users"]]);
  mount("#tpl-users");
  if (!state.me || state.me.role !== "admin") {
    $("#view").replaceChildren(el("section", { class: "card narrow", dataset: { page: "users" } },
      el("h1", {}, "Users"), el("p", { class: "muted" }, "Only admins manage users.")));
    return;
  }
  const rows = $("#user-rows");
  const pick = $("#setpw-user");
  const choose = (uid) => {
    pick.value = String(uid);
    $("#setpw-password").focus();
  };
  const load = async () => {
    const users = await listAll("/users");
    if (!current()) return;
    const chosen = pick.value;
    rows.replaceChildren();
    pick.replaceChildren();
    for (const u of users) {
      rows.append(el("tr", { dataset: { id: u.id, name: u.name } },
        el("td", { class: "user-name" }, u.name),
        el("td", {}, el("span", { class: "pill" }, u.role)),
        el("td", { class: "user-password" }, u.has_password ? "yes" : el("span", { class: "muted" }, "no")),
        el("td", {}, el("button", {
          class: "btn small", type: "button", title: `Set ${u.name}'s password`,
          onclick: () => choose(u.id),
        }, "Set password"))));
      pick.append(el("option", { value: u.id }, `${u.name} (${u.role})`));
    }
    if (chosen) pick.value = chosen;
  };
  $("#user-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    await guarded(async () => {
      const body = { name: $("#user-name").value.trim(), role: $("#user-role").value };
      const password = $("#user-password").value;
      if (password) body.password = password;
      const made = await api("/users", { method: "POST", json: body });
      $("#user-form").reset();
      $("#new-user-name").textContent = made.name;
      $("#new-user-token").value = made.token;
      $("#new-user").hidden = false;
      toast(`User “${made.name}” created`);
      await load();
    }, $("#user-create"));
  });
  $("#new-user-copy").addEventListener("click", async () => {
    const field = $("#new-user-token");
    field.select();
    try {
      await navigator.clipboard.writeText(field.value);
      toast("Token copied");
    } catch {
      toast("Select the token and copy it (Ctrl-C)");
    }
  });
  $("#setpw-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    await guarded(async () => {
      const uid = Number(pick.value);
      const password = $("#setpw-password").value;
      await api(`/users/${uid}/password`, { method: "PUT", json: { password } });
      $("#setpw-password").value = "";
      const name = pick.selectedOptions[0]?.textContent || `user ${uid}`;
      toast(`Password set for ${name}`);
      await load();
    }, $("#setpw-btn"));
  });
  await guarded(load);
}
