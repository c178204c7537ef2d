import { api, ok, setToken } from "../api/client";
import { h } from "../lib/dom";
import { go } from "../main";

export function signinPage(root: HTMLElement): void {
  const q = new URLSearchParams(location.hash.split("?")[1] ?? "");
  const next = q.get("next") || "/upload";
  const input = h("input", { id: "token", name: "token", type: "password", autocomplete: "current-password", required: true, placeholder: "pf_…" });
  const msg = h("p", { role: "status", class: "error" }, q.get("expired") ? "Your token was not accepted; sign in again." :
    q.get("link") ? "That sign-in link was used already or has expired; paste a token instead." : "");
  const button = h("button", { type: "submit", class: "primary" }, "Sign in");
  const form = h(
    "form",
    { class: "card signin", "aria-labelledby": "signin-title" },
    h("h1", { id: "signin-title" }, "Sign in"),
    h("p", { class: "help" }, "Paste an API token (", h("code", {}, "photofield token create NAME"), "). It is kept in this browser only."),
    h("input", { type: "text", name: "username", autocomplete: "username", value: "photofield", hidden: true, "aria-hidden": "true" }),
    h("label", { for: "token" }, "Token", input),
    h("p", {}, button),
    msg,
  );
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    const token = input.value.trim();
    if (!token) return;
    button.disabled = true;
    msg.textContent = "Checking…";
    setToken(token);
    try {
      await ok(api.GET("/api/v1/info"));
      msg.textContent = "";
      go(next.startsWith("/") && !next.startsWith("/signin") ? next : "/upload");
    } catch (err) {
      setToken(null);
      msg.textContent = `Sign-in failed: ${(err as Error).message}`;
      button.disabled = false;
      input.focus();
    }
  });
  root.append(form);
  input.focus();
}
