"""One typed Settings object for every process (env vars PHOTOFIELD_*, or a .env file)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

REPO_ROOT = Path(__file__).resolve().parent.parent


class Limits(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PHOTOFIELD_LIMIT_", extra="ignore")

    max_file_bytes: int = 256 * 1024**2  # one uploaded file
    max_request_bytes: int = 4 * 1024**3  # one multipart request / one chunked upload
    max_files_per_request: int = 2000
    max_pixels: int = 120_000_000  # decompression-bomb guard, per image
    max_zip_entries: int = 5000
    max_zip_bytes: int = 8 * 1024**3  # uncompressed
    max_images_per_scene: int = 5000
    min_free_bytes: int = 256 * 1024**2  # refuse uploads (DISK_FULL) below this
    owner_max_bytes: int = 50 * 1024**3
    owner_max_concurrent_jobs: int = 8
    failed_auth_per_minute: int = 30


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PHOTOFIELD_", env_file=".env", extra="ignore")

    data_dir: Path = Path("data")
    database_url: str | None = None  # default: SQLite file in data_dir
    queue_url: str | None = None  # default: Huey SQLite in data_dir; "redis://host:port/db" for scale-out
    datasets_dir: Path = REPO_ROOT.parent / "shared" / "datasets"
    device: str = "auto"  # auto | cpu | cuda
    embedded_workers: int = 1  # worker processes `photofield serve` starts (0: none)
    lease_seconds: float = 30.0  # a running job whose lease is older is re-queued by the reaper
    heartbeat_seconds: float = 3.0
    reaper_seconds: float = 5.0
    max_attempts: int = 3
    upload_ttl_seconds: float = 24 * 3600.0  # abandoned chunked uploads are deleted after this
    cancel_grace_seconds: float = 5.0  # cooperative stop, then SIGTERM, then SIGKILL after as long again
    job_memory_bytes: int | None = None  # address-space budget of a job's process (None: 80% of RAM)
    cors_origins: list[str] = Field(default_factory=list)  # CORS off by default
    # Webhooks (worker/runtime/webhooks.py). One signing secret per deployment: this, else a random one
    # made once in DATA_DIR/webhook.key (`photofield webhook-secret` prints it); receivers verify with it.
    webhook_secret: SecretStr | None = None
    allow_private_callbacks: bool = False  # let callback_url reach loopback, private, link-local hosts
    webhook_max_attempts: int = 5  # tries per terminal transition, then the delivery is failed
    webhook_backoff_seconds: float = 1.0  # wait after the first failed try; doubles after each one
    webhook_backoff_max_seconds: float = 300.0
    webhook_timeout_seconds: float = 10.0  # connect + answer, per try
    webhook_sweep_seconds: float = 1.0  # how often the API process sends due deliveries (0: never)
    limits: Limits = Field(default_factory=Limits)

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'photofield.db').resolve()}"

    @property
    def queue(self) -> str:
        return self.queue_url or f"sqlite:///{(self.data_dir / 'queue.db').resolve()}"

    def ensure_dirs(self) -> None:
        for sub in ("blobs", "scenes", "jobs", "uploads", "tmp"):
            (self.data_dir / sub).mkdir(parents=True, exist_ok=True)


@lru_cache
def get_settings() -> Settings:
    return Settings()
