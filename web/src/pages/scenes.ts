import { api, ok } from "../api/client";
import { h } from "../lib/dom";
import { formatBytes, formatTime } from "../lib/format";
import { go } from "../main";

export async function scenesPage(root: HTMLElement): Promise<void> {
  const list = await ok(api.GET("/api/v1/scenes", { params: { query: { limit: 200 } } }));
  const msg = h("p", { role: "alert", class: "error" });
  root.append(
    h("div", { class: "row", style: "justify-content:space-between;align-items:center" },
      h("h1", {}, "Scenes"), h("a", { class: "button primary", href: "#/upload" }, "New scene")),
    msg,
    h("div", { class: "card table-wrap" },
      list.items.length
        ? h("table", { "data-testid": "scenes-table" },
            h("thead", {}, h("tr", {}, h("th", {}, "Name"), h("th", {}, "Images"), h("th", { class: "hide-narrow" }, "Size"), h("th", { class: "hide-narrow" }, "Created"), h("th", {}, ""))),
            h("tbody", {}, list.items.map((s) =>
              h("tr", { "data-scene": s.id },
                h("td", {}, h("a", { href: `#/upload/${s.id}` }, s.name)),
                h("td", {}, String(s.n_images)),
                h("td", { class: "hide-narrow" }, formatBytes(s.bytes)),
                h("td", { class: "hide-narrow" }, h("small", {}, formatTime(s.created_at))),
                h("td", {},
                  h("a", { href: `#/jobs?scene=${s.id}` }, "Jobs"), " · ",
                  h("a", { href: `#/compare/${s.id}` }, "Compare"), " · ",
                  h("button", { type: "button", class: "link", onclick: async () => {
                    if (!confirm(`Delete scene “${s.name}” with its images and jobs?`)) return;
                    try {
                      await ok(api.DELETE("/api/v1/scenes/{scene_id}", { params: { path: { scene_id: s.id } } }));
                      go("/scenes");
                    } catch (err) {
                      msg.textContent = (err as Error).message;
                    }
                  } }, "Delete"))))))
        : h("p", { class: "muted" }, "No scenes yet. ", h("a", { href: "#/upload" }, "Upload photos")), ` ${list.total} in all.`),
  );
}
