openapi: 3.1.0
info:
  title: Photofield API
  version: 1.0.0
  description: |
    Photos to 3D. Upload images to a scene, run jobs (Structure-from-Motion, Gaussian splatting, NeRF),
    follow them live, download artifacts and render views. All `/api/v1` endpoints need
    `Authorization: Bearer <token>` (tokens: `photofield token create NAME`). Errors are RFC 9457
    `application/problem+json` documents with a stable `code`. Another owner's ids answer 404.

    Bearer tokens never travel in URLs: `?access_token=` is refused on every route (401 `TOKEN_IN_URL`; a
    WebSocket is closed with 4401). Clients that cannot set headers (EventSource, WebSocket) trade the token
    for a ticket with `POST /api/v1/jobs/{job_id}/tickets` and pass `?ticket=`: good for that job only, for
    one read-only purpose (`scope`: `stream` or `events`), for 60 seconds (checked when the connection
    opens), and not after the token it was issued through is revoked. A ticket is not a token: it is
    refused everywhere else. Access logs show neither (`ticket=***`).

    Every response carries `Content-Security-Policy`, `X-Content-Type-Options: nosniff`,
    `Referrer-Policy: no-referrer` and `X-Frame-Options: DENY` (`frame-ancestors 'none'`), except the share
    pages under `/s/`, which any site may frame (`frame-ancestors *`).

    **Server-sent events** (`GET /api/v1/jobs/{job_id}/events`): each stored event is sent with `id:` (resume
    with `Last-Event-ID`), `event:` one of `state`, `stage`, `progress` (the current stage's own fraction),
    `warning`, `log`, `webhook` (one per delivery try, see below), and JSON `data:`. After each batch an `event: job` carries the full Job; `event: end`
    closes the stream once the job is finished.

    **Webhooks**: a job created with `callback_url` has the Job document POSTed to it (JSON) on each terminal
    transition (`succeeded`, `failed`, `canceled`; a retried job that ends again is delivered again). Headers:
    `Photofield-Event: job.<state>`, `Photofield-Delivery: <id>` (the same on every try of one delivery:
    delivery is at least once, dedupe on it), `Photofield-Attempt: <n>` and
    `Photofield-Signature: t=<unix seconds>,v1=<hex>` where hex is HMAC-SHA256 of `<t>.<body>` keyed with the
    deployment's signing secret (one per deployment: `PHOTOFIELD_WEBHOOK_SECRET`, else generated once into the
    data folder; `photofield webhook-secret` prints it). Check the signature over the raw body and reject old
    timestamps. A 2xx answer delivers; anything else, a redirect (none is followed) or no answer within the
    timeout (10 s) is retried after 1, 2, 4, 8 s: 5 tries in all (the defaults; the deployment may set
    others). Every try is listed by `GET /api/v1/jobs/{job_id}/deliveries`
    and sent as a `webhook` event (`delivery_id`, `event`, `attempt`, `outcome`: `delivered`, `retrying` or
    `failed`, `status_code`, `reason`, `duration_ms`, `next_attempt_at`). The URL must be http(s) and its host
    must resolve only to public addresses, checked at creation (else 422 `CALLBACK_URL_REFUSED`) and again
    before each try, which connects to the checked address; loopback, private, link-local and other
    non-public targets are allowed only where the deployment sets `PHOTOFIELD_ALLOW_PRIVATE_CALLBACKS`.

    **Share links** (`POST /api/v1/jobs/{job_id}/shares`, owner only): an unguessable secret (shown once,
    stored as its SHA-256) that opens `/s/{share}`, a read-only viewer of that one job, without signing in.
    A share reaches only that job's summary (`GET /s/{share}/api/job`), its public artifacts (`splat`,
    `mesh`, `cameras`, `render` and `video` kinds: never checkpoints, logs, reports, the SfM model or the
    ONNX field), single-frame renders, and the frame stream (`WS /s/{share}/api/stream?ticket=` with a
    ticket from `POST /s/{share}/api/tickets`). It is not a token: as a bearer token it answers 401 everywhere.
    Nothing under `/s/` lists, writes or names another job. A revoked or expired share answers 404 at once.
    `/s/` pages may be framed by any site (frame-ancestors *, no X-Frame-Options); `GET /s/{share}/embed`
    returns the iframe snippet. Access logs show share secrets as `pfs_***`.

    **First start**: while no owner exists, `photofield serve` prints a sign-in link `/signin?code=…`. The code
    is good once, for 10 minutes, and is not a token: the page trades it with `POST /api/v1/auth/exchange` for a
    bearer token of a new operator owner, kept in the page's storage.

    **Live frames** (`WS /api/v1/jobs/{job_id}/stream`, authenticated by the Authorization header or
    `?ticket=` with a `stream` ticket for the job, else closed with 4401; 4404 for a job the caller may not
    see; not expressible in OpenAPI): the client
    sends JSON `{"pose": [16 numbers, camera-to-world row-major, OpenCV axes, the normalised frame of the job's
    cameras.json], "w": int, "h": int, "fov": degrees, "seq": int, "moving": bool}`; only the newest request
    is rendered (stale ones are dropped). Each answer is a text message `{"seq", "w", "h", "render_ms"}`
    followed by a binary JPEG, or a text `{"seq", "error", "code"}`. When training writes a new checkpoint
    the last view is re-rendered unasked (same `seq`). While `moving` is true the server may lower the
    resolution to keep up.
servers:
  - url: /
security:
  - bearer: []
tags:
  - name: scenes
  - name: uploads
  - name: jobs
  - name: artifacts
  - name: videos
  - name: operations
  - name: shares
  - name: auth
paths:
  /healthz:
    get:
      tags: [operations]
      summary: Liveness
      operationId: healthz
      security: []
      responses:
        "200": {description: Alive, content: {application/json: {schema: {$ref: "#/components/schemas/Health"}}}}
  /readyz:
    get:
      tags: [operations]
      summary: Readiness (database and queue reachable)
      operationId: readyz
      security: []
      responses:
        "200": {description: Ready, content: {application/json: {schema: {$ref: "#/components/schemas/Health"}}}}
        "503": {$ref: "#/components/responses/Problem"}
  /metrics:
    get:
      tags: [operations]
      summary: Prometheus metrics
      operationId: metrics
      security: []
      responses:
        "200": {description: Prometheus text format, content: {text/plain: {schema: {type: string}}}}
  /api/v1/info:
    get:
      tags: [operations]
      summary: Versions, devices, capacity, the caller's identity
      operationId: getInfo
      responses:
        "200": {description: Info, content: {application/json: {schema: {$ref: "#/components/schemas/Info"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
  /api/v1/options:
    get:
      tags: [operations]
      summary: Every job option per method, with type, default, range and help (clients render forms from it)
      operationId: getOptions
      responses:
        "200": {description: Options, content: {application/json: {schema: {$ref: "#/components/schemas/Options"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
  /api/v1/workers:
    get:
      tags: [operations]
      summary: Workers with pool, device, current job and heartbeat age (operators only)
      operationId: listWorkers
      responses:
        "200": {description: Workers, content: {application/json: {schema: {$ref: "#/components/schemas/WorkerList"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
  /api/v1/queue:
    get:
      tags: [operations]
      summary: Queue depth per pool (operators only)
      operationId: getQueue
      responses:
        "200": {description: Queue, content: {application/json: {schema: {$ref: "#/components/schemas/Queue"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
  /api/v1/scenes:
    post:
      tags: [scenes]
      summary: Create a scene
      operationId: createScene
      requestBody:
        required: false
        content: {application/json: {schema: {$ref: "#/components/schemas/SceneCreate"}}}
      responses:
        "201": {description: Created, content: {application/json: {schema: {$ref: "#/components/schemas/Scene"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
    get:
      tags: [scenes]
      summary: List the caller's scenes, newest first
      operationId: listScenes
      parameters:
        - {name: limit, in: query, schema: {type: integer, minimum: 1, maximum: 500, default: 100}}
        - {name: offset, in: query, schema: {type: integer, minimum: 0, maximum: 1000000000, default: 0}}
      responses:
        "200": {description: Scenes, content: {application/json: {schema: {$ref: "#/components/schemas/SceneList"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/scenes/{scene_id}:
    parameters: [{$ref: "#/components/parameters/SceneId"}]
    get:
      tags: [scenes]
      summary: A scene with its images
      operationId: getScene
      responses:
        "200": {description: Scene, content: {application/json: {schema: {$ref: "#/components/schemas/SceneDetail"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
    delete:
      tags: [scenes]
      summary: Delete a scene, its images and its jobs (running jobs are canceled first)
      operationId: deleteScene
      responses:
        "204": {description: Deleted}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/scenes/{scene_id}/images:
    parameters: [{$ref: "#/components/parameters/SceneId"}]
    post:
      tags: [uploads]
      summary: Upload images (many files per request, field `files`; a zip is expanded, a video is sampled into frames)
      description: Each file is content-sniffed and decoded; the answer says per file whether it was accepted and why not.
      operationId: uploadImages
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [files]
              properties:
                files: {type: array, items: {type: string, format: binary}}
      responses:
        "200": {description: Per-file results, content: {application/json: {schema: {$ref: "#/components/schemas/UploadResult"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "507": {$ref: "#/components/responses/Problem"}
  /api/v1/scenes/{scene_id}/poses:
    parameters: [{$ref: "#/components/parameters/SceneId"}]
    post:
      tags: [uploads]
      summary: Known cameras (NeRF / Instant-NGP transforms document); jobs on the scene then skip SfM
      description: Frames are matched to the scene's images by file name stem. Matrices must be finite 4x4 camera-to-world (OpenGL axes).
      operationId: uploadPoses
      requestBody:
        required: true
        content: {application/json: {schema: {type: object, required: [frames], additionalProperties: true, properties: {frames: {type: array, items: {type: object}}}}}}
      responses:
        "200": {description: Matching result, content: {application/json: {schema: {$ref: "#/components/schemas/PosesResult"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/scenes/{scene_id}/uploads:
    parameters: [{$ref: "#/components/parameters/SceneId"}]
    post:
      tags: [uploads]
      summary: Start a chunked, resumable upload of one large file (init → parts → commit)
      operationId: createUpload
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/UploadCreate"}}}
      responses:
        "201": {description: Upload session, content: {application/json: {schema: {$ref: "#/components/schemas/UploadSession"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "507": {$ref: "#/components/responses/Problem"}
  /api/v1/uploads/{upload_id}:
    parameters: [{$ref: "#/components/parameters/UploadId"}]
    get:
      tags: [uploads]
      summary: Which parts have arrived (to resume)
      operationId: getUpload
      responses:
        "200": {description: Upload session, content: {application/json: {schema: {$ref: "#/components/schemas/UploadSession"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/uploads/{upload_id}/parts/{part}:
    parameters:
      - {$ref: "#/components/parameters/UploadId"}
      - {name: part, in: path, required: true, schema: {type: integer, minimum: 0, maximum: 100000}}
    put:
      tags: [uploads]
      summary: Send one part (raw bytes); re-sending a part replaces it
      operationId: putUploadPart
      requestBody:
        required: true
        content: {application/octet-stream: {schema: {type: string, format: binary}}}
      responses:
        "200": {description: Upload session, content: {application/json: {schema: {$ref: "#/components/schemas/UploadSession"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "507": {$ref: "#/components/responses/Problem"}
  /api/v1/uploads/{upload_id}/commit:
    parameters: [{$ref: "#/components/parameters/UploadId"}]
    post:
      tags: [uploads]
      summary: Assemble the parts and ingest the file as if uploaded in one request
      operationId: commitUpload
      responses:
        "200": {description: Per-file results, content: {application/json: {schema: {$ref: "#/components/schemas/UploadResult"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/scenes/{scene_id}/jobs:
    parameters: [{$ref: "#/components/parameters/SceneId"}]
    post:
      tags: [jobs]
      summary: Start a job on the scene
      operationId: createJob
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/JobCreate"}}}
      responses:
        "201": {description: Queued, content: {application/json: {schema: {$ref: "#/components/schemas/Job"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs:
    get:
      tags: [jobs]
      summary: List the caller's jobs (operators see all), newest first
      operationId: listJobs
      parameters:
        - {name: scene_id, in: query, schema: {type: string}}
        - {name: state, in: query, schema: {$ref: "#/components/schemas/JobState"}}
        - {name: limit, in: query, schema: {type: integer, minimum: 1, maximum: 500, default: 100}}
        - {name: offset, in: query, schema: {type: integer, minimum: 0, maximum: 1000000000, default: 0}}
      responses:
        "200": {description: Jobs, content: {application/json: {schema: {$ref: "#/components/schemas/JobList"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    get:
      tags: [jobs]
      summary: A job's state, stage, progress, ETA, metrics and error
      operationId: getJob
      responses:
        "200": {description: Job, content: {application/json: {schema: {$ref: "#/components/schemas/Job"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
    delete:
      tags: [jobs]
      summary: Delete a finished job and its artifacts
      operationId: deleteJob
      responses:
        "204": {description: Deleted}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/cancel:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    post:
      tags: [jobs]
      summary: Request cancellation (cooperative stop, then SIGTERM, then SIGKILL)
      operationId: cancelJob
      responses:
        "200": {description: Job, content: {application/json: {schema: {$ref: "#/components/schemas/Job"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/retry:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    post:
      tags: [jobs]
      summary: Re-queue a failed or canceled job (resumes from its last checkpoint)
      operationId: retryJob
      responses:
        "200": {description: Job, content: {application/json: {schema: {$ref: "#/components/schemas/Job"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/continue:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    post:
      tags: [jobs]
      summary: "Train longer: a new job on the same scene that resumes from this finished job's model"
      description: >-
        The job must have succeeded and kept its final checkpoint (gaussians and nerf). The new job has the
        same method, preset and options, trains `seconds` more (its step count goes on from where this one
        ended) and, for gaussians, may grow to `max_gaussians`. 409 when the job has not succeeded or has no
        checkpoint; 422 for a method that cannot continue.
      operationId: continueJob
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/ContinueCreate"}}}
      responses:
        "201": {description: The new job, content: {application/json: {schema: {$ref: "#/components/schemas/Job"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/transform:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    get:
      tags: [artifacts]
      summary: The job's view transform (crop, up, scale) that its exports are written in
      description: >-
        Until one is saved, the estimated one (`source: estimated`): the cameras' mean up refined by a ground
        plane, no crop, scale 1. 409 while the job has no scene yet.
      operationId: getTransform
      responses:
        "200": {description: The view transform, content: {application/json: {schema: {$ref: "#/components/schemas/ViewTransform"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
    put:
      tags: [artifacts]
      summary: Save the job's view transform; every export (splat.ply, scene.splat, scene.spz, meshes, cameras.json) follows it
      description: >-
        The originals are never rewritten: the aligned exports are made on demand from them and cached per
        transform. 422 (problem+json) for a zero or non-finite up, a scale outside (0, 1e6], or a crop box
        whose min is not below its max on every axis.
      operationId: putTransform
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/ViewTransformIn"}}}
      responses:
        "200": {description: The saved transform, content: {application/json: {schema: {$ref: "#/components/schemas/ViewTransform"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/videos:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    post:
      tags: [videos]
      summary: Render a fly-through video of a finished gaussians or nerf job (a video job on the queue)
      description: |
        Queues a job of method `video` whose options name this job (`source_job_id`) and the video. Follow it
        like any job (GET /jobs/{id}, its events, cancel); when it succeeds its artifact `video.mp4` is an
        H.264 MP4 of `round(seconds × fps)` frames of `width`×`height`. 409 `NOT_RENDERABLE` for an sfm (or
        video) job, 409 `JOB_NOT_FINISHED` until the job has succeeded; 422 for a path out of range
        (more than 3600 frames, a `keyframes` path with fewer than two keyframes).
      operationId: createVideo
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/VideoCreate"}}}
      responses:
        "201": {description: Queued, content: {application/json: {schema: {$ref: "#/components/schemas/Job"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
    get:
      tags: [videos]
      summary: The video jobs made from this job, newest first
      operationId: listVideos
      responses:
        "200": {description: Video jobs, content: {application/json: {schema: {$ref: "#/components/schemas/JobList"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/deliveries:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    get:
      tags: [jobs]
      summary: The job's webhook deliveries (one per terminal transition, oldest first) with every try
      operationId: listDeliveries
      responses:
        "200": {description: Deliveries, content: {application/json: {schema: {$ref: "#/components/schemas/WebhookDeliveryList"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/tickets:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    post:
      tags: [jobs]
      summary: A 60-second read-only ticket for the job's stream or events, to use as ?ticket= instead of a token
      description: |
        Authenticated by the Authorization header only. The ticket is bound to this job, its scope, the caller
        and the token it was issued through; pass it as `?ticket=` to `WS /api/v1/jobs/{job_id}/stream`
        (scope `stream`) or `GET /api/v1/jobs/{job_id}/events` (scope `events`). Get a new one for each
        connection: it is checked when a connection opens.
      operationId: createTicket
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/TicketCreate"}}}
      responses:
        "201": {description: Ticket, content: {application/json: {schema: {$ref: "#/components/schemas/Ticket"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/events:
    parameters:
      - {$ref: "#/components/parameters/JobId"}
      - {name: Last-Event-ID, in: header, schema: {type: string}}
      - {name: ticket, in: query, description: "An `events` ticket for this job (POST /api/v1/jobs/{job_id}/tickets), for clients that cannot send the Authorization header", schema: {type: string}}
    get:
      tags: [jobs]
      summary: Server-sent events of the job (state, stage, progress, warning, log); resumes after Last-Event-ID
      operationId: jobEvents
      responses:
        "200": {description: SSE stream, content: {text/event-stream: {schema: {type: string}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/log:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    get:
      tags: [jobs]
      summary: The job's log as text
      operationId: jobLog
      responses:
        "200": {description: Log, content: {text/plain: {schema: {type: string}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/artifacts:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    get:
      tags: [artifacts]
      summary: The job's downloadable files
      operationId: listArtifacts
      responses:
        "200": {description: Artifacts, content: {application/json: {schema: {$ref: "#/components/schemas/ArtifactList"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/artifacts/{name}:
    parameters:
      - {$ref: "#/components/parameters/JobId"}
      - {name: name, in: path, required: true, schema: {type: string}}
    get:
      tags: [artifacts]
      summary: Download one artifact (Range requests supported)
      description: >-
        splat.ply, scene.splat, scene.spz, mesh.glb, mesh.ply, mesh.obj and cameras.json come in the aligned
        frame of the job's view transform (GET /jobs/{id}/transform: cropped, +Z up, scaled) unless
        `frame=original` asks for the file as the job wrote it, in the input frame; other artifacts have one
        frame. The listing's `bytes` is the original's size.
      operationId: getArtifact
      parameters:
        - {name: frame, in: query, schema: {type: string, enum: [aligned, original], default: aligned}}
      responses:
        "200": {description: The file, content: {application/octet-stream: {schema: {type: string, format: binary}}}}
        "206": {description: Partial content, content: {application/octet-stream: {schema: {type: string, format: binary}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "416": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/render:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    get:
      tags: [artifacts]
      summary: Render one view of the job's latest checkpoint as JPEG
      operationId: renderView
      parameters:
        - {name: pose, in: query, required: true, description: "16 comma-separated numbers, camera-to-world row-major, OpenCV axes, in the scene's normalised frame; or 'train:N' for the N-th camera", schema: {type: string}}
        - {name: w, in: query, schema: {type: integer, minimum: 16, maximum: 1920, default: 320}}
        - {name: h, in: query, schema: {type: integer, minimum: 16, maximum: 1920, default: 240}}
        - {name: fov, in: query, schema: {type: number, minimum: 5, maximum: 150, default: 50}, description: "vertical field of view, degrees"}
      responses:
        "200": {description: JPEG frame, content: {image/jpeg: {schema: {type: string, format: binary}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /api/v1/auth/exchange:
    post:
      tags: [auth]
      summary: Trade a one-time sign-in code (printed by `photofield serve` on first start) for a bearer token
      description: The code is good once, for 10 minutes; a used, expired or unknown code answers 401.
      operationId: exchangeSigninCode
      security: []
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/SigninExchange"}}}
      responses:
        "200": {description: A new bearer token, content: {application/json: {schema: {$ref: "#/components/schemas/SigninToken"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/shares:
    parameters: [{$ref: "#/components/parameters/JobId"}]
    post:
      tags: [shares]
      summary: Make a read-only share link to the job's viewer (the secret is shown once)
      operationId: createShare
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/ShareCreate"}}}
      responses:
        "201": {description: The share with its secret and links, content: {application/json: {schema: {$ref: "#/components/schemas/ShareCreated"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
    get:
      tags: [shares]
      summary: The job's share links (never their secrets), newest first
      operationId: listShares
      responses:
        "200": {description: Shares, content: {application/json: {schema: {$ref: "#/components/schemas/ShareList"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
  /api/v1/jobs/{job_id}/shares/{share_id}:
    parameters:
      - {$ref: "#/components/parameters/JobId"}
      - {name: share_id, in: path, required: true, schema: {type: string}}
    delete:
      tags: [shares]
      summary: Revoke a share link (it answers 404 from now on)
      operationId: revokeShare
      responses:
        "204": {description: Revoked}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
  /s/{share}:
    parameters: [{$ref: "#/components/parameters/ShareSecret"}]
    get:
      tags: [shares]
      summary: The read-only viewer page of a shared job (the web client in share mode); frameable
      operationId: sharePage
      security: []
      responses:
        "200": {description: HTML page, content: {text/html: {schema: {type: string}}}}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /s/{share}/embed:
    parameters: [{$ref: "#/components/parameters/ShareSecret"}]
    get:
      tags: [shares]
      summary: An iframe snippet that embeds the shared viewer
      operationId: shareEmbed
      security: []
      parameters:
        - {name: width, in: query, schema: {type: integer, minimum: 100, maximum: 4096, default: 800}}
        - {name: height, in: query, schema: {type: integer, minimum: 100, maximum: 4096, default: 600}}
      responses:
        "200": {description: The snippet, content: {application/json: {schema: {$ref: "#/components/schemas/ShareEmbed"}}}}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /s/{share}/api/job:
    parameters: [{$ref: "#/components/parameters/ShareSecret"}]
    get:
      tags: [shares]
      summary: What the shared viewer shows of the job, with its public artifacts
      operationId: sharedJob
      security: []
      responses:
        "200": {description: The shared job, content: {application/json: {schema: {$ref: "#/components/schemas/SharedJob"}}}}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /s/{share}/api/artifacts/{name}:
    parameters:
      - {$ref: "#/components/parameters/ShareSecret"}
      - {name: name, in: path, required: true, schema: {type: string}}
    get:
      tags: [shares]
      summary: Download one public artifact of the shared job (Range requests supported)
      operationId: sharedArtifact
      security: []
      responses:
        "200": {description: The file, content: {application/octet-stream: {schema: {type: string, format: binary}}}}
        "206": {description: Partial content, content: {application/octet-stream: {schema: {type: string, format: binary}}}}
        "404": {$ref: "#/components/responses/Problem"}
        "416": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /s/{share}/api/render:
    parameters: [{$ref: "#/components/parameters/ShareSecret"}]
    get:
      tags: [shares]
      summary: Render one view of the shared job as JPEG (as GET /api/v1/jobs/{job_id}/render)
      operationId: sharedRender
      security: []
      parameters:
        - {name: pose, in: query, required: true, schema: {type: string}}
        - {name: w, in: query, schema: {type: integer, minimum: 16, maximum: 1920, default: 320}}
        - {name: h, in: query, schema: {type: integer, minimum: 16, maximum: 1920, default: 240}}
        - {name: fov, in: query, schema: {type: number, minimum: 5, maximum: 150, default: 50}}
      responses:
        "200": {description: JPEG frame, content: {image/jpeg: {schema: {type: string, format: binary}}}}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /s/{share}/api/tickets:
    parameters: [{$ref: "#/components/parameters/ShareSecret"}]
    post:
      tags: [shares]
      summary: A 60-second `stream` ticket for WS /s/{share}/api/stream, bound to the share
      description: The ticket stops opening streams once the share is revoked or expires. Scope `stream` only.
      operationId: createShareTicket
      security: []
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/ShareTicketCreate"}}}
      responses:
        "201": {description: Ticket, content: {application/json: {schema: {$ref: "#/components/schemas/Ticket"}}}}
        "404": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
components:
  securitySchemes:
    bearer: {type: http, scheme: bearer}
  parameters:
    SceneId: {name: scene_id, in: path, required: true, schema: {type: string}}
    JobId: {name: job_id, in: path, required: true, schema: {type: string}}
    UploadId: {name: upload_id, in: path, required: true, schema: {type: string}}
    ShareSecret: {name: share, in: path, required: true, description: "the share's secret (pfs_…)", schema: {type: string}}
  responses:
    Problem:
      description: An error (RFC 9457)
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
  schemas:
    Problem:
      type: object
      required: [type, title, status, code]
      properties:
        type: {type: string}
        title: {type: string}
        status: {type: integer}
        detail: {type: string}
        code: {type: string, description: "stable machine code, e.g. UNAUTHORIZED, NOT_FOUND, UPLOAD_INVALID, DISK_FULL"}
        hint: {type: string}
        errors: {type: array, items: {type: object}}
    Health:
      type: object
      required: [status]
      properties:
        status: {type: string}
        checks: {type: object, additionalProperties: {type: string}}
    Info:
      type: object
      required: [version, owner, devices, queue_backend, database]
      properties:
        version: {type: string}
        owner: {type: object, properties: {id: {type: string}, name: {type: string}, role: {type: string}}}
        devices: {type: array, items: {type: string}}
        queue_backend: {type: string}
        database: {type: string}
        methods: {type: array, items: {type: string}}
        versions: {type: object, additionalProperties: {type: string}}
        capacity: {type: object, additionalProperties: true}
        limits: {type: object, additionalProperties: true}
    Option:
      type: object
      required: [name, type]
      properties:
        name: {type: string}
        type: {type: string, enum: [int, float, string, bool, choice]}
        default: {}
        min: {type: [number, "null"]}
        max: {type: [number, "null"]}
        choices: {type: [array, "null"], items: {type: string}}
        help: {type: string}
    MethodOptions:
      type: object
      required: [method, presets, options]
      properties:
        method: {type: string}
        presets: {type: array, items: {type: object, properties: {name: {type: string}, help: {type: string}, typical: {type: object, additionalProperties: true}}}}
        options: {type: array, items: {$ref: "#/components/schemas/Option"}}
    Options:
      type: object
      required: [methods]
      properties:
        methods: {type: array, items: {$ref: "#/components/schemas/MethodOptions"}}
    SceneCreate:
      type: object
      properties:
        name: {type: string, maxLength: 200}
    Scene:
      type: object
      required: [id, name, created_at, n_images, bytes]
      properties:
        id: {type: string}
        name: {type: string}
        created_at: {type: string, format: date-time}
        n_images: {type: integer}
        bytes: {type: integer}
    SceneDetail:
      allOf:
        - $ref: "#/components/schemas/Scene"
        - type: object
          required: [images]
          properties:
            images: {type: array, items: {$ref: "#/components/schemas/Image"}}
            warnings: {type: array, items: {$ref: "#/components/schemas/Warning"}}
    SceneList:
      type: object
      required: [items, total]
      properties:
        items: {type: array, items: {$ref: "#/components/schemas/Scene"}}
        total: {type: integer}
    Image:
      type: object
      required: [id, name, sha256, width, height, bytes]
      properties:
        id: {type: string}
        name: {type: string}
        sha256: {type: string}
        width: {type: integer}
        height: {type: integer}
        bytes: {type: integer}
        format: {type: string}
    FileResult:
      type: object
      required: [name, accepted]
      properties:
        name: {type: string}
        accepted: {type: boolean}
        code: {type: [string, "null"]}
        reason: {type: [string, "null"]}
        image: {oneOf: [{$ref: "#/components/schemas/Image"}, {type: "null"}]}
    Warning:
      type: object
      required: [code, message]
      properties:
        code: {type: string}
        message: {type: string}
        hint: {type: string}
        severity: {type: string}
        details: {type: object, additionalProperties: true}
    UploadResult:
      type: object
      required: [files, accepted, rejected, warnings]
      properties:
        files: {type: array, items: {$ref: "#/components/schemas/FileResult"}}
        accepted: {type: integer}
        rejected: {type: integer}
        warnings: {type: array, items: {$ref: "#/components/schemas/Warning"}}
    PosesResult:
      type: object
      required: [frames, matched, unmatched, images_without_pose]
      properties:
        frames: {type: integer}
        matched: {type: integer}
        unmatched: {type: array, items: {type: string}}
        images_without_pose: {type: array, items: {type: string}}
    UploadCreate:
      type: object
      required: [name, size]
      properties:
        name: {type: string, minLength: 1, maxLength: 255}
        size: {type: integer, minimum: 1}
        part_size: {type: integer, minimum: 65536, maximum: 67108864}
    UploadSession:
      type: object
      required: [id, scene_id, name, size, part_size, parts_received, complete]
      properties:
        id: {type: string}
        scene_id: {type: string}
        name: {type: string}
        size: {type: integer}
        part_size: {type: integer}
        parts_total: {type: integer}
        parts_received: {type: array, items: {type: integer}}
        bytes_received: {type: integer}
        complete: {type: boolean}
    JobState: {type: string, enum: [queued, running, succeeded, failed, canceled]}
    JobCreate:
      type: object
      required: [method]
      properties:
        method: {type: string, enum: [sfm, gaussians, nerf]}
        preset: {type: string, default: balanced}
        options: {type: object, additionalProperties: true}
        callback_url: {type: string, format: uri, maxLength: 2048, description: "POSTed the Job document on each terminal state (see Webhooks); 422 CALLBACK_URL_REFUSED unless http(s) to a public host"}
    VideoKeyframe:
      type: object
      required: [position]
      description: "A pose in the scene's normalised frame (the render API's): where the camera is, and its rotation or a point it looks at"
      properties:
        position: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
        rotation: {type: array, items: {type: number}, minItems: 4, maxItems: 4, description: "unit quaternion [w, x, y, z] of the camera-to-world rotation (OpenCV axes)"}
        look_at: {type: array, items: {type: number}, minItems: 3, maxItems: 3, description: "used when rotation is absent; the image's up follows the cameras' mean up"}
        time: {type: number, description: "when the path passes the keyframe (any unit, increasing; only ratios count); absent on every keyframe: evenly spaced"}
    VideoCreate:
      type: object
      properties:
        path: {type: string, enum: [orbit, spiral, training, keyframes], default: orbit, description: "orbit: a circle around the point the cameras look at, at their mean height and distance; spiral: two turns rising and falling; training: a Catmull-Rom spline through the training cameras in capture (name) order; keyframes: the spline through `keyframes`, rotations slerped"}
        keyframes: {type: array, items: {$ref: "#/components/schemas/VideoKeyframe"}, maxItems: 200}
        seconds: {type: number, minimum: 0.5, maximum: 120, default: 4}
        fps: {type: integer, minimum: 1, maximum: 60, default: 24}
        width: {type: integer, minimum: 64, maximum: 1920, multipleOf: 2, default: 640}
        height: {type: integer, minimum: 64, maximum: 1920, multipleOf: 2, default: 360}
        fov_deg: {type: [number, "null"], minimum: 10, maximum: 120, description: "vertical field of view; absent or null: the training cameras' mean"}
    JobError:
      type: object
      required: [code, message]
      properties:
        code: {type: string}
        message: {type: string}
        hint: {type: string}
        details: {type: object, additionalProperties: true}
    Job:
      type: object
      required: [id, scene_id, method, preset, state, progress, attempts, created_at]
      properties:
        id: {type: string}
        scene_id: {type: string}
        method: {type: string}
        preset: {type: string}
        options: {type: object, additionalProperties: true}
        state: {$ref: "#/components/schemas/JobState"}
        stage: {type: [string, "null"]}
        progress: {type: number, minimum: 0, maximum: 1}
        eta_seconds: {type: [number, "null"]}
        attempts: {type: integer}
        cancel_requested: {type: boolean}
        worker_id: {type: [string, "null"]}
        created_at: {type: string, format: date-time}
        started_at: {type: [string, "null"], format: date-time}
        finished_at: {type: [string, "null"], format: date-time}
        metrics: {type: object, additionalProperties: true}
        warnings: {type: array, items: {$ref: "#/components/schemas/Warning"}}
        error: {oneOf: [{$ref: "#/components/schemas/JobError"}, {type: "null"}]}
        callback_url: {type: string, format: uri, description: "where terminal states are POSTed; absent when none"}
    JobList:
      type: object
      required: [items, total]
      properties:
        items: {type: array, items: {$ref: "#/components/schemas/Job"}}
        total: {type: integer}
    WebhookAttempt:
      type: object
      required: [attempt, at, status_code, error, duration_ms]
      properties:
        attempt: {type: integer, minimum: 1}
        at: {type: string, format: date-time}
        status_code: {type: [integer, "null"], description: "the receiver's answer; null when none came"}
        error: {type: [string, "null"], description: "why the try failed; null when it delivered"}
        duration_ms: {type: number}
    WebhookDelivery:
      type: object
      required: [id, job_id, event, url, status, attempts, created_at, next_attempt_at, delivered_at]
      properties:
        id: {type: string, description: "sent as Photofield-Delivery on every try"}
        job_id: {type: string}
        event: {type: string, enum: [job.succeeded, job.failed, job.canceled]}
        url: {type: string}
        status: {type: string, enum: [pending, succeeded, failed], description: "failed: every try was used"}
        attempts: {type: array, items: {$ref: "#/components/schemas/WebhookAttempt"}}
        created_at: {type: string, format: date-time}
        next_attempt_at: {type: [string, "null"], format: date-time}
        delivered_at: {type: [string, "null"], format: date-time}
    WebhookDeliveryList:
      type: object
      required: [items]
      properties:
        items: {type: array, items: {$ref: "#/components/schemas/WebhookDelivery"}}
    TicketScope: {type: string, enum: [stream, events], description: "stream: WS /jobs/{job_id}/stream; events: GET /jobs/{job_id}/events"}
    TicketCreate:
      type: object
      required: [scope]
      properties:
        scope: {$ref: "#/components/schemas/TicketScope"}
    Ticket:
      type: object
      required: [ticket, expires_at, job_id, scope]
      properties:
        ticket: {type: string, description: "opaque; pass it as ?ticket= (it is not a bearer token)"}
        expires_at: {type: string, format: date-time}
        job_id: {type: string}
        scope: {$ref: "#/components/schemas/TicketScope"}
    ContinueCreate:
      type: object
      properties:
        seconds: {type: number, minimum: 1, maximum: 86400, default: 60, description: "training seconds to add to where the job ended"}
        max_gaussians: {type: integer, minimum: 0, maximum: 10000000, description: "gaussians: the new ceiling (never below the model's count)"}
    CropBox:
      type: object
      required: [min, max]
      properties:
        min: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
        max: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
    ViewTransformIn:
      type: object
      description: "input → aligned: aligned = scale · R(up) · input + translation, where R(up) is the smallest rotation taking `up` (input frame) to +Z; the crop box is in the aligned frame"
      properties:
        up: {type: array, items: {type: number}, minItems: 3, maxItems: 3, description: "the input-frame direction that becomes +Z (default: the estimated one)"}
        scale: {type: number, exclusiveMinimum: 0, maximum: 1000000, default: 1}
        translation: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
        crop: {oneOf: [{$ref: "#/components/schemas/CropBox"}, {type: "null"}]}
    ViewTransform:
      type: object
      required: [up, scale, translation, source, matrix, key]
      properties:
        up: {type: array, items: {type: number}}
        scale: {type: number}
        translation: {type: array, items: {type: number}}
        crop: {oneOf: [{$ref: "#/components/schemas/CropBox"}, {type: "null"}]}
        source: {type: string, enum: [estimated, user]}
        matrix: {type: array, items: {type: array, items: {type: number}}, description: "the 4×4 similarity input → aligned, row-major"}
        key: {type: string, description: "the hash the aligned exports are cached under"}
        estimate: {type: object, additionalProperties: true, description: "how the estimated up was found"}
    Artifact:
      type: object
      required: [name, bytes, media_type]
      properties:
        name: {type: string}
        bytes: {type: integer}
        media_type: {type: string}
        kind: {type: string, description: "model | splat | mesh | onnx | cameras | points | report | render | video"}
    ArtifactList:
      type: object
      required: [items]
      properties:
        items: {type: array, items: {$ref: "#/components/schemas/Artifact"}}
    ShareCreate:
      type: object
      properties:
        label: {type: string, maxLength: 200}
        expires_in_seconds: {type: [integer, "null"], minimum: 60, maximum: 31536000, description: "none: until revoked"}
    Share:
      type: object
      required: [id, job_id, label, prefix, created_at, expires_at, revoked]
      properties:
        id: {type: string}
        job_id: {type: string}
        label: {type: string}
        prefix: {type: string, description: "the secret's first characters, to tell shares apart"}
        created_at: {type: string, format: date-time}
        expires_at: {type: [string, "null"], format: date-time}
        revoked: {type: boolean}
        expired: {type: boolean}
    ShareCreated:
      allOf:
        - $ref: "#/components/schemas/Share"
        - type: object
          required: [secret, url, embed_url]
          properties:
            secret: {type: string, description: "shown once; only its SHA-256 is kept"}
            url: {type: string, description: "the viewer page, /s/{secret}"}
            embed_url: {type: string, description: "GET it for the iframe snippet"}
    ShareList:
      type: object
      required: [items]
      properties:
        items: {type: array, items: {$ref: "#/components/schemas/Share"}}
    ShareTicketCreate:
      type: object
      required: [scope]
      properties:
        scope: {type: string, enum: [stream], description: "a share opens its job's frame stream only"}
    ShareEmbed:
      type: object
      required: [html, url, width, height]
      properties:
        html: {type: string, description: "<iframe src=… width=… height=…>"}
        url: {type: string}
        width: {type: integer}
        height: {type: integer}
    SharedJob:
      type: object
      required: [method, preset, state, progress, label, artifacts, video]
      properties:
        method: {type: string}
        preset: {type: string}
        state: {$ref: "#/components/schemas/JobState"}
        progress: {type: number}
        finished_at: {type: [string, "null"], format: date-time}
        label: {type: string}
        expires_at: {type: [string, "null"], format: date-time}
        metrics: {type: object, additionalProperties: true, description: "psnr, ssim, n_gaussians where known"}
        artifacts: {type: array, items: {$ref: "#/components/schemas/Artifact"}}
        video: {type: [string, "null"], description: "the name of the job's video artifact, if it has one"}
    SigninExchange:
      type: object
      required: [code]
      properties:
        code: {type: string, minLength: 1, maxLength: 200}
    SigninToken:
      type: object
      required: [token, owner, role]
      properties:
        token: {type: string, description: "a bearer token (pf_…); keep it secret"}
        owner: {type: string}
        role: {type: string}
    Worker:
      type: object
      required: [id, pool, state, heartbeat_age_seconds]
      properties:
        id: {type: string}
        pool: {type: string}
        host: {type: string}
        pid: {type: integer}
        device: {type: string}
        state: {type: string}
        current_job: {type: [string, "null"]}
        heartbeat_age_seconds: {type: number}
    WorkerList:
      type: object
      required: [items]
      properties:
        items: {type: array, items: {$ref: "#/components/schemas/Worker"}}
    Queue:
      type: object
      required: [pools]
      properties:
        backend: {type: string}
        pools: {type: object, additionalProperties: {type: object, properties: {queued: {type: integer}, running: {type: integer}, messages: {type: integer, description: "messages waiting in the queue backend"}}}}
