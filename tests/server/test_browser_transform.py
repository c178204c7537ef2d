"""The viewer's Shape panel in Debian's Chromium against a real `photofield serve`: on a finished tiny gaussians
job, set an up and a crop box, Save, download splat.ply, scene.spz and mesh.glb through the page, and check
every gaussian and vertex lies inside the box in the aligned frame with +Z along the chosen up; the originals
are still downloadable unchanged."""

from __future__ import annotations

import hashlib

import httpx
import numpy as np
import pytest

from tests.server.test_browser import ARGS, CHROMIUM, ensure_web_built
from tests.server.test_training_service import lego_scene, run_job
from tests.server.test_transform import TINY

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed at /usr/bin/chromium"),
]


@pytest.mark.slow
def test_browser_crop_and_up(live_server, datasets, tmp_path):
    import trimesh
    from playwright.sync_api import expect, sync_playwright

    from worker.gaussians.export import read_ply, read_spz

    ensure_web_built()
    c = httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {live_server.token}"}, timeout=120)
    job = run_job(c, lego_scene(c, datasets), "gaussians", TINY)
    assert job["state"] == "succeeded", job
    jid = job["id"]
    names = ("splat.ply", "scene.spz", "mesh.glb")
    originals = {n: hashlib.sha256(c.get(f"/api/v1/jobs/{jid}/artifacts/{n}", params={"frame": "original"}).content)
                 .hexdigest() for n in names}
    # the up chosen: lego's -X (so the aligned frame is a quarter turn from its own); a box around the middle
    up = np.array([-1.0, 0.0, 0.0])
    lo, hi = [-0.35, -0.35, -0.35], [0.35, 0.35, 0.35]
    errors: list[str] = []
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=str(CHROMIUM), args=ARGS, headless=True,
            viewport={"width": 1280, "height": 900}, accept_downloads=True)
        try:
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            page.set_default_timeout(60_000)
            page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
            page.goto(live_server.url + "/")
            page.fill("#token", live_server.token)
            page.keyboard.press("Enter")
            page.locator("#nav").wait_for()
            page.goto(live_server.url + f"/#/view/{jid}")
            panel = page.locator("[data-testid=shape]")
            expect(panel).to_be_visible()
            for i, a in enumerate("xyz"):
                page.fill(f"[data-testid=up-{a}]", str(up[i]))
            page.check("[data-testid=crop-on]")
            for i, a in enumerate("xyz"):
                for side, v in (("min", lo[i]), ("max", hi[i])):
                    page.eval_on_selector(f"[data-testid=crop-{side}-{a}]",
                                          "(el, v) => { el.value = String(v); el.dispatchEvent(new Event('input')); }", v)
            page.click("[data-testid=save-transform]")
            expect(page.locator("[data-testid=shape-status]")).to_contain_text("Saved")
            files = {}
            for n in names:
                with page.expect_download() as dl:
                    page.locator(f'tr[data-artifact="{n}"] [data-testid=download]').click()
                files[n] = tmp_path / n
                dl.value.save_as(str(files[n]))
        finally:
            ctx.close()
    assert not errors, errors
    t = c.get(f"/api/v1/jobs/{jid}/transform").json()
    assert t["source"] == "user" and np.allclose(t["up"], up)
    R = np.asarray(t["matrix"])[:3, :3] / t["scale"]
    assert np.allclose(R @ up, [0, 0, 1]), "+Z is not along the chosen up"
    # actual box as the sliders quantised it
    lo, hi = np.asarray(t["crop"]["min"]), np.asarray(t["crop"]["max"])
    g = read_ply(files["splat.ply"])
    pts = np.stack([g["x"], g["y"], g["z"]], 1)
    spz = read_spz(files["scene.spz"])["means"]
    mesh = trimesh.load(files["mesh.glb"], force="mesh")
    assert len(pts) > 0 and len(spz) == len(pts)
    for arr, tol in ((pts, 1e-5), (spz, 1e-2), (np.asarray(mesh.vertices), 1e-4)):
        assert np.all(arr >= lo - tol) and np.all(arr <= hi + tol)
    # the aligned ply is the original's gaussians, turned: the original's up component is the aligned z
    orig = read_ply_bytes(c.get(f"/api/v1/jobs/{jid}/artifacts/splat.ply", params={"frame": "original"}).content, tmp_path)
    o = np.stack([orig["x"], orig["y"], orig["z"]], 1)
    inside = o @ R.T
    inside = inside[np.all((inside >= lo) & (inside <= hi), axis=1)]
    assert np.allclose(np.sort(pts[:, 2]), np.sort(inside[:, 2]), atol=1e-4)
    again = {n: hashlib.sha256(c.get(f"/api/v1/jobs/{jid}/artifacts/{n}", params={"frame": "original"}).content)
             .hexdigest() for n in names}
    assert again == originals
    c.close()


def read_ply_bytes(data: bytes, tmp_path):
    from worker.gaussians.export import read_ply

    p = tmp_path / "original.ply"
    p.write_bytes(data)
    return read_ply(p)
