"""Share links and the first sign-in in real Chromium against a live `photofield serve`: the printed sign-in
link signs a fresh browser in; the job page makes a share link; a fresh context with no token opens it and
sees the splats; revoking it turns the link into a 404."""

from __future__ import annotations

import io
import re

import pytest
from PIL import Image

from photofield_client import Client
from tests.conftest import wait_job
from tests.server.test_browser import ARGS, CHROMIUM, ensure_web_built, pixel_spread, shot

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed at /usr/bin/chromium"),
]
# WebGL2 for the splat viewer without a GPU: ANGLE on SwiftShader.
WEBGL_ARGS = [*ARGS, "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
FAST = {"max_seconds": 15, "downscale": 4, "checkpoint_seconds": 2}


def gaussians_job(srv, datasets) -> str:
    c = Client(srv.url, token=srv.token, timeout=120)
    scene = c.create_scene("temple")
    for png in sorted((datasets / "middlebury_templeSparseRing").glob("*.png")):
        assert c.upload(scene["id"], png)["accepted"] == 1
    job = c.create_job(scene["id"], "gaussians", "preview", FAST)
    done = wait_job(lambda p: c.http.get(p), job["id"], timeout=900)
    assert done["state"] == "succeeded", done
    assert "scene.splat" in {a["name"] for a in c.list_artifacts(job["id"])}
    return job["id"]


def spread(png: bytes) -> tuple[int, float]:
    """Distinct colours and the luminance range of a screenshot (a blank canvas has one colour)."""
    im = Image.open(io.BytesIO(png)).convert("RGB").resize((160, 120))
    colours = len(set(im.getdata()))
    lum = im.convert("L").getextrema()
    return colours, lum[1] - lum[0]


def test_signin_link_and_share_link_in_chromium(live_server, datasets, tmp_path):
    from playwright.sync_api import expect, sync_playwright

    ensure_web_built()
    log = next(tmp_path.glob("server-*.log")).read_text()
    link = re.search(r"http://127\.0\.0\.1:\d+/signin\?code=[A-Za-z0-9_\-]+", log).group(0)
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=WEBGL_ARGS, headless=True)
        try:
            # The first sign-in: the printed link signs a fresh browser in, and the code leaves the URL.
            owner = browser.new_context(viewport={"width": 1280, "height": 800})
            page = owner.new_page()
            page.set_default_timeout(60_000)
            page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
            page.goto(link)
            page.wait_for_url("**/#/upload**")
            assert "code=" not in page.url
            token = page.evaluate("localStorage.getItem('photofield.token')")
            assert token and token.startswith("pf_")
            page.goto(link)  # a second use: refused, back at the sign-in form with a reason
            page.wait_for_url("**/#/signin**")
            expect(page.locator("[role=status]")).to_contain_text("used already or has expired")

            # The job's owner makes a share link from the job page (the code above lives 10 minutes: the
            # job, which may take longer on a busy machine, runs after it).
            job_id = gaussians_job(live_server, datasets)
            page.evaluate(f"localStorage.setItem('photofield.token', {live_server.token!r})")
            page.goto(f"{live_server.url}/#/jobs/{job_id}")
            page.click("[data-testid=share]")
            page.fill("#share-label", "for a friend")
            page.click("[data-testid=create-share]")
            url = page.locator("[data-testid=share-url]").input_value()
            assert re.fullmatch(rf"{re.escape(live_server.url)}/s/pfs_[A-Za-z0-9_\-]+", url), url
            expect(page.locator("[data-testid=share-embed]")).to_contain_text("<iframe")
            expect(page.locator("[data-testid=shares] tr[data-state=active]")).to_have_count(1)
            shot(page, "job-share")

            # A fresh context, no token: the shared viewer shows the splats.
            guest = browser.new_context(viewport={"width": 800, "height": 600})
            view = guest.new_page()
            view.set_default_timeout(180_000)  # software WebGL renders a frame or two a second
            view.on("pageerror", lambda e: errors.append(f"guest pageerror: {e}"))
            sent_auth: list[str] = []
            view.on("request", lambda r: sent_auth.append(r.url) if "authorization" in r.headers else None)
            resp = view.goto(url)
            assert resp.status == 200
            expect(view.locator("[data-testid=share-title]")).to_have_text("for a friend")
            expect(view.locator("[data-testid=share-splat][data-loaded=true]")).to_be_visible()
            box = view.locator("[data-testid=share-splat] canvas").bounding_box()
            # A clip of the page, not an element screenshot: that waits for two equal frames, which a
            # WebGL render loop on a software rasterizer may not give in time.
            colours, lum = spread(view.screenshot(clip=box))
            assert colours > 20 and lum > 20, f"the splat view looks blank: {colours} colours, range {lum}"
            shot(view, "share-splat")
            # The streamed view: frames over the share's WebSocket (a ticket the share issued).
            view.click("[role=tab][data-tab=stream]")
            view.wait_for_function(
                "() => Number(document.querySelector('[data-testid=stream-canvas]')?.dataset.frames || 0) >= 1")
            assert view.locator("[data-testid=hud]").inner_text().startswith("WS")
            frame = pixel_spread(view, "[data-testid=stream-canvas]")
            assert frame["colours"] > 8 and frame["range"] > 10, f"blank streamed frame: {frame}"
            assert view.evaluate("localStorage.getItem('photofield.token')") is None and not sent_auth

            # Revoked from the job page: the link is a 404 at once.
            page.locator("[data-testid=revoke-share]").click()
            expect(page.locator("[data-testid=shares] tr[data-state=revoked]")).to_have_count(1)
            gone = view.goto(url)
            assert gone.status == 404
            assert view.request.get(url + "/api/job").status == 404
        finally:
            browser.close()
    assert not errors, "\n".join(errors)
