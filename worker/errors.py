"""Failure codes of DESIGN.md §5: every failure a user can meet has a code, a message and a hint."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# code -> default hint. Messages are specific to each failure and given where it is raised.
HINTS: dict[str, str] = {
    "UPLOAD_INVALID": "Upload JPEG, PNG, TIFF, EXR or HEIC images, a zip of them, or a video.",
    "UPLOAD_TOO_LARGE": "Split the upload, or downscale the images before uploading.",
    "DISK_FULL": "Free space on the server's data volume, or delete old scenes and jobs.",
    "TOO_FEW_IMAGES": "Take 20+ photos with about 60% overlap between neighbouring shots.",
    "SFM_NO_RECONSTRUCTION": "Photos must overlap: walk around the object taking a photo every 10-15 degrees.",
    "SFM_LOW_REGISTRATION": "Some photos could not be placed: add photos that bridge the gaps, or remove unrelated ones.",
    "SFM_MULTIPLE_COMPONENTS": "The photos form separate groups: add photos connecting them. The largest group was used.",
    "STATIC_BACKGROUND": "Upload masks that keep only the object, or move the camera around the object instead of "
                         "turning the object.",
    "SFM_INCONSISTENT": "The cameras found do not agree with the photos' pairwise geometry (often a textureless "
                        "or repetitive subject): add photos with more texture or overlap, or supply known poses.",
    "CAMERA_MODEL_UNSUPPORTED": "Use a perspective camera (no fisheye/360), or undistort the images first.",
    "POSES_INVALID": "Check the pose file: matrices must be finite, cameras distinct, and every image present.",
    "OUT_OF_MEMORY": "Use a smaller preset or a lower resolution.",
    "TRAINING_DIVERGED": "Retry with another seed or a lower learning rate; check the poses.",
    "TRAINING_STALLED": "Quality stopped improving early: check the poses and that the images show one static scene.",
    "MODEL_COLLAPSED": "Nothing survived training: the poses are likely wrong, or the object is too small in frame.",
    "LOW_QUALITY": "Held-out views are poorly reproduced: add photos, avoid blur, keep lighting constant.",
    "EXPORT_FAILED": "Retry the export; if it fails again, report the job id.",
    "WORKER_LOST": "The worker stopped answering; the job was retried on another worker.",
    "CANCELED": "The job was canceled on request.",
    "TIMEOUT": "The job ran past its time limit: use a smaller preset.",
    "SOURCE_MISSING": "The job a video was made from was deleted or never finished: make the video again.",
    "INTERNAL": "An unexpected error: report the job id.",
}

CODES = frozenset(HINTS)


@dataclass
class PipelineError(Exception):
    """A failure with a stable code. Raised by any stage; recorded on the job and in report.json."""

    code: str
    message: str
    hint: str | None = None
    details: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.code not in CODES:
            raise ValueError(f"unknown error code {self.code}")
        if self.hint is None:
            self.hint = HINTS[self.code]
        super().__init__(self.message)

    def to_dict(self) -> dict[str, Any]:
        return {"code": self.code, "message": self.message, "hint": self.hint, "details": self.details}


@dataclass
class Warning_:
    """A non-fatal finding; same codes as errors, with a severity."""

    code: str
    message: str
    hint: str | None = None
    severity: str = "warning"
    details: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.hint is None:
            self.hint = HINTS.get(self.code, "")

    def to_dict(self) -> dict[str, Any]:
        return {"code": self.code, "message": self.message, "hint": self.hint,
                "severity": self.severity, "details": self.details}


class Canceled(Exception):
    """Raised at a cooperative stop point when the job was canceled."""
