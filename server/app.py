"""The FastAPI application: API under /api/v1, operations at the root, the web client at /."""

from __future__ import annotations

from contextlib import asynccontextmanager
from dataclasses import dataclass, field

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import DBAPIError
from starlette.exceptions import HTTPException as StarletteHTTPException

from server import problems, shared_auth, tickets
from server.auth import FailedAuthLimiter, forget_cached
from server.security import HeaderPolicy, SecurityHeaders, TokenInUrlGuard, install_log_redaction
from worker.runtime import webhooks
from worker.settings import REPO_ROOT, Settings, get_settings
from worker.storage import Storage
from worker.store import Database

API = "/api/v1"
WEB_DIST = REPO_ROOT / "web" / "dist"


@dataclass
class AppState:
    settings: Settings
    db: Database
    storage: Storage
    auth_limiter: FailedAuthLimiter | shared_auth.RedisFailedAuthLimiter
    ticket_key: bytes = b""  # signs stream tickets (server/tickets.py)
    header_policy: HeaderPolicy = field(default_factory=HeaderPolicy)
    renderers: dict = field(default_factory=dict)  # job id -> (checkpoint stamp, renderer)


def create_app(settings: Settings | None = None, migrate: bool = True) -> FastAPI:
    settings = settings or get_settings()
    settings.ensure_dirs()
    db = Database(settings.db_url)
    if migrate:
        db.migrate()

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        # Webhook deliveries are sent from the API process, which every deployment runs (workers only write
        # them, with the job's terminal transition): worker/runtime/webhooks.py.
        sweeper = webhooks.Sweeper(settings, db).start()
        listener = (shared_auth.RevocationListener(settings.queue, forget_cached).start()
                    if shared_auth.is_redis(settings.queue) else None)
        try:
            yield
        finally:
            sweeper.stop()
            if listener:
                listener.stop()

    app = FastAPI(title="Photofield API", version="1.0.0", docs_url="/api/docs", redoc_url=None,
                  openapi_url="/api/openapi.json", lifespan=lifespan)
    # Share pages are made to be embedded anywhere (read-only, nothing to click-jack); the rest refuses framing.
    policy = HeaderPolicy(framing={"/s/": "*"})
    app.state.pf = AppState(settings, db, Storage(settings.data_dir),
                            _limiter(settings),
                            ticket_key=tickets.load_key(settings.data_dir), header_policy=policy)
    install_log_redaction()
    # The last added runs first: security headers on every response, CORS, then the token-in-URL guard.
    app.add_middleware(TokenInUrlGuard)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"],
                           allow_headers=["*"])
    app.add_middleware(SecurityHeaders, policy=policy)
    app.add_exception_handler(problems.Problem, problems.on_problem)
    app.add_exception_handler(StarletteHTTPException, problems.on_http)
    app.add_exception_handler(RequestValidationError, problems.on_validation)
    app.add_exception_handler(DBAPIError, problems.on_database_error)
    app.add_exception_handler(Exception, problems.on_unhandled)

    from server.routes import artifacts, auth, jobs, ops, scenes, shares, stream, uploads, videos

    app.include_router(ops.root)
    app.include_router(shares.public)
    for module in (ops, auth, scenes, uploads, jobs, artifacts, videos, stream, shares):
        app.include_router(module.router, prefix=API)
    _mount_web(app)
    return app


def _limiter(settings: Settings):
    """Failed authentications counted per client address: in Redis where the deployment has it (every API
    process shares the window), else in this process."""
    local = FailedAuthLimiter(settings.limits.failed_auth_per_minute)
    if shared_auth.is_redis(settings.queue):
        return shared_auth.RedisFailedAuthLimiter(settings.limits.failed_auth_per_minute, settings.queue, local)
    return local


def _mount_web(app: FastAPI) -> None:
    index = WEB_DIST / "index.html"
    if (WEB_DIST / "assets").is_dir():
        app.mount("/assets", StaticFiles(directory=WEB_DIST / "assets"), name="assets")

    @app.get("/", include_in_schema=False)
    def web_index():
        if index.exists():
            return FileResponse(index)
        return HTMLResponse(FALLBACK_PAGE)

    @app.get("/{path:path}", include_in_schema=False)
    def web_files(path: str):
        # Files at the root of web/dist (favicon etc.); everything else is the single-page app.
        if path.startswith(("api/", "healthz", "readyz", "metrics", "s/")):
            raise StarletteHTTPException(404, "Not found")
        candidate = (WEB_DIST / path).resolve()
        if candidate.is_file() and candidate.is_relative_to(WEB_DIST.resolve()):
            return FileResponse(candidate)
        if index.exists():
            return FileResponse(index)
        raise StarletteHTTPException(404, "Not found")


FALLBACK_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>Photofield</title></head>
<body><h1>Photofield</h1><p>The web client is not built. Run <code>make web</code> (or <code>make serve</code>).
The API lives under <a href="/api/docs">/api/v1</a>.</p></body></html>"""
