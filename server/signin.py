"""First start: a one-time sign-in code, printed by `photofield serve` while no owner exists.

The link carries a code, never a token (a URL ends up in logs and history): the sign-in page trades it with
POST /api/v1/auth/exchange for a bearer token of a new operator owner, which stays in the page's storage.
Only the code's SHA-256 is stored; it is good once (a guarded UPDATE marks it used) and for CODE_SECONDS.
"""

from __future__ import annotations

import hashlib
import secrets
from datetime import timedelta

from sqlalchemy import func, select, update

from server.auth import create_token
from worker.store import Database, Owner, SigninCode, utcnow

CODE_SECONDS = 600
FIRST_OWNER = "admin"


def has_owner(db: Database) -> bool:
    with db.session() as s:
        return bool(s.scalar(select(func.count()).select_from(Owner)))


def _hash(code: str) -> str:
    return hashlib.sha256(code.encode()).hexdigest()


def create_code(db: Database, seconds: float = CODE_SECONDS) -> str:
    code = secrets.token_urlsafe(24)
    now = utcnow()
    with db.session() as s:
        s.add(SigninCode(code_hash=_hash(code), created_at=now, expires_at=now + timedelta(seconds=seconds)))
    return code


def exchange(db: Database, code: str) -> tuple[str, str, str] | None:
    """(token, owner, role) for an unused, unexpired code, which is used up; None otherwise."""
    now = utcnow()
    with db.session() as s:
        used = s.execute(update(SigninCode)
                         .where(SigninCode.code_hash == _hash(code), SigninCode.used_at.is_(None),
                                SigninCode.expires_at > now)
                         .values(used_at=now)).rowcount
    if used != 1:
        return None
    return create_token(db, FIRST_OWNER, token_name="first sign-in", role="operator"), FIRST_OWNER, "operator"


def signin_link(host: str, port: int, code: str) -> str:
    shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
    if ":" in shown:
        shown = f"[{shown}]"
    return f"http://{shown}:{port}/signin?code={code}"
