// The job page's "Share" panel: make read-only links (shown once), list them, revoke them.
import { api, ok, type Share } from "../api/client";
import { clear, h } from "../lib/dom";
import { formatTime } from "../lib/format";

const EXPIRY: [string, number | null][] = [["never", null], ["1 hour", 3600], ["1 day", 86400], ["7 days", 604800], ["30 days", 2592000]];

export function sharePanel(jobId: string): HTMLElement {
  const list = h("div", { "data-testid": "shares" });
  const made = h("div", { "data-testid": "share-made" });
  const msg = h("p", { role: "alert", class: "error" });
  const label = h("input", { id: "share-label", name: "label", maxlength: 200, placeholder: "who it is for (optional)" });
  const expiry = h("select", { id: "share-expiry", name: "expiry" }, EXPIRY.map(([t, s]) => h("option", { value: s === null ? "" : String(s) }, t)));
  const path = { params: { path: { job_id: jobId } } };

  const refresh = async () => {
    let items: Share[] = [];
    try {
      items = (await ok(api.GET("/api/v1/jobs/{job_id}/shares", path))).items;
    } catch (err) {
      msg.textContent = (err as Error).message;
    }
    clear(list);
    if (!items.length) return list.append(h("p", { class: "muted" }, "No links yet."));
    list.append(h("table", {},
      h("thead", {}, h("tr", {}, h("th", {}, "Link"), h("th", {}, "Made"), h("th", {}, "Expires"), h("th", {}, "State"), h("th", {}, ""))),
      h("tbody", {}, items.map((s) => {
        const state = s.revoked ? "revoked" : s.expired ? "expired" : "active";
        return h("tr", { "data-share": s.id, "data-state": state },
          h("td", {}, h("code", {}, `${s.prefix}…`), s.label ? ` ${s.label}` : ""),
          h("td", {}, formatTime(s.created_at)),
          h("td", {}, s.expires_at ? formatTime(s.expires_at) : "never"),
          h("td", {}, state),
          h("td", {}, state === "active" ? h("button", { type: "button", "data-testid": "revoke-share", onclick: () => void revoke(s.id) }, "Revoke") : null));
      }))));
  };
  const revoke = async (id: string) => {
    msg.textContent = "";
    try {
      await ok(api.DELETE("/api/v1/jobs/{job_id}/shares/{share_id}", { params: { path: { job_id: jobId, share_id: id } } }));
    } catch (err) {
      msg.textContent = (err as Error).message;
    }
    await refresh();
  };
  const create = async (e: Event) => {
    e.preventDefault();
    msg.textContent = "";
    clear(made);
    try {
      const secs = expiry.value ? Number(expiry.value) : null;
      const s = await ok(api.POST("/api/v1/jobs/{job_id}/shares", { ...path, body: { label: label.value.trim(), expires_in_seconds: secs } }));
      const url = h("input", { readonly: true, value: s.url, "data-testid": "share-url", "aria-label": "Share link", size: 60 });
      made.append(
        h("p", {}, "Anyone with this link can view the job (read-only). It is shown only now:"),
        h("p", { class: "row" }, url, h("button", { type: "button", onclick: () => void navigator.clipboard?.writeText(s.url) }, "Copy"),
          h("a", { class: "button", href: s.url, target: "_blank", rel: "noopener" }, "Open")),
      );
      const embed = await fetch(s.embed_url).then((r) => (r.ok ? r.json() : null)).catch(() => null) as { html?: string } | null;
      if (embed?.html) made.append(h("label", {}, "Embed ", h("textarea", { readonly: true, rows: 2, cols: 60, "data-testid": "share-embed" }, embed.html)));
      label.value = "";
    } catch (err) {
      msg.textContent = (err as Error).message;
    }
    await refresh();
  };
  const form = h("form", { class: "row", onsubmit: create },
    h("label", { for: "share-label" }, "Label ", label),
    h("label", { for: "share-expiry" }, "Expires ", expiry),
    h("button", { type: "submit", class: "primary", "data-testid": "create-share" }, "Create link"));
  const panel = h("section", { class: "card", "data-testid": "share-panel", hidden: true },
    h("h2", {}, "Share"), form, made, msg, list);
  void refresh();
  return panel;
}
