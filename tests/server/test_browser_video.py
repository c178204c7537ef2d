"""A fly-through made in the viewer, in Debian's Chromium against a real `photofield serve`: open a finished
gaussians job, add three keyframes from three views, see their path drawn over the view, make a video, follow
its progress, download the MP4 and decode it (the frames and size asked for, not blank)."""

from __future__ import annotations

import httpx
import pytest

from tests.server.test_browser import ARGS, CHROMIUM, ensure_web_built, shot
from tests.video.jobs import add_finished_job

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed at /usr/bin/chromium"),
]


def finished_gaussians_job(live_server) -> str:
    from worker.settings import Settings
    from worker.store import Database

    with httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {live_server.token}"}) as c:
        scene_id = c.post("/api/v1/scenes", json={"name": "fly"}).json()["id"]
    db = Database(Settings(data_dir=live_server.data_dir).db_url)
    try:
        return add_finished_job(db, live_server.data_dir, "alice", scene_id, "gaussians")
    finally:
        db.dispose()


def frames_drawn(page) -> int:
    return int(page.locator("[data-testid=stream-canvas]").get_attribute("data-frames") or 0)


def test_keyframes_to_a_downloaded_video(live_server, tmp_path):
    import av
    from playwright.sync_api import expect, sync_playwright

    ensure_web_built()
    job_id = finished_gaussians_job(live_server)
    errors: list[str] = []
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=str(CHROMIUM), args=ARGS, headless=True,
            viewport={"width": 1280, "height": 900}, accept_downloads=True)
        try:
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            page.set_default_timeout(60_000)
            page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
            page.goto(live_server.url + "/")
            page.fill("#token", live_server.token)
            page.keyboard.press("Enter")
            page.locator("#nav").wait_for()
            page.goto(live_server.url + f"/#/view/{job_id}")
            canvas = page.locator("[data-testid=stream-canvas]")
            page.wait_for_function("() => Number(document.querySelector('[data-testid=stream-canvas]')"
                                   "?.dataset.frames || 0) >= 1", timeout=120_000)

            # Three keyframes from three views (the arrow keys orbit the view).
            for i in range(3):
                canvas.focus()
                for _ in range(4):
                    page.keyboard.press("ArrowLeft")
                page.click("[data-testid=add-keyframe]")
                expect(page.locator("[data-testid=keyframes] li")).to_have_count(i + 1)
            canvas.focus()
            for _ in range(6):
                page.keyboard.press("ArrowRight")  # back where the path is in front of the camera
            overlay = page.locator("[data-testid=path-overlay]")
            page.wait_for_function("() => Number(document.querySelector('[data-testid=path-overlay]')"
                                   ".dataset.points) > 10")
            assert int(overlay.get_attribute("data-points")) > 10

            # Make the video, small, and follow it.
            page.select_option("[data-testid=video-path]", "keyframes")
            for name, value in (("seconds", "1"), ("fps", "6"), ("width", "96"), ("height", "64")):
                page.fill(f"[data-testid=video-{name}]", value)
            page.click("[data-testid=make-video]")
            expect(page.locator("[data-testid=video-job]")).to_be_visible()
            seen: list[tuple[str, str]] = []
            deadline_ms = 300_000
            waited = 0
            while waited < deadline_ms:
                cur = (page.locator("[data-testid=video-state]").inner_text(),
                       page.locator("[data-testid=video-progress]").inner_text())
                if not seen or seen[-1] != cur:
                    seen.append(cur)
                if cur[0] in ("succeeded", "failed", "canceled"):
                    break
                page.wait_for_timeout(200)
                waited += 200
            assert seen[-1][0] == "succeeded" and seen[-1][1].startswith("100%"), seen
            assert seen[0][0] in ("queued", "running"), seen  # the page showed the job before it finished
            expect(page.locator("[data-testid=video]")).to_be_visible()
            shot(page, "viewer-video")

            with page.expect_download() as dl:
                page.click("[data-testid=video-download]")
            path = tmp_path / "fly.mp4"
            dl.value.save_as(str(path))
        finally:
            ctx.close()
    with av.open(str(path)) as c:
        assert c.streams.video[0].codec_context.name == "h264"
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 6 and all(f.shape == (64, 96, 3) for f in frames)
    assert all(f.std() > 8 for f in frames), [float(f.std()) for f in frames]
    assert not errors, "console errors:\n" + "\n".join(errors)
