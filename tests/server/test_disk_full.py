"""The disk fills during training (a real full filesystem: a small tmpfs mounted over the jobs' folder,
then filled): the job fails DISK_FULL, its last checkpoint stays whole, and once space is back a retry
resumes from it and finishes."""

from __future__ import annotations

import time

import httpx
import pytest
import torch

from tests.conftest import start_server, wait_job
from tests.training.test_checkpoint import fill, small_fs

pytestmark = pytest.mark.slow


def test_disk_full_mid_training_keeps_the_checkpoint_and_a_retry_resumes(tmp_path, datasets):
    from tests.server.test_training_service import FAST, lego_scene

    data = tmp_path / "data"
    data.mkdir()
    # the free-space guard on uploads would refuse everything on a small volume
    srv = start_server(data, extra_env={"PHOTOFIELD_LIMIT_MIN_FREE_BYTES": "0"})
    try:
        with small_fs(data / "jobs", "160m") as jobs_fs, \
                httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=60) as c:
            scene_id = lego_scene(c, datasets)
            job = c.post(f"/api/v1/scenes/{scene_id}/jobs", json={
                "method": "gaussians", "preset": "preview", "options": {**FAST, "max_seconds": 30}}).json()
            ckpt = jobs_fs / job["id"] / "model" / "ckpt.pt"
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline and not ckpt.exists():
                time.sleep(0.3)
            assert ckpt.exists(), c.get(f"/api/v1/jobs/{job['id']}").json()
            filler = fill(jobs_fs)  # the next checkpoint (every 2 s) meets a full disk
            failed = wait_job(lambda p: c.get(p), job["id"], timeout=300)
            assert failed["state"] == "failed" and failed["error"]["code"] == "DISK_FULL", failed
            kept = torch.load(ckpt, weights_only=False)  # whole: written beside, fsynced, renamed
            assert kept["step"] > 0
            assert not list(ckpt.parent.glob("*.tmp"))
            filler.unlink()  # space is back
            assert c.post(f"/api/v1/jobs/{job['id']}/retry").status_code == 200
            final = wait_job(lambda p: c.get(p), job["id"], timeout=600)
            assert final["state"] == "succeeded", final
            assert final["metrics"].get("resumed_from_step", 0) >= kept["step"], final["metrics"]
    finally:
        srv.stop()
