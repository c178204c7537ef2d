"""The API's bodies: one model per component schema of api-spec/openapi.yaml, under the same name.

The routes declare these as their response models, so the OpenAPI document FastAPI generates says what the
contract says (tests/server/test_spec.py compares the two). A property the contract lists but does not require
is typed `... | MISSING`: absent from the JSON when the server has no value for it, never null unless the
contract allows null. Response objects are open, as the contract's are: keys the engine adds (to a warning,
an option) pass through. Times are the stored ISO-8601 strings, not re-formatted.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import MISSING, BaseModel, ConfigDict, Field
from typing_extensions import TypeAliasType

DateTime = Annotated[str, Field(json_schema_extra={"format": "date-time"})]
Number = int | float  # an int stays an int in the JSON (a float field would turn 1600 into 1600.0)
JobState = TypeAliasType("JobState", Literal["queued", "running", "succeeded", "failed", "canceled"])
Method = Literal["sfm", "gaussians", "nerf"]


class Body(BaseModel):
    """A response body (or a part of one)."""

    model_config = ConfigDict(extra="allow")


# ------------------------------------------------------------------------------------------------ requests

class SceneCreate(BaseModel):
    name: str = Field(default="", max_length=200)


TicketScope = TypeAliasType("TicketScope", Literal["stream", "events"])


class TicketCreate(BaseModel):
    scope: TicketScope


class UploadCreate(BaseModel):
    name: str = Field(max_length=255, min_length=1)
    size: int = Field(ge=1)
    part_size: int = Field(default=8 * 1024**2, ge=65536, le=64 * 1024**2)


class JobCreate(BaseModel):
    method: Method
    preset: str = "balanced"
    options: dict[str, Any] = Field(default_factory=dict)
    callback_url: str | None = Field(default=None, max_length=2048)


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
VideoPathKind = Literal["orbit", "spiral", "training", "keyframes"]


class VideoKeyframe(BaseModel):
    position: Vec3
    rotation: Annotated[list[float], Field(min_length=4, max_length=4)] | None = None
    look_at: Vec3 | None = None
    time: float | None = None


class VideoCreate(BaseModel):
    path: VideoPathKind = "orbit"
    keyframes: list[VideoKeyframe] = Field(default_factory=list, max_length=200)
    seconds: float = Field(default=4.0, ge=0.5, le=120)
    fps: int = Field(default=24, ge=1, le=60)
    width: int = Field(default=640, ge=64, le=1920, multiple_of=2)
    height: int = Field(default=360, ge=64, le=1920, multiple_of=2)
    fov_deg: float | None = Field(default=None, ge=10, le=120)


class ShareCreate(BaseModel):
    label: str = Field(default="", max_length=200)
    expires_in_seconds: int | None = Field(default=None, ge=60, le=31_536_000)


class ShareTicketCreate(BaseModel):
    scope: Literal["stream"]


class SigninExchange(BaseModel):
    code: str = Field(min_length=1, max_length=200)


# ------------------------------------------------------------------------------------------------- errors

class Problem(Body):
    """RFC 9457 problem document (server/problems.py writes it)."""

    type: str
    title: str
    status: int
    detail: str | MISSING = MISSING
    code: str
    hint: str | MISSING = MISSING
    errors: list[dict[str, Any]] | MISSING = MISSING


class Warning(Body):  # noqa: A001 - the contract's name
    code: str
    message: str
    hint: str | MISSING = MISSING
    severity: str | MISSING = MISSING
    details: dict[str, Any] | MISSING = MISSING


# --------------------------------------------------------------------------------------------- operations

class Health(Body):
    status: str
    checks: dict[str, str] | MISSING = MISSING


class InfoOwner(Body):
    id: str | MISSING = MISSING
    name: str | MISSING = MISSING
    role: str | MISSING = MISSING


class Info(Body):
    version: str
    owner: InfoOwner
    devices: list[str]
    queue_backend: str
    database: str
    methods: list[str] | MISSING = MISSING
    versions: dict[str, str] | MISSING = MISSING
    capacity: dict[str, Any] | MISSING = MISSING
    limits: dict[str, Any] | MISSING = MISSING


class Option(Body):
    name: str
    type: Literal["int", "float", "string", "bool", "choice"]
    default: Any | MISSING = MISSING
    min: Number | None | MISSING = MISSING
    max: Number | None | MISSING = MISSING
    choices: list[str] | None | MISSING = MISSING
    help: str | MISSING = MISSING


class PresetInfo(Body):
    name: str | MISSING = MISSING
    help: str | MISSING = MISSING
    typical: dict[str, Any] | MISSING = MISSING


class MethodOptions(Body):
    method: str
    presets: list[PresetInfo]
    options: list[Option]


class Options(Body):
    methods: list[MethodOptions]


class Worker(Body):
    id: str
    pool: str
    host: str | MISSING = MISSING
    pid: int | MISSING = MISSING
    device: str | MISSING = MISSING
    state: str
    current_job: str | None | MISSING = MISSING
    heartbeat_age_seconds: float


class WorkerList(Body):
    items: list[Worker]


class QueuePool(Body):
    queued: int | MISSING = MISSING
    running: int | MISSING = MISSING
    messages: int | MISSING = MISSING


class Queue(Body):
    backend: str | MISSING = MISSING
    pools: dict[str, QueuePool]


# ------------------------------------------------------------------------------------------ scenes, uploads

class Scene(Body):
    id: str
    name: str
    created_at: DateTime
    n_images: int
    bytes: int


class Image(Body):
    id: str
    name: str
    sha256: str
    width: int
    height: int
    bytes: int
    format: str | MISSING = MISSING


class SceneDetail(Scene):
    images: list[Image]
    warnings: list[Warning] | MISSING = MISSING


class SceneList(Body):
    items: list[Scene]
    total: int


class FileResult(Body):
    name: str
    accepted: bool
    code: str | None | MISSING = MISSING
    reason: str | None | MISSING = MISSING
    image: Image | None | MISSING = MISSING


class UploadResult(Body):
    files: list[FileResult]
    accepted: int
    rejected: int
    warnings: list[Warning]


class PosesResult(Body):
    frames: int
    matched: int
    unmatched: list[str]
    images_without_pose: list[str]


class UploadSession(Body):
    id: str
    scene_id: str
    name: str
    size: int
    part_size: int
    parts_total: int | MISSING = MISSING
    parts_received: list[int]
    bytes_received: int | MISSING = MISSING
    complete: bool


# ------------------------------------------------------------------------------------------ jobs, artifacts

class JobError(Body):
    code: str
    message: str
    hint: str | MISSING = MISSING
    details: dict[str, Any] | MISSING = MISSING


class Job(Body):
    id: str
    scene_id: str
    method: str
    preset: str
    options: dict[str, Any] | MISSING = MISSING
    state: JobState
    stage: str | None | MISSING = MISSING
    progress: float = Field(ge=0, le=1)
    eta_seconds: float | None | MISSING = MISSING
    attempts: int
    cancel_requested: bool | MISSING = MISSING
    worker_id: str | None | MISSING = MISSING
    created_at: DateTime
    started_at: DateTime | None | MISSING = MISSING
    finished_at: DateTime | None | MISSING = MISSING
    metrics: dict[str, Any] | MISSING = MISSING
    warnings: list[Warning] | MISSING = MISSING
    error: JobError | None | MISSING = MISSING
    callback_url: str | MISSING = MISSING


class JobList(Body):
    items: list[Job]
    total: int


class WebhookAttempt(Body):
    attempt: int
    at: DateTime
    status_code: int | None
    error: str | None
    duration_ms: Number


class WebhookDelivery(Body):
    id: str
    job_id: str
    event: Literal["job.succeeded", "job.failed", "job.canceled"]
    url: str
    status: Literal["pending", "succeeded", "failed"]
    attempts: list[WebhookAttempt]
    created_at: DateTime
    next_attempt_at: DateTime | None
    delivered_at: DateTime | None


class WebhookDeliveryList(Body):
    items: list[WebhookDelivery]


class Ticket(Body):
    ticket: str
    expires_at: DateTime
    job_id: str
    scope: TicketScope


class Artifact(Body):
    name: str
    bytes: int
    media_type: str
    kind: str | MISSING = Field(default=MISSING,
                                description="model | splat | mesh | onnx | cameras | points | report | render | video")


class ArtifactList(Body):
    items: list[Artifact]


# ------------------------------------------------------------------------------ view transform, continue


class CropBox(Body):
    min: Vec3
    max: Vec3


class ViewTransformIn(BaseModel):
    """input → aligned: aligned = scale · R(up) · input + translation (worker/frame.py); crop in aligned."""

    up: Vec3 | MISSING = Field(default=MISSING, description="the input-frame direction that becomes +Z "
                                                            "(default: the estimated one)")
    scale: float = Field(default=1.0, gt=0, le=1e6)
    translation: Vec3 | MISSING = MISSING
    crop: CropBox | None | MISSING = MISSING


class ViewTransform(Body):
    up: list[float]
    scale: float
    translation: list[float]
    crop: CropBox | None | MISSING = MISSING
    source: Literal["estimated", "user"]
    matrix: list[list[float]] = Field(description="the 4×4 similarity input → aligned, row-major")
    key: str = Field(description="the hash the aligned exports are cached under")
    estimate: dict[str, Any] | MISSING = Field(default=MISSING, description="how the estimated up was found")


class ContinueCreate(BaseModel):
    seconds: float = Field(default=60.0, ge=1, le=86_400, description="training seconds to add to where the job "
                                                                       "ended")
    max_gaussians: int | MISSING = Field(default=MISSING, ge=0, le=10_000_000,
                                         description="gaussians: the new ceiling (never below the model's count)")


# ------------------------------------------------------------------------------------------------- shares

class Share(Body):
    id: str
    job_id: str
    label: str
    prefix: str
    created_at: DateTime
    expires_at: DateTime | None
    revoked: bool
    expired: bool | MISSING = MISSING


class ShareCreated(Share):
    secret: str
    url: str
    embed_url: str


class ShareList(Body):
    items: list[Share]


class ShareEmbed(Body):
    html: str
    url: str
    width: int
    height: int


class SharedJob(Body):
    method: str
    preset: str
    state: JobState
    progress: float
    finished_at: DateTime | None | MISSING = MISSING
    label: str
    expires_at: DateTime | None | MISSING = MISSING
    metrics: dict[str, Any] | MISSING = MISSING
    artifacts: list[Artifact]
    video: str | None


class SigninToken(Body):
    token: str
    owner: str
    role: str
