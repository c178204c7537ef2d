"""Webhooks: a job's `callback_url` is POSTed the Job document on each of its terminal transitions.

The job table is the truth. The transition that ends a job (worker, reaper or cancel; worker/runtime/jobs.py)
writes a `webhook_deliveries` row in its own transaction, holding the job document as it was then. A
sweeper (the API process runs one: server/app.py) claims due rows under a lease, POSTs them and records
every try on the row and as a `webhook` job event. So a crash anywhere loses no delivery, a job that reaches
a terminal state N times (retries) gets N deliveries, and sending never blocks or fails job processing.
Delivery is at least once: a sender that dies after the receiver answered but before it recorded the answer
sends again once its lease runs out; receivers dedupe on `Photofield-Delivery`.

Each try: `POST url` with the JSON body, `Content-Type: application/json`, `Photofield-Event: job.<state>`,
`Photofield-Delivery: <delivery id>`, `Photofield-Attempt: <n>` and `Photofield-Signature: t=<unix>,v1=<hex>`
where hex is HMAC-SHA256(secret, f"{t}." + body) (Stripe's scheme). The secret is one per deployment:
PHOTOFIELD_WEBHOOK_SECRET, else a random `whsec_…` made once in DATA_DIR/webhook.key. A 2xx answer
delivers; anything else (a redirect too: none is followed) or no answer within the timeout is retried after
1, 2, 4, 8 … seconds (bounded), `webhook_max_attempts` tries in all.

Targets must be public: the host is resolved and every address checked (loopback, private, link-local,
shared, reserved, multicast are refused) when the job is created and again before each try, and the
connection goes to the checked address (no second lookup to rebind). `allow_private_callbacks` lifts this.
"""

from __future__ import annotations

import hashlib
import hmac
import http.client
import ipaddress
import json
import logging
import secrets
import socket
import ssl
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session

from worker.settings import Settings
from worker.storage import secret_file
from worker.store import Database, JobEvent, WebhookDelivery, utcnow

log = logging.getLogger("photofield.webhooks")

SIGNATURE_HEADER = "Photofield-Signature"
USER_AGENT = "Photofield-Webhooks/1.0"
SENDERS = 4  # tries in flight at once per sweeper
RESOLVE_TIMEOUT = 5.0
_KEY_FILE = "webhook.key"
_NAT64 = ipaddress.ip_network("64:ff9b::/96")


# ------------------------------------------------------------------------------------------------ targets

class TargetRefused(Exception):
    """The URL may not be called back: `reason` says why."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Target:
    scheme: str
    host: str
    port: int
    path: str  # path and query, as sent on the request line
    ip: str  # the checked address the connection goes to


_resolver: ThreadPoolExecutor | None = None
_resolver_lock = threading.Lock()


def _resolve(host: str, port: int, timeout: float) -> list[str]:
    """Every address of the host (getaddrinfo has no timeout of its own, so it runs in a thread)."""
    global _resolver
    with _resolver_lock:
        if _resolver is None:
            _resolver = ThreadPoolExecutor(max_workers=4, thread_name_prefix="resolve")
    fut = _resolver.submit(socket.getaddrinfo, host, port, 0, socket.SOCK_STREAM)
    try:
        infos = fut.result(timeout)
    except FutureTimeout:
        raise TargetRefused(f"resolving {host} took longer than {timeout:g} s") from None
    except (OSError, UnicodeError) as e:
        raise TargetRefused(f"{host} does not resolve ({e})") from None
    return list(dict.fromkeys(info[4][0] for info in infos))


def _embedded_v4(ip: ipaddress.IPv4Address | ipaddress.IPv6Address) -> ipaddress.IPv4Address | None:
    if ip.version != 6:
        return None
    if ip.ipv4_mapped:
        return ip.ipv4_mapped
    if ip.sixtofour:
        return ip.sixtofour
    if ip in _NAT64:
        return ipaddress.IPv4Address(int(ip) & 0xFFFFFFFF)
    return None


def is_public(address: str) -> bool:
    """Whether an address is on the public internet (not loopback, private, link-local, shared, reserved,
    multicast or unspecified), looking through IPv4 addresses embedded in IPv6 ones."""
    try:
        ip = ipaddress.ip_address(address.split("%", 1)[0])
    except ValueError:
        return False
    inner = _embedded_v4(ip)
    for a in (ip, inner) if inner is not None else (ip,):
        if (not a.is_global or a.is_private or a.is_loopback or a.is_link_local or a.is_multicast
                or a.is_reserved or a.is_unspecified):
            return False
    return True


def check_target(url: str, allow_private: bool, resolve_timeout: float = RESOLVE_TIMEOUT) -> Target:
    """The target of a callback URL, or TargetRefused: http(s) only, no credentials in the URL, and unless
    `allow_private` every address the host resolves to public."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as e:
        raise TargetRefused(f"not a valid URL ({e})") from None
    scheme = parts.scheme.lower()
    if scheme not in ("http", "https"):
        raise TargetRefused("only http and https URLs can be called back")
    host = parts.hostname
    if not host:
        raise TargetRefused("the URL has no host")
    try:
        host = host.encode("idna").decode("ascii")
    except UnicodeError:
        raise TargetRefused("the host name is not valid") from None
    if parts.username is not None or parts.password is not None:
        raise TargetRefused("the URL carries credentials; put a secret in the path or query instead")
    port = port or (443 if scheme == "https" else 80)
    path = parts.path or "/"
    if parts.query:
        path += "?" + parts.query
    addresses = _resolve(host, port, resolve_timeout)
    if not addresses:
        raise TargetRefused(f"{host} does not resolve")
    if not allow_private:
        bad = [a for a in addresses if not is_public(a)]
        if bad:
            raise TargetRefused(f"{host} resolves to a non-public address ({bad[0]})")
    return Target(scheme, host, port, path, addresses[0])


# ---------------------------------------------------------------------------------------------- signatures

def signing_secret(settings: Settings) -> str:
    """The deployment's signing secret: PHOTOFIELD_WEBHOOK_SECRET, else DATA_DIR/webhook.key (made once,
    0600, by whichever process needs it first)."""
    if settings.webhook_secret is not None and settings.webhook_secret.get_secret_value():
        return settings.webhook_secret.get_secret_value()
    path = Path(settings.data_dir) / _KEY_FILE
    secret = secret_file(path, lambda: ("whsec_" + secrets.token_hex(32)).encode()).decode().strip()
    if len(secret) < 16:
        raise RuntimeError(f"{path} holds a secret of {len(secret)} characters; delete it to have one made")
    return secret


def sign(secret: str, timestamp: int, body: bytes) -> str:
    """The Photofield-Signature header's value for a body sent at `timestamp` (unix seconds)."""
    mac = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256).hexdigest()
    return f"t={timestamp},v1={mac}"


def verify(secret: str, header: str, body: bytes, tolerance: float = 300.0, now: float | None = None) -> bool:
    """What a receiver does: the header's timestamp is recent and one of its v1 signatures matches."""
    fields = [kv.split("=", 1) for kv in header.split(",") if "=" in kv]
    stamps = [v for k, v in fields if k.strip() == "t"]
    if len(stamps) != 1 or not stamps[0].strip().isdigit():
        return False
    t = int(stamps[0])
    if abs((time.time() if now is None else now) - t) > tolerance:
        return False
    want = sign(secret, t, body).split("v1=", 1)[1]
    return any(k.strip() == "v1" and hmac.compare_digest(v.strip(), want) for k, v in fields)


# ------------------------------------------------------------------------------------------------- outbox

def enqueue(s: Session, job_id: str, url: str, state: str, doc: dict[str, Any]) -> None:
    """The delivery of one terminal transition, in the transition's transaction; due at once."""
    now = utcnow()
    s.add(WebhookDelivery(job_id=job_id, event=f"job.{state}", url=url, payload=doc, status="pending",
                          attempts=[], next_attempt_at=now, created_at=now))


def backoff(attempt: int, settings: Settings) -> float:
    """Seconds to wait after failed try number `attempt` (1-based): base, 2·base, 4·base … up to the bound."""
    return min(settings.webhook_backoff_seconds * 2 ** (attempt - 1), settings.webhook_backoff_max_seconds)


def _lease_seconds(settings: Settings) -> float:
    # a try takes at most about three timeouts (connect, send, answer); the lease outlasts it
    return settings.webhook_timeout_seconds * 3 + 10


@dataclass(frozen=True)
class Claim:
    id: str
    token: str
    job_id: str
    event: str
    url: str
    payload: dict[str, Any]
    attempt: int  # the number of the try about to be made


def claim_due(db: Database, settings: Settings, limit: int) -> list[Claim]:
    """Up to `limit` pending deliveries whose next try is due and that no sender holds, each leased to the
    caller by a guarded UPDATE (two sweepers never both send the same try)."""
    if limit <= 0:
        return []
    now = utcnow()
    D = WebhookDelivery  # noqa: N806
    free = or_(D.lease_expires_at.is_(None), D.lease_expires_at < now)
    with db.session() as s:
        ids = s.scalars(select(D.id).where(D.status == "pending", D.next_attempt_at <= now, free)
                        .order_by(D.next_attempt_at).limit(limit)).all()
    out: list[Claim] = []
    for delivery_id in ids:
        token = uuid.uuid4().hex
        with db.session() as s:
            res = s.execute(update(D).where(D.id == delivery_id, D.status == "pending", free)
                            .values(lease_expires_at=now + timedelta(seconds=_lease_seconds(settings)),
                                    lease_token=token))
            if res.rowcount != 1:
                continue
            d = s.get(D, delivery_id)
            out.append(Claim(d.id, token, d.job_id, d.event, d.url, dict(d.payload or {}),
                             len(d.attempts or []) + 1))
    return out


# -------------------------------------------------------------------------------------------------- sending

class _PinnedHTTP(http.client.HTTPConnection):
    """Connects to the checked address, whatever the host name resolves to now."""

    def __init__(self, target: Target, timeout: float):
        super().__init__(target.host, target.port, timeout=timeout)
        self._ip = target.ip

    def connect(self) -> None:
        self.sock = socket.create_connection((self._ip, self.port), self.timeout)


class _PinnedHTTPS(http.client.HTTPSConnection):
    def __init__(self, target: Target, timeout: float):
        super().__init__(target.host, target.port, timeout=timeout, context=ssl.create_default_context())
        self._ip = target.ip

    def connect(self) -> None:
        sock = socket.create_connection((self._ip, self.port), self.timeout)
        self.sock = self._context.wrap_socket(sock, server_hostname=self.host)


def post(target: Target, body: bytes, headers: dict[str, str],
         timeout: float) -> tuple[int | None, str | None]:
    """One POST: (status code, None) for a 2xx; (status code or None, why it failed) otherwise."""
    conn_type = _PinnedHTTPS if target.scheme == "https" else _PinnedHTTP
    conn = conn_type(target, timeout)
    try:
        conn.request("POST", target.path, body=body, headers=headers)
        resp = conn.getresponse()
        resp.read(65536)  # the receiver's answer is not kept
        if 200 <= resp.status < 300:
            return resp.status, None
        if 300 <= resp.status < 400:
            return resp.status, "redirects are not followed"
        return resp.status, f"HTTP {resp.status}"
    except Exception as e:  # OSError, HTTPException, SSLError, …: a failed try, never a failed sender
        return None, f"{type(e).__name__}: {e}"[:300]
    finally:
        conn.close()


def attempt(settings: Settings, secret: str, claim: Claim) -> dict[str, Any]:
    """Make one try of a claimed delivery; the record of it (not yet stored)."""
    started = utcnow()
    t0 = time.monotonic()
    status: int | None = None
    try:
        target = check_target(claim.url, settings.allow_private_callbacks)
    except TargetRefused as e:
        error: str | None = f"refused: {e.reason}"
    else:
        body = json.dumps(claim.payload, separators=(",", ":"), ensure_ascii=False).encode()
        headers = {"Content-Type": "application/json", "User-Agent": USER_AGENT,
                   "Photofield-Event": claim.event, "Photofield-Delivery": claim.id,
                   "Photofield-Attempt": str(claim.attempt),
                   SIGNATURE_HEADER: sign(secret, int(time.time()), body)}
        status, error = post(target, body, headers, settings.webhook_timeout_seconds)
    return {"attempt": claim.attempt, "at": started.isoformat(), "status_code": status, "error": error,
            "duration_ms": round((time.monotonic() - t0) * 1000, 1)}


def record(db: Database, settings: Settings, claim: Claim, entry: dict[str, Any]) -> str | None:
    """Store a try on its delivery and as a `webhook` job event, and release the lease: the delivery is
    then succeeded, failed (tries used up) or pending again with its next try due after the backoff.
    Returns the outcome (delivered | retrying | failed), None when the lease was lost or the job deleted."""
    now = utcnow()
    with db.session() as s:
        d = s.get(WebhookDelivery, claim.id, with_for_update=True)
        if d is None or d.lease_token != claim.token or d.status != "pending":
            return None
        d.attempts = [*(d.attempts or []), entry]
        next_at: datetime | None = None
        if entry["error"] is None:
            d.status, d.delivered_at, outcome = "succeeded", now, "delivered"
        elif entry["attempt"] >= settings.webhook_max_attempts:
            d.status, outcome = "failed", "failed"
        else:
            next_at = now + timedelta(seconds=backoff(entry["attempt"], settings))
            outcome = "retrying"
        d.next_attempt_at, d.lease_expires_at, d.lease_token = next_at, None, None
        # `reason`, not `error`: the web client folds an event's `error`, `state`, `attempts` into the job
        s.add(JobEvent(job_id=d.job_id, ts=now, kind="webhook", data={
            "delivery_id": d.id, "event": d.event, "attempt": entry["attempt"], "outcome": outcome,
            "status_code": entry["status_code"], "reason": entry["error"], "duration_ms": entry["duration_ms"],
            "next_attempt_at": next_at.isoformat() if next_at else None}))
    host = urlsplit(claim.url).hostname
    log.info("webhook %s of job %s to %s: try %d %s (%s) in %.0f ms", claim.event, claim.job_id, host,
             entry["attempt"], outcome, entry["status_code"] or entry["error"], entry["duration_ms"])
    return outcome


def deliver(db: Database, settings: Settings, secret: str, claim: Claim) -> str | None:
    return record(db, settings, claim, attempt(settings, secret, claim))


class Sweeper:
    """Sends due deliveries in a background thread (up to SENDERS at once), every `webhook_sweep_seconds`."""

    def __init__(self, settings: Settings, db: Database):
        self.settings, self.db = settings, db
        self.interval = settings.webhook_sweep_seconds
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._busy: set[str] = set()
        self._lock = threading.Lock()
        self._secret: str | None = None

    def start(self) -> Sweeper:
        if self.interval > 0 and self._thread is None:
            self._pool = ThreadPoolExecutor(max_workers=SENDERS, thread_name_prefix="webhook")
            self._thread = threading.Thread(target=self._run, name="webhook-sweeper", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)  # a leased try left over is sent again later

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                self.sweep()
            except Exception:
                log.exception("webhook sweep failed")

    def sweep(self) -> int:
        """Claim what is due and hand it to the senders; how many were claimed."""
        if self._secret is None:
            self._secret = signing_secret(self.settings)
        with self._lock:
            free = SENDERS - len(self._busy)
        claims = claim_due(self.db, self.settings, free)
        for c in claims:
            with self._lock:
                self._busy.add(c.id)
            if self._pool is None:  # not started: send here, one after the other
                self._send(c)
            else:
                self._pool.submit(self._send, c)
        return len(claims)

    def _send(self, claim: Claim) -> None:
        try:
            deliver(self.db, self.settings, self._secret, claim)
        except Exception:
            log.exception("webhook delivery %s failed", claim.id)
        finally:
            with self._lock:
                self._busy.discard(claim.id)
