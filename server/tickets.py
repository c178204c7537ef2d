"""Stream tickets: what a browser puts in a URL instead of its bearer token.

EventSource and WebSocket clients cannot send an Authorization header, and a URL ends up in access logs,
proxy logs and browser history. So the client trades its token (in the header) for a ticket with
POST /api/v1/jobs/{id}/tickets and opens `…/stream?ticket=…` or `…/events?ticket=…` with it.

A ticket is an HMAC-SHA256-signed statement "owner O, through token T, may watch job J by SCOPE until E",
not a token: it is good for one job and one read-only purpose (`stream`: the WebSocket of frames,
`events`: the server-sent events), for 60 seconds (checked when a connection opens; an open stream goes
on), and no longer once token T is revoked. Every API process verifies it with the same key (a random key
in the data folder, shared by the processes that share it; or PHOTOFIELD_TICKET_SECRET), so nothing is
stored per ticket.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import secrets
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import select

from server.auth import Principal
from worker.storage import secret_file
from worker.store import Database, Owner, Token

TICKET_PREFIX = "pft_"  # never a token: those start with "pf_" and tickets are refused as bearer tokens
TTL_SECONDS = 60
SCOPES = ("stream", "events")
_MAX_LEN = 1024
_KEY_FILE = "ticket.key"


def load_key(data_dir: Path) -> bytes:
    """The signing key: PHOTOFIELD_TICKET_SECRET, else the data folder's key file (created once, 0600)."""
    env = os.environ.get("PHOTOFIELD_TICKET_SECRET")
    if env:
        return hashlib.sha256(env.encode()).digest()
    path = data_dir / _KEY_FILE
    key = secret_file(path, lambda: secrets.token_bytes(32))
    if len(key) < 32:
        raise RuntimeError(f"{path} holds {len(key)} bytes; delete it to have a new key made")
    return key


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def _sign(key: bytes, body: str) -> str:
    return _b64(hmac.new(key, b"photofield-ticket-v1." + body.encode(), hashlib.sha256).digest())


@dataclass(frozen=True)
class Issued:
    ticket: str
    expires_at: str
    job_id: str
    scope: str


def issue(key: bytes, p: Principal, job_id: str, scope: str, now: float | None = None) -> Issued:
    """A ticket for `p` (through its token) to watch `job_id` by `scope`. The caller checks that p may see
    the job."""
    if scope not in SCOPES:
        raise ValueError(f"unknown scope {scope!r}")
    exp = int(now if now is not None else time.time()) + TTL_SECONDS
    claims = {"j": job_id, "o": p.owner_id, "t": p.token_id, "s": scope, "e": exp, "n": secrets.token_hex(6)}
    body = _b64(json.dumps(claims, separators=(",", ":")).encode())
    return Issued(TICKET_PREFIX + body + "." + _sign(key, body),
                  datetime.fromtimestamp(exp, UTC).isoformat(), job_id, scope)


class TicketError(Exception):
    def __init__(self, code: str, detail: str):
        super().__init__(detail)
        self.code, self.detail = code, detail


HINT = ("Get a new ticket with POST /api/v1/jobs/{job_id}/tickets (Authorization: Bearer <token>) and open the "
        "stream with ?ticket=…; or send the Authorization header.")


@dataclass(frozen=True)
class Claims:
    job_id: str
    owner_id: str
    token_id: str
    scope: str
    expires: int


def verify(key: bytes, ticket: str, job_id: str, scope: str, now: float | None = None) -> Claims:
    """The ticket's claims if it is genuine, unexpired and for this job and scope; else TicketError."""
    if not ticket.startswith(TICKET_PREFIX) or len(ticket) > _MAX_LEN or ticket.count(".") != 1:
        raise TicketError("TICKET_INVALID", "Not a ticket.")
    body, sig = ticket[len(TICKET_PREFIX):].split(".")
    if not hmac.compare_digest(sig, _sign(key, body)):
        raise TicketError("TICKET_INVALID", "The ticket's signature does not match.")
    try:
        c = json.loads(_unb64(body))
        claims = Claims(str(c["j"]), str(c["o"]), str(c["t"]), str(c["s"]), int(c["e"]))
    except (ValueError, KeyError, TypeError) as e:
        raise TicketError("TICKET_INVALID", "The ticket is malformed.") from e
    if claims.job_id != job_id:
        raise TicketError("TICKET_INVALID", "The ticket is for another job.")
    if claims.scope != scope:
        raise TicketError("TICKET_INVALID", f"The ticket is for the {claims.scope} of the job, not its {scope}.")
    if (now if now is not None else time.time()) > claims.expires:
        raise TicketError("TICKET_EXPIRED", "The ticket has expired.")
    return claims


def principal(db: Database, claims: Claims) -> Principal | None:
    """The owner the ticket speaks for, while the token it was issued through is not revoked."""
    with db.session() as s:
        row = s.execute(select(Token, Owner).join(Owner, Token.owner_id == Owner.id)
                        .where(Token.id == claims.token_id, Owner.id == claims.owner_id,
                               Token.revoked_at.is_(None))).first()
        if row is None:
            return None
        token, owner = row
        return Principal(owner.id, owner.name, owner.role, token.id)
