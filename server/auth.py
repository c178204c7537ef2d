"""Bearer tokens: random secrets, stored as SHA-256 hashes, revocable, each scoped to one owner."""

from __future__ import annotations

import hashlib
import secrets
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass

from fastapi import Request
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from server.problems import Problem
from worker.store import Database, Owner, Token, utcnow

TOKEN_PREFIX = "pf_"


def hash_token(secret: str) -> str:
    # Tokens carry 256 bits of randomness, so a fast hash is safe here (no password stretching needed).
    return hashlib.sha256(secret.encode()).hexdigest()


def create_token(db: Database, owner_name: str, token_name: str = "default", role: str | None = None) -> str:
    secret = TOKEN_PREFIX + secrets.token_urlsafe(32)
    with db.session() as s:
        owner = s.scalars(select(Owner).where(Owner.name == owner_name)).first()
        if owner is None:
            owner = Owner(name=owner_name, role=role or "user", created_at=utcnow())
            s.add(owner)
            s.flush()
        elif role:
            owner.role = role
        s.add(Token(owner_id=owner.id, name=token_name, token_hash=hash_token(secret), prefix=secret[:10],
                    created_at=utcnow()))
    return secret


def list_tokens(db: Database) -> list[dict]:
    with db.session() as s:
        rows = s.execute(select(Token, Owner).join(Owner, Token.owner_id == Owner.id)).all()
        return [{"id": t.id, "owner": o.name, "role": o.role, "name": t.name, "prefix": t.prefix,
                 "created_at": t.created_at.isoformat(), "revoked": t.revoked_at is not None} for t, o in rows]


def revoke_token(db: Database, token_id: str, queue_url: str | None = None) -> bool:
    """Revoke by id or prefix. With a Redis queue URL, every API process drops the token from its cache at
    once (server/shared_auth.py); otherwise within the cache's lifetime."""
    from server.shared_auth import publish_revocation

    with db.session() as s:
        t = s.get(Token, token_id)
        if t is None:
            t = s.scalars(select(Token).where(Token.prefix == token_id)).first()
        if t is None:
            return False
        t.revoked_at = utcnow()
        token_hash = t.token_hash
    forget_cached(token_hash)
    publish_revocation(queue_url, token_hash)  # after the commit: a process that re-reads sees it revoked
    return True


@dataclass(frozen=True)
class Principal:
    owner_id: str
    name: str
    role: str
    token_id: str = ""  # the token this caller authenticated with (tickets are bound to it)

    @property
    def operator(self) -> bool:
        return self.role == "operator"


class FailedAuthLimiter:
    """Per-client-address sliding window of failed authentications (brute-force brake)."""

    def __init__(self, per_minute: int):
        self.per_minute = per_minute
        self.failures: dict[str, deque] = defaultdict(deque)
        self.lock = threading.Lock()

    def blocked(self, key: str) -> bool:
        with self.lock:
            q = self.failures[key]
            cutoff = time.monotonic() - 60
            while q and q[0] < cutoff:
                q.popleft()
            return len(q) >= self.per_minute

    def fail(self, key: str) -> None:
        with self.lock:
            self.failures[key].append(time.monotonic())


def bearer(header: str) -> str:
    """The secret of an `Authorization: Bearer <secret>` header value, or ""."""
    return header[7:].strip() if header.lower().startswith("bearer ") else ""


async def authenticate(request: Request) -> Principal:
    """FastAPI dependency: the caller's Principal, or 401 problem. Async so that a cached token costs no
    threadpool hop (every API call passes through here); a cache miss reads the database in the pool."""
    state = request.app.state.pf
    client = request.client.host if request.client else "?"
    if state.auth_limiter.blocked(client):
        raise Problem(429, "Too many failed authentications; wait a minute.", "RATE_LIMITED",
                      headers={"Retry-After": "60"})
    secret = bearer(request.headers.get("authorization", ""))
    if not secret:  # only ever from the header: a token in a URL is refused (server.security.TokenInUrlGuard)
        state.auth_limiter.fail(client)
        raise Problem(401, "Missing bearer token.", "UNAUTHORIZED",
                      "Send 'Authorization: Bearer <token>'; create one with `photofield token create NAME`.",
                      headers={"WWW-Authenticate": "Bearer"})
    principal = _cached(hash_token(secret)) or await run_in_threadpool(lookup, state.db, secret)
    if principal is None:
        state.auth_limiter.fail(client)
        raise Problem(401, "Invalid or revoked token.", "UNAUTHORIZED",
                      "Create a new token with `photofield token create NAME`.",
                      headers={"WWW-Authenticate": "Bearer"})
    return principal


_CACHE_SECONDS = 2.0  # a revocation made by another process (the CLI) takes effect within this
_cache: dict[str, tuple[float, Principal]] = {}
_cache_lock = threading.Lock()


def _cached(key: str) -> Principal | None:
    with _cache_lock:
        hit = _cache.get(key)
        if hit and time.monotonic() - hit[0] < _CACHE_SECONDS:
            return hit[1]
    return None


def lookup(db: Database, secret: str) -> Principal | None:
    key = hash_token(secret)
    now = time.monotonic()
    hit = _cached(key)
    if hit:
        return hit
    principal = _lookup_db(db, key)
    with _cache_lock:
        if principal is None:
            _cache.pop(key, None)
        else:
            if len(_cache) > 10_000:
                _cache.clear()
            _cache[key] = (now, principal)
    return principal


def forget_cached(token_hash: str | None = None) -> None:
    with _cache_lock:
        if token_hash is None:
            _cache.clear()
        else:
            _cache.pop(token_hash, None)


def _lookup_db(db: Database, key: str) -> Principal | None:
    with db.session() as s:
        row = s.execute(select(Token, Owner).join(Owner, Token.owner_id == Owner.id)
                        .where(Token.token_hash == key, Token.revoked_at.is_(None))).first()
        if row is None:
            return None
        token, owner = row
        return Principal(owner.id, owner.name, owner.role, token.id)


def require_operator(p: Principal) -> None:
    if not p.operator:
        raise Problem(403, "Operators only.", "FORBIDDEN", "Ask an operator for a token with the operator role.")
