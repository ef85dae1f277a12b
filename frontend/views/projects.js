// The projects page: the projects the user sees, and a new project.
import { api, listAll } from "../api.js";

/** Render the projects page; `current()` says whether this view is still the routed one. */
export async function renderProjects(ui, current) {
  const { $, el, mount, crumbs, guarded, toast, state } = ui;
  crumbs([["Projects"]]);
  mount("#tpl-projects");
  const list = $("#project-list");
  const load = async () => {
    const projects = await listAll("/projects");
    if (!current()) return;
    list.replaceChildren();
    for (const p of projects) {
      state.projects.set(p.id, p);
      list.append(el("li", { class: "project-item", dataset: { id: p.id } },
        el("a", { href: `#/p/${p.id}`, class: "project-link" }, p.name),
        el("span", { class: "tags" }, ...p.categories.map((c) => el("span", { class: "tag" }, c))),
        el("span", { class: "muted small" }, p.description || ""),
      ));
    }
    $("#project-empty").hidden = projects.length > 0;
  };
  $("#project-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const name = $("#project-name").value.trim();
    const categories = $("#project-categories").value.split(",").map((s) => s.trim()).filter(Boolean);
    const description = $("#project-description").value.trim();
    await guarded(async () => {
      const body = { name, description };
      if (categories.length) body.categories = categories;
      const p = await api("/projects", { method: "POST", json: body });
      toast(`Project “${p.name}” created`);
      location.hash = `#/p/${p.id}`;
    }, $("#project-create"));
  });
  await guarded(load);
}
