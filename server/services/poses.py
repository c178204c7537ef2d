"""Known cameras: a NeRF / Instant-NGP transforms document whose frames are matched to the scene's images by
file-name stem. Jobs on a scene with poses skip SfM."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from sqlalchemy import select

from server import schemas
from server.app import AppState
from server.auth import Principal
from server.problems import Problem
from server.services.common import owned_scene
from worker.storage import safe_name
from worker.store import Image

MAX_BYTES = 64 * 1024**2
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr", ".heic", ".webp")


def _invalid(detail: str, **extra: Any) -> Problem:
    return Problem(422, detail, "POSES_INVALID", **extra)


def parse_document(raw: bytes) -> tuple[dict[str, Any], list[Any]]:
    """The document and its frames, or a 422 problem: not JSON, no frames, no intrinsics, or a lens the
    engines cannot undo (refused here rather than in the job)."""
    if len(raw) > MAX_BYTES:
        raise _invalid("The pose document is larger than 64 MiB.")
    try:
        doc = json.loads(raw)
    except ValueError as e:
        raise _invalid(f"The pose document is not JSON: {e}") from e
    frames = doc.get("frames") if isinstance(doc, dict) else None
    if not isinstance(frames, list) or not frames:
        raise _invalid("The pose document has no 'frames' list.")
    if not any(k in doc for k in ("camera_angle_x", "fl_x")) and not all("fl_x" in f for f in frames):
        raise _invalid("Intrinsics missing: give camera_angle_x or fl_x.")
    _check_lenses(doc, frames)
    return doc, frames


def _check_lenses(doc: dict[str, Any], frames: list[Any]) -> None:
    from worker.errors import PipelineError
    from worker.scene import lens_distortion

    try:
        for f in frames:
            lens_distortion(f if isinstance(f, dict) else {}, doc)
    except PipelineError as e:
        raise Problem(422, e.message, e.code, e.hint) from e
    except (TypeError, ValueError) as e:
        raise _invalid(f"Lens terms are not numbers: {e}") from e


def _matrix(frame: Any) -> list | None:
    """The frame's transform_matrix as 4 rows if it is a finite 3x4 or 4x4, else None."""
    m = frame.get("transform_matrix") if isinstance(frame, dict) else None
    ok = isinstance(m, list) and len(m) in (3, 4) and all(
        isinstance(r, list) and len(r) == 4 and all(isinstance(x, int | float) and math.isfinite(x) for x in r)
        for r in m)
    if not ok:
        return None
    return m if len(m) == 4 else [*m, [0, 0, 0, 1]]


def _stem(file_path: Any) -> str:
    name = Path(str(file_path)).name
    return Path(name).stem if Path(name).suffix.lower() in _IMAGE_SUFFIXES else name


def match_frames(frames: list[Any], by_stem: dict[str, str]) -> tuple[list[dict[str, Any]], list[str]]:
    """The frames rewritten to name the scene's images, and the file paths that name none. A frame without
    a finite matrix is a 422 problem."""
    matched, unmatched, bad = [], [], []
    for i, f in enumerate(frames):
        m = _matrix(f)
        if m is None:
            bad.append(i)
            continue
        stem = _stem(f.get("file_path", ""))
        name = by_stem.get(stem) or by_stem.get(safe_name(stem))
        if name is None:
            unmatched.append(str(f.get("file_path")))
            continue
        matched.append({**f, "file_path": f"./{name}", "transform_matrix": m})
    if bad:
        raise _invalid(f"{len(bad)} frame(s) have no finite 4x4 transform_matrix (first: {bad[0]}).")
    if not matched:
        raise _invalid("No frame names an uploaded image; upload the images first.",
                       errors=[{"unmatched": unmatched[:50]}])
    return matched, unmatched


def accept_poses(st: AppState, p: Principal, scene_id: str, raw: bytes) -> schemas.PosesResult:
    """Validates the document, matches its frames and stores it as the scene's poses/transforms.json."""
    doc, frames = parse_document(raw)
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
        images = s.scalars(select(Image).where(Image.scene_id == scene_id)).all()
    by_stem = {Path(i.name).stem: i.name for i in images}
    matched, unmatched = match_frames(frames, by_stem)
    out = {k: v for k, v in doc.items() if k != "frames"}
    out["frames"] = matched
    folder = st.storage.scene_dir(scene_id) / "poses"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "transforms.json").write_text(json.dumps(out))
    posed = {m["file_path"][2:] for m in matched}
    return schemas.PosesResult(frames=len(frames), matched=len(matched), unmatched=unmatched[:200],
                               images_without_pose=sorted(set(by_stem.values()) - posed)[:200])
