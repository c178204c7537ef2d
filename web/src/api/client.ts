// Thin typed client over the generated OpenAPI types (src/api/schema.d.ts, `npm run gen:api`).
import createClient, { type Middleware } from "openapi-fetch";
import type { components, paths } from "./schema";

export type Schemas = components["schemas"];
export type Job = Schemas["Job"];
export type JobState = Schemas["JobState"];
export type Scene = Schemas["Scene"];
export type SceneDetail = Schemas["SceneDetail"];
export type Options = Schemas["Options"];
export type MethodOptions = Schemas["MethodOptions"];
export type Option = Schemas["Option"];
export type UploadResult = Schemas["UploadResult"];
export type UploadSession = Schemas["UploadSession"];
export type FileResult = Schemas["FileResult"];
export type Warning = Schemas["Warning"];
export type Artifact = Schemas["Artifact"];
export type Problem = Schemas["Problem"];
export type Worker = Schemas["Worker"];
export type Queue = Schemas["Queue"];
export type Info = Schemas["Info"];
export type JobCreate = Schemas["JobCreate"];

const TOKEN_KEY = "photofield.token";

export function getToken(): string | null {
  try {
    return localStorage.getItem(TOKEN_KEY);
  } catch {
    return null;
  }
}

export function setToken(token: string | null): void {
  if (token) localStorage.setItem(TOKEN_KEY, token);
  else localStorage.removeItem(TOKEN_KEY);
}

export function authHeaders(): Record<string, string> {
  const t = getToken();
  return t ? { Authorization: `Bearer ${t}` } : {};
}

/** The problem's detail (or title), with the messages of its `errors` (e.g. which option was invalid). */
export function problemMessage(p?: Partial<Problem>): string {
  if (!p) return "";
  const base = p.detail || p.title || "";
  const details = (p.errors ?? [])
    .map((e) => {
      const o = e as { loc?: unknown[]; msg?: string; message?: string };
      const where = Array.isArray(o.loc) ? o.loc.filter((x) => x !== "body").join(".") : "";
      const msg = o.msg ?? o.message ?? "";
      return where && msg ? `${where}: ${msg}` : msg || where;
    })
    .filter(Boolean);
  return details.length ? `${base} ${details.join("; ")}` : base;
}

/** An RFC 9457 problem raised as an exception. */
export class ApiError extends Error {
  status: number;
  code: string;
  hint?: string;
  problem?: Partial<Problem>;
  constructor(status: number, problem?: Partial<Problem>, fallback?: string) {
    super(problemMessage(problem) || fallback || `HTTP ${status}`);
    this.status = status;
    this.code = problem?.code ?? `HTTP_${status}`;
    this.hint = problem?.hint;
    this.problem = problem;
  }
}

let onUnauthorized: () => void = () => {};
export function setUnauthorizedHandler(fn: () => void): void {
  onUnauthorized = fn;
}

const auth: Middleware = {
  onRequest({ request }) {
    const t = getToken();
    if (t) request.headers.set("Authorization", `Bearer ${t}`);
    return request;
  },
  onResponse({ response }) {
    if (response.status === 401) onUnauthorized();
    return response;
  },
};

export const api = createClient<paths>({ baseUrl: typeof location !== "undefined" ? location.origin : "" });
api.use(auth);

/** Unwraps an openapi-fetch result, throwing ApiError on an error status. */
export async function ok<T>(
  p: Promise<{ data?: T; error?: unknown; response: Response }>,
): Promise<T> {
  const { data, error, response } = await p;
  if (!response.ok) {
    const prob = (typeof error === "object" && error ? error : undefined) as Partial<Problem> | undefined;
    throw new ApiError(response.status, prob, typeof error === "string" ? error : response.statusText);
  }
  return data as T;
}

/** Parses a problem document from a raw Response or XHR text. */
export function problemFromText(status: number, text: string): ApiError {
  try {
    return new ApiError(status, JSON.parse(text) as Partial<Problem>);
  } catch {
    return new ApiError(status, undefined, text.slice(0, 200) || `HTTP ${status}`);
  }
}

/** Raw authenticated GET of a path (for blobs/text the typed client does not model well). */
export async function getRaw(path: string, init?: RequestInit): Promise<Response> {
  const res = await fetch(path, { ...init, headers: { ...authHeaders(), ...(init?.headers ?? {}) } });
  if (res.status === 401) onUnauthorized();
  if (!res.ok) throw problemFromText(res.status, await res.text());
  return res;
}

export function artifactUrl(jobId: string, name: string): string {
  return `/api/v1/jobs/${encodeURIComponent(jobId)}/artifacts/${name.split("/").map(encodeURIComponent).join("/")}`;
}

export type Ticket = Schemas["Ticket"];
export type TicketScope = Schemas["TicketScope"];

/** A short-lived ticket for one job's stream or events (POST /api/v1/jobs/{id}/tickets, by the header):
 * what goes in a WebSocket's or an EventSource's URL, which cannot carry headers. The token never does. */
export function getTicket(jobId: string, scope: TicketScope): Promise<Ticket> {
  return ok(api.POST("/api/v1/jobs/{job_id}/tickets", { params: { path: { job_id: jobId } }, body: { scope } }));
}

/** ws(s)://host/api/v1/jobs/{id}/stream?ticket=… for a `stream` ticket. */
export function streamUrlFor(jobId: string, ticket: string, loc: { protocol: string; host: string } = location): string {
  const proto = loc.protocol === "https:" ? "wss:" : "ws:";
  return `${proto}//${loc.host}/api/v1/jobs/${encodeURIComponent(jobId)}/stream?ticket=${encodeURIComponent(ticket)}`;
}

/** A fresh ticket's stream URL (one per connection: tickets live 60 s and are checked when it opens). */
export async function streamUrl(jobId: string): Promise<string> {
  return streamUrlFor(jobId, (await getTicket(jobId, "stream")).ticket);
}

let infoCache: { token: string | null; p: Promise<Info> } | null = null;
/** GET /api/v1/info, once per token. */
export function getInfo(): Promise<Info> {
  const t = getToken();
  if (!infoCache || infoCache.token !== t) {
    const p = ok(api.GET("/api/v1/info"));
    infoCache = { token: t, p };
    p.catch(() => (infoCache = null));
  }
  return infoCache.p;
}

export type Share = Schemas["Share"];
export type ShareCreated = Schemas["ShareCreated"];
export type SharedJob = Schemas["SharedJob"];
export type ShareEmbed = Schemas["ShareEmbed"];

/** A share link's own API (/s/{share}/…): no token, the secret in the path is the only credential. */
export function shareBase(secret: string): string {
  return `/s/${encodeURIComponent(secret)}`;
}

export function sharedArtifactUrl(secret: string, name: string): string {
  return `${shareBase(secret)}/api/artifacts/${name.split("/").map(encodeURIComponent).join("/")}`;
}

/** ws(s)://host/s/{share}/api/stream?ticket=… with a fresh ticket the share issues. */
export async function sharedStreamUrl(secret: string, loc: { protocol: string; host: string } = location): Promise<string> {
  const res = await fetch(`${shareBase(secret)}/api/tickets`, {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ scope: "stream" }),
  });
  if (!res.ok) throw problemFromText(res.status, await res.text());
  const t = (await res.json()) as Ticket;
  const proto = loc.protocol === "https:" ? "wss:" : "ws:";
  return `${proto}//${loc.host}${shareBase(secret)}/api/stream?ticket=${encodeURIComponent(t.ticket)}`;
}

/** Trades a one-time sign-in code (the link `photofield serve` prints on first start) for a token. */
export async function exchangeSigninCode(code: string): Promise<string> {
  const out = await ok(api.POST("/api/v1/auth/exchange", { body: { code } }));
  return out.token;
}
