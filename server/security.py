"""Secrets stay out of URLs and logs; browsers get a strict policy on every response.

- TokenInUrlGuard: a request with `access_token` in its query string is refused (401 TOKEN_IN_URL; a
  WebSocket is closed with 4401) on every route, before any route sees it: a URL ends up in access logs,
  proxy logs and browser history. Bearer tokens go in the Authorization header; streams take a ticket
  (server/tickets.py).
- SecurityHeaders: Content-Security-Policy, X-Content-Type-Options, Referrer-Policy and the framing rule
  (X-Frame-Options / frame-ancestors), which is chosen per path prefix so that an embed route can allow
  framing while everything else refuses it.
- RedactSecrets: a logging filter that replaces the values of `ticket=`, `code=` (sign-in links) and
  `access_token=` (and anything shaped like a token, a ticket or a share secret) with `***` in log records;
  installed on uvicorn's loggers and handlers.
"""

from __future__ import annotations

import copy
import logging
import re
from collections.abc import Mapping
from typing import Any
from urllib.parse import parse_qsl

from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocket

from server import problems

# --------------------------------------------------------------------------------------- tokens in URLs

TOKEN_IN_URL_HINT = ("Send the token in the 'Authorization: Bearer <token>' header. Browsers' EventSource and "
                     "WebSocket, which cannot, get a short-lived ticket with POST /api/v1/jobs/{job_id}/tickets "
                     "and pass it as ?ticket=….")
_REFUSED_PARAMS = frozenset({"access_token"})


def token_in_query(query_string: bytes) -> bool:
    if not query_string:
        return False
    try:
        names = {k.lower() for k, _ in parse_qsl(query_string.decode("latin-1"), keep_blank_values=True)}
    except ValueError:
        return False
    return not names.isdisjoint(_REFUSED_PARAMS)


class TokenInUrlGuard:
    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket") and token_in_query(scope.get("query_string", b"")):
            if scope["type"] == "websocket":
                await WebSocket(scope, receive, send).close(code=4401, reason="TOKEN_IN_URL")
                return
            response = problems.problem_response(
                401, "A bearer token in a URL is refused: URLs are logged.", "TOKEN_IN_URL", TOKEN_IN_URL_HINT,
                headers={"WWW-Authenticate": "Bearer", "Cache-Control": "no-store"})
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


# ------------------------------------------------------------------------------------------ the headers

# The built web client (web/dist) loads its own scripts and styles only. The splat viewer (Spark) compiles
# WebAssembly ('wasm-unsafe-eval', which allows no JavaScript eval) in a worker it starts from a blob: URL;
# frames, videos and downloads are blob: URLs; the favicon is a data: URL. The WebSocket is same-origin ('self').
CSP: dict[str, str] = {
    "default-src": "'self'",
    "script-src": "'self' 'wasm-unsafe-eval'",
    "worker-src": "'self' blob:",
    "style-src": "'self'",
    "img-src": "'self' data: blob:",
    "media-src": "'self' blob:",  # a fly-through video plays from the blob: URL it was fetched into
    "connect-src": "'self'",
    "font-src": "'self'",
    "object-src": "'none'",
    "base-uri": "'none'",
    "form-action": "'self'",
}
# FastAPI's Swagger UI page (/api/docs) is an inline script plus the swagger-ui bundle from a CDN.
DOCS_CSP = {**CSP, "script-src": "'self' 'unsafe-inline' https://cdn.jsdelivr.net",
            "style-src": "'self' 'unsafe-inline' https://cdn.jsdelivr.net",
            "img-src": "'self' data: https://fastapi.tiangolo.com"}
DEFAULT_CSP_BY_PREFIX: dict[str, dict[str, str]] = {"/api/docs": DOCS_CSP}

NO_FRAMING = "'none'"
# Path prefix -> frame-ancestors sources, for routes that may be framed (server/app.py: share pages, {"/s/":
# "*"}). Every other path refuses framing.
DEFAULT_FRAMING: dict[str, str] = {}


def _longest(prefixes: Mapping[str, Any], path: str) -> Any:
    best = None
    for prefix in prefixes:
        if path.startswith(prefix) and (best is None or len(prefix) > len(best)):
            best = prefix
    return prefixes[best] if best is not None else None


class HeaderPolicy:
    """Which security headers a path's responses carry."""

    def __init__(self, framing: Mapping[str, str] | None = None,
                 csp_by_prefix: Mapping[str, Mapping[str, str]] | None = None, csp: Mapping[str, str] = CSP):
        self.framing = dict(DEFAULT_FRAMING if framing is None else framing)
        self.csp_by_prefix = dict(DEFAULT_CSP_BY_PREFIX if csp_by_prefix is None else csp_by_prefix)
        self.csp = dict(csp)
        self._cache: dict[tuple[int, str], list[tuple[bytes, bytes]]] = {}

    def for_path(self, path: str) -> list[tuple[bytes, bytes]]:
        csp = _longest(self.csp_by_prefix, path) or self.csp
        ancestors = _longest(self.framing, path) or NO_FRAMING
        key = (id(csp), ancestors)
        hit = self._cache.get(key)
        if hit is None:
            policy = "; ".join(f"{k} {v}" for k, v in {**csp, "frame-ancestors": ancestors}.items())
            out = [(b"content-security-policy", policy.encode()), (b"x-content-type-options", b"nosniff"),
                   (b"referrer-policy", b"no-referrer")]
            if ancestors == NO_FRAMING:
                out.append((b"x-frame-options", b"DENY"))
            elif ancestors == "'self'":
                out.append((b"x-frame-options", b"SAMEORIGIN"))
            hit = self._cache[key] = out
        return hit

    def as_dict(self, path: str) -> dict[str, str]:
        return {k.decode(): v.decode() for k, v in self.for_path(path)}


class SecurityHeaders:
    """Adds the path's security headers to every HTTP response (a header the route set itself is kept)."""

    def __init__(self, app: ASGIApp, policy: HeaderPolicy | None = None):
        self.app = app
        self.policy = policy or HeaderPolicy()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = self.policy.for_path(scope.get("path", "/"))

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {k.lower() for k, _ in headers}
                headers += [(k, v) for k, v in extra if k not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


# ------------------------------------------------------------------------------------------------- logs

_SECRET_PATTERNS = [
    (re.compile(r"(?i)(?<!\w)((?:access(?:_|%5f)token|ticket|code)=)[^&\s\"'#]*"), r"\1***"),  # code: sign-in links
    (re.compile(r"\bpfs_[A-Za-z0-9_\-]+"), "pfs_***"),  # a share secret (in /s/… paths)
    (re.compile(r"\bpft_[A-Za-z0-9_.\-]+"), "pft_***"),  # a ticket
    (re.compile(r"\bpf_[A-Za-z0-9_\-]{8,}"), "pf_***"),  # a bearer token
]


def redact(text: str) -> str:
    for pattern, repl in _SECRET_PATTERNS:
        text = pattern.sub(repl, text)
    return text


class RedactSecrets(logging.Filter):
    """Redacts tokens and tickets in a record's message and its string arguments (uvicorn's access formatter
    reads the arguments one by one, so their number and order stay)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, Mapping):
            record.args = {k: redact(v) if isinstance(v, str) else v for k, v in record.args.items()}
        return True


LOGGERS = ("uvicorn", "uvicorn.error", "uvicorn.access", "photofield.server")


def install_log_redaction() -> None:
    """Adds RedactSecrets to uvicorn's loggers (whatever launched the app), once."""
    for name in LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactSecrets) for f in logger.filters):
            logger.addFilter(RedactSecrets())


def uvicorn_log_config() -> dict:
    """uvicorn's default logging config with RedactSecrets on its handlers (for `photofield serve`)."""
    from uvicorn.config import LOGGING_CONFIG

    config = copy.deepcopy(LOGGING_CONFIG)
    config.setdefault("filters", {})["redact_secrets"] = {"()": "server.security.RedactSecrets"}
    for handler in config.get("handlers", {}).values():
        handler["filters"] = [*handler.get("filters", []), "redact_secrets"]
    return config
