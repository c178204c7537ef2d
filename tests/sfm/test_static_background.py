"""A turntable capture (the object turns, the background stays still) fails STATIC_BACKGROUND after matching,
with a hint to upload masks, instead of training fog. Made from real images: lego's views composited (by
their alpha) onto one fixed photo of a real room, as a fixed camera would see an object turned in front of it."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from tests.sfm.test_sfm import ctx_for
from worker.errors import PipelineError
from worker.ingest import IngestConfig, ingest
from worker.sfm import PRESETS, run_sfm


def _turntable(datasets, folder, n=10):
    folder.mkdir(parents=True)
    room = cv2.imread(str(sorted((datasets / "beer_can_colmap" / "images").iterdir())[20]))
    h = room.shape[0] // 2
    room = cv2.resize(room[h - room.shape[1] // 2: h + room.shape[1] // 2], (400, 400), interpolation=cv2.INTER_AREA)
    views = sorted((datasets / "nerf_synthetic_lego" / "test").glob("r_*.png"), key=lambda p: int(p.stem[2:]))
    for i, p in enumerate(views[:: len(views) // n][:n]):
        rgba = cv2.resize(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), (400, 400), interpolation=cv2.INTER_AREA)
        a = rgba[..., 3:4].astype(np.float32) / 255
        img = rgba[..., :3] * a + room * (1 - a)
        cv2.imwrite(str(folder / f"{i:03d}.jpg"), img.astype(np.uint8))


def test_a_turntable_capture_without_masks_fails_with_a_hint(tmp_path, datasets):
    _turntable(datasets, tmp_path / "photos")
    ctx = ctx_for(tmp_path)
    ing = ingest(tmp_path / "photos", tmp_path / "ingest", IngestConfig(), ctx)
    with pytest.raises(PipelineError) as e:
        run_sfm(ing, tmp_path / "sfm", PRESETS["balanced"], ctx)
    assert e.value.code == "STATIC_BACKGROUND"
    assert "mask" in e.value.hint.lower()
    d = e.value.details
    assert d["static_pairs"] >= 0.5 * d["pairs"] > 0
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    assert rep["error"]["code"] == "STATIC_BACKGROUND"
