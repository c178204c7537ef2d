"""The job store (SQLAlchemy 2): the source of truth for owners, scenes, jobs, events and workers."""

from worker.store.db import Database, utcnow
from worker.store.models import (
    Artifact,
    Base,
    Image,
    Job,
    JobEvent,
    Owner,
    Scene,
    Share,
    SigninCode,
    Token,
    Upload,
    WebhookDelivery,
    WorkerRow,
)

__all__ = ["Database", "utcnow", "Base", "Owner", "Token", "Scene", "Image", "Job", "JobEvent", "Artifact",
           "WorkerRow", "Upload", "WebhookDelivery", "Share", "SigninCode"]
