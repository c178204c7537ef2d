import "./style.css";
import { exchangeSigninCode, getToken, setToken, setUnauthorizedHandler } from "./api/client";
import { clear, h } from "./lib/dom";
import { comparePage } from "./pages/compare";
import { jobPage } from "./pages/job";
import { jobsPage } from "./pages/jobs";
import { scenesPage } from "./pages/scenes";
import { sharePage } from "./pages/share";
import { signinPage } from "./pages/signin";
import { uploadPage } from "./pages/upload";
import { viewerPage } from "./pages/viewer";

export type Cleanup = (() => void) | void;
export type Page = (root: HTMLElement, params: string[]) => Cleanup | Promise<Cleanup>;

const routes: [RegExp, Page, string][] = [
  [/^\/signin$/, signinPage, "Sign in"],
  [/^\/upload(?:\/([^/]+))?$/, uploadPage, "Upload"],
  [/^\/scenes$/, scenesPage, "Scenes"],
  [/^\/jobs$/, jobsPage, "Jobs"],
  [/^\/jobs\/([^/]+)$/, jobPage, "Job"],
  [/^\/view\/([^/]+)$/, viewerPage, "Viewer"],
  [/^\/compare(?:\/([^/]+))?$/, comparePage, "Compare"],
];

const nav = document.getElementById("nav")!;
const main = document.getElementById("main")!;
let cleanup: Cleanup;
let generation = 0;

function renderNav(path: string): void {
  clear(nav);
  if (!getToken()) return;
  const link = (href: string, label: string) =>
    h("a", { href: `#${href}`, "aria-current": path === href || path.startsWith(`${href}/`) ? "page" : null }, label);
  nav.append(
    link("/upload", "Upload"),
    link("/scenes", "Scenes"),
    link("/jobs", "Jobs"),
    link("/compare", "Compare"),
    h("button", { type: "button", class: "link", onclick: () => { setToken(null); go("/signin"); } }, "Sign out"),
  );
}

export function go(path: string): void {
  if (location.hash === `#${path}`) void route();
  else location.hash = path;
}

async function route(): Promise<void> {
  const gen = ++generation;
  const path = location.hash.replace(/^#/, "") || "/jobs";
  if (typeof cleanup === "function") cleanup();
  cleanup = undefined;
  const [bare] = path.split("?");
  if (!getToken() && bare !== "/signin") {
    location.replace(`#/signin?next=${encodeURIComponent(path)}`);
    return;
  }
  renderNav(bare);
  clear(main);
  for (const [re, page, title] of routes) {
    const m = re.exec(bare);
    if (!m) continue;
    document.title = `${title} · Photofield`;
    try {
      const c = await page(main, m.slice(1).map((x) => (x ? decodeURIComponent(x) : x)));
      if (gen !== generation) {
        if (typeof c === "function") c();
      } else cleanup = c;
    } catch (err) {
      main.append(h("p", { class: "error", role: "alert" }, String((err as Error).message ?? err)));
    }
    return;
  }
  main.append(h("h1", {}, "Not found"), h("p", {}, h("a", { href: "#/jobs" }, "Go to jobs")));
}

setUnauthorizedHandler(() => {
  if (!location.hash.startsWith("#/signin")) {
    setToken(null);
    location.hash = `/signin?expired=1`;
  }
});

/** /signin?code=… (the link `photofield serve` prints on first start): the code leaves the address bar and
 * history at once, and is traded for a token kept like a pasted one. */
async function signinWithCode(): Promise<void> {
  const code = new URLSearchParams(location.search).get("code");
  history.replaceState(null, "", "/#/signin");
  if (!code) return;
  try {
    setToken(await exchangeSigninCode(code));
    history.replaceState(null, "", "/#/upload");
  } catch {
    setToken(null);
    history.replaceState(null, "", "/#/signin?link=used");
  }
}

async function boot(): Promise<void> {
  const share = /^\/s\/([^/]+)\/?$/.exec(location.pathname);
  if (share) {
    // A share link: its read-only viewer only; no sign-in, no navigation, no token sent anywhere.
    document.querySelector(".brand")?.removeAttribute("href");
    document.title = "Shared · Photofield";
    await sharePage(main, decodeURIComponent(share[1]));
    return;
  }
  if (location.pathname === "/signin") await signinWithCode();
  window.addEventListener("hashchange", () => void route());
  void route();
}

void boot();
