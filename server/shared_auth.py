"""What several API processes must agree on about authentication, kept in Redis in the scale-out shape:

- the failed-auth limiter: one sliding window per client address (a sorted set of failure times), so an
  attacker cannot multiply the limit by the number of API processes;
- revocations: `revoke_token` publishes the token's hash on a channel each API process listens to, and
  drops it from its token cache at once (the cache's 2 s lifetime stays the bound when a message is lost).

Where Redis is unreachable the limiter falls back to the process's own window, so authentication never
fails because the broker restarts.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid

log = logging.getLogger("photofield.auth")

CHANNEL = "photofield:revoked"
_PREFIX = "photofield:authfail:"


def is_redis(url: str | None) -> bool:
    return bool(url) and url.startswith(("redis://", "rediss://", "unix://"))


def _client(url: str):
    import redis

    return redis.Redis.from_url(url, socket_timeout=1, socket_connect_timeout=1)


class RedisFailedAuthLimiter:
    """FailedAuthLimiter's interface over a Redis sorted set per client address (shared by every process)."""

    def __init__(self, per_minute: int, url: str, local):
        self.per_minute = per_minute
        self.redis = _client(url)
        self.local = local  # the process's own window: used while Redis does not answer

    def blocked(self, key: str) -> bool:
        try:
            k = _PREFIX + key
            pipe = self.redis.pipeline()
            pipe.zremrangebyscore(k, 0, time.time() - 60)
            pipe.zcard(k)
            return int(pipe.execute()[1]) >= self.per_minute
        except Exception as e:
            log.warning("failed-auth limiter: Redis unreachable (%s); using this process's window", e)
            return self.local.blocked(key)

    def fail(self, key: str) -> None:
        self.local.fail(key)
        try:
            k = _PREFIX + key
            now = time.time()
            pipe = self.redis.pipeline()
            pipe.zadd(k, {f"{now}:{uuid.uuid4().hex[:8]}": now})
            pipe.expire(k, 120)
            pipe.execute()
        except Exception as e:
            log.warning("failed-auth limiter: Redis unreachable (%s)", e)


def publish_revocation(url: str | None, token_hash: str) -> None:
    """Tell every API process to drop the token from its cache now."""
    if not is_redis(url):
        return
    try:
        _client(url).publish(CHANNEL, token_hash)
    except Exception as e:  # the cache's lifetime still bounds the delay
        log.warning("could not publish a revocation (%s); it takes effect within the cache's lifetime", e)


class RevocationListener:
    """A thread that drops revoked tokens from this process's cache as their hashes are published;
    reconnects when Redis restarts."""

    def __init__(self, url: str, forget):
        self.url, self.forget = url, forget
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="revocations", daemon=True)

    def start(self) -> RevocationListener:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                pubsub = _client(self.url).pubsub(ignore_subscribe_messages=True)
                pubsub.subscribe(CHANNEL)
                self.forget(None)  # revocations made while we were not listening
                while not self._stop.is_set():
                    msg = pubsub.get_message(timeout=0.5)
                    if msg and msg.get("type") == "message":
                        self.forget(msg["data"].decode())
            except Exception as e:
                log.warning("revocation listener: %s; reconnecting", e)
                self._stop.wait(1.0)
