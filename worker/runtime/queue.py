"""The broker: Huey carries only "run job J" messages; the job table holds everything else.

Embedded default: SqliteHuey in the data dir. Scale-out: PriorityRedisHuey. Two queues: `cpu` (SfM-only
jobs) and `gpu` (training); a CPU-only deployment runs the gpu queue on its CPU workers.
"""

from __future__ import annotations

import logging
from functools import lru_cache

from huey import Huey, PriorityRedisHuey, SqliteHuey

log = logging.getLogger("photofield.queue")

POOLS = ("cpu", "gpu")


@lru_cache(maxsize=8)
def get_huey(queue_url: str, pool: str) -> Huey:
    name = f"photofield-{pool}"
    if queue_url.startswith(("redis://", "rediss://", "unix://")):
        huey = PriorityRedisHuey(name=name, url=queue_url, results=False)
    elif queue_url.startswith("sqlite:///"):
        huey = SqliteHuey(name=name, filename=queue_url.removeprefix("sqlite:///"), results=False)
    else:
        raise ValueError(f"unsupported queue URL {queue_url!r}")

    @huey.task(name="run_job")
    def run_job(job_id: str) -> str:  # executed by our worker loop, which reads the argument
        return job_id

    huey.photofield_run_job = run_job  # type: ignore[attr-defined]
    return huey


def pool_for(method: str) -> str:
    return "cpu" if method == "sfm" else "gpu"


def enqueue(queue_url: str, pool: str, job_id: str, priority: int = 0) -> None:
    huey = get_huey(queue_url, pool)
    huey.enqueue(huey.photofield_run_job.s(job_id, priority=priority))


def try_enqueue(queue_url: str, pool: str, job_id: str) -> bool:
    """Enqueue, or log and return False when the broker is down: the job row is already committed as
    `queued`, and the workers' queue sweeper puts it back on the queue once the broker answers."""
    try:
        enqueue(queue_url, pool, job_id)
        return True
    except Exception as e:  # redis.ConnectionError, sqlite3.OperationalError, ...
        log.warning("could not enqueue job %s on %s (%s); the queue sweeper will", job_id, pool, e)
        return False


def pending_ids(queue_url: str, pool: str) -> set[str]:
    """The job ids of the messages waiting on a pool's queue."""
    return {t.args[0] for t in get_huey(queue_url, pool).pending() if t.args}


def dequeue(queue_url: str, pool: str) -> str | None:
    """Pop one message; returns its job id or None."""
    task = get_huey(queue_url, pool).dequeue()
    if task is None:
        return None
    return task.args[0]


def depth(queue_url: str, pool: str) -> int:
    return get_huey(queue_url, pool).pending_count()
