"""The web client end to end in Debian's Chromium (headless, never a downloaded browser), against a real
`photofield serve`: sign in, upload the temple set plus one bad file through the page, start an sfm job,
watch it progress live and succeed, receive a non-blank streamed frame in the viewer, download an artifact.
Screenshots of each page go to docs/screenshots/."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
REPO = Path(__file__).resolve().parents[2]
WEB = REPO / "web"
SHOTS = REPO / "docs" / "screenshots"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--no-default-browser-check"]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed at /usr/bin/chromium "
                                                     "(apt-get install -y chromium)"),
]


def ensure_web_built() -> None:
    """The server serves web/dist; build it when missing (needs node and npm)."""
    if (WEB / "dist" / "index.html").exists():
        return
    npm = shutil.which("npm")
    if npm is None:
        pytest.fail("web/dist is not built and npm is missing: run `npm ci && npm run build` in web/")
    if not (WEB / "node_modules").is_dir():
        subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=WEB, check=True, timeout=600)
    subprocess.run([npm, "run", "build"], cwd=WEB, check=True, timeout=600)


def shot(page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def pixel_spread(page, selector: str) -> dict:
    """Distinct colours and channel range of the canvas (a blank frame has one colour)."""
    return page.eval_on_selector(selector, """(c) => {
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        const seen = new Set(); let lo = 255, hi = 0;
        for (let i = 0; i < d.length; i += 4 * 7) {
            seen.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
            const v = (d[i] + d[i + 1] + d[i + 2]) / 3; lo = Math.min(lo, v); hi = Math.max(hi, v);
        }
        return {colours: seen.size, range: hi - lo, w: c.width, h: c.height};
    }""")


@pytest.mark.slow
def test_browser_flow(live_server, datasets, tmp_path):
    from playwright.sync_api import expect, sync_playwright

    ensure_web_built()
    pngs = sorted((datasets / "middlebury_templeSparseRing").glob("*.png"))
    assert len(pngs) == 16
    bad = tmp_path / "bad.jpg"
    bad.write_text("this is not a JPEG, just text pretending to be one\n" * 20)

    errors: list[str] = []
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=str(CHROMIUM), args=ARGS, headless=True,
            viewport={"width": 1280, "height": 800}, accept_downloads=True)
        try:
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            page.set_default_timeout(30_000)
            page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))

            # Sign in.
            page.goto(live_server.url + "/")
            expect(page.locator("#token")).to_be_visible()
            page.fill("#token", live_server.token)
            shot(page, "signin")
            page.keyboard.press("Enter")  # keyboard only: the token field has focus
            page.locator("#nav").get_by_role("link", name="Upload").click()
            page.wait_for_url("**/#/upload**")
            page.evaluate("window.__noReload = 'marker'")

            # Upload 16 images and one bad file through the file input.
            expect(page.locator("[data-testid=method]")).to_be_visible()
            page.set_input_files("[data-testid=file-input]", [str(x) for x in pngs] + [str(bad)])
            rejected = page.locator('li[data-name="bad.jpg"][data-state=rejected]')
            expect(rejected).to_be_visible(timeout=120_000)
            reason = rejected.locator("[data-testid=reason]").inner_text().strip()
            assert reason, "the rejected file shows no reason"
            expect(page.locator("li[data-state=accepted]")).to_have_count(16, timeout=120_000)
            expect(page.locator("[data-testid=upload-summary]")).to_contain_text("16 accepted, 1 rejected")
            expect(page.locator("[data-testid=start-job]")).to_be_enabled(timeout=30_000)
            shot(page, "upload")

            # Start an sfm job from the options form.
            page.select_option("[data-testid=method]", "sfm")
            page.click("[data-testid=start-job]")
            page.wait_for_url("**/#/jobs/*")
            job_id = page.url.rsplit("/", 1)[-1]
            assert page.evaluate("window.__noReload") == "marker"

            # Progress updates live, without a reload, until the job succeeds.
            seen: list[tuple[str, str, str]] = []
            deadline = time.monotonic() + 600
            took_running_shot = False
            while time.monotonic() < deadline:
                state = page.locator("[data-testid=state]").first.inner_text()
                prog = page.locator("[data-testid=progress-text]").first.inner_text()
                stage = page.locator("[data-testid=stage]").first.inner_text()
                if not seen or seen[-1] != (state, stage, prog):
                    seen.append((state, stage, prog))
                if state == "running" and not took_running_shot and prog not in ("0%", ""):
                    shot(page, "job-running")
                    took_running_shot = True
                if state in ("succeeded", "failed", "canceled"):
                    break
                page.wait_for_timeout(300)
            assert seen[-1][0] == "succeeded", f"job ended {seen[-1]}; seen {seen}"
            assert len(seen) >= 3, f"the page did not update while the job ran: {seen}"
            assert page.evaluate("window.__noReload") == "marker", "the page reloaded"
            expect(page.locator("[data-testid=progress-text]").first).to_contain_text("100%")
            expect(page.locator("[data-testid=log]")).not_to_be_empty()
            shot(page, "job")

            # The dashboard lists it.
            page.goto(live_server.url + "/#/jobs")
            expect(page.locator(f'tr[data-job="{job_id}"][data-state=succeeded]')).to_be_visible()
            shot(page, "jobs")
            page.goto(live_server.url + "/#/scenes")
            expect(page.locator("[data-testid=scenes-table]")).to_be_visible()
            shot(page, "scenes")

            # Viewer: a streamed, non-blank frame; moving the camera brings new frames.
            page.goto(live_server.url + f"/#/view/{job_id}")
            canvas = page.locator("[data-testid=stream-canvas]")
            expect(canvas).to_be_visible()
            page.wait_for_function(
                "() => Number(document.querySelector('[data-testid=stream-canvas]')?.dataset.frames || 0) >= 1",
                timeout=60_000)
            page.wait_for_timeout(500)  # the full-resolution frame after the first
            spread = pixel_spread(page, "[data-testid=stream-canvas]")
            assert spread["colours"] > 8 and spread["range"] > 10, f"blank frame: {spread}"
            hud = page.locator("[data-testid=hud]").inner_text()
            assert hud.startswith("WS"), f"frames did not come over the WebSocket: {hud}"
            before = int(canvas.get_attribute("data-frames"))
            canvas.focus()
            for _ in range(4):
                page.keyboard.press("ArrowLeft")
            box = canvas.bounding_box()
            page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            page.mouse.down()
            page.mouse.move(box["x"] + box["width"] / 2 + 80, box["y"] + box["height"] / 2 + 20, steps=8)
            page.mouse.up()
            page.wait_for_function(
                f"() => Number(document.querySelector('[data-testid=stream-canvas]').dataset.frames) > {before}",
                timeout=60_000)
            page.wait_for_timeout(800)
            shot(page, "viewer")

            # Download an artifact; its size matches the listing.
            row = page.locator('tr[data-artifact="cameras.json"]')
            expect(row).to_be_visible()
            with page.expect_download() as dl:
                row.locator("[data-testid=download]").click()
            path = tmp_path / "cameras.json"
            dl.value.save_as(str(path))
            assert dl.value.suggested_filename == "cameras.json"
            cams = json.loads(path.read_text())
            assert len(cams["cameras"]) == 16

            # Without a WebSocket the viewer falls back to HTTP frames (GET /render).
            fallback = ctx.new_page()
            fallback.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            fallback.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
            fallback.add_init_script("window.WebSocket = class { constructor() { throw new Error('blocked'); } };")
            fallback.goto(live_server.url + f"/#/view/{job_id}")
            fallback.wait_for_function(
                "() => Number(document.querySelector('[data-testid=stream-canvas]')?.dataset.frames || 0) >= 1",
                timeout=60_000)
            assert fallback.locator("[data-testid=hud]").inner_text().startswith("HTTP")
            assert pixel_spread(fallback, "[data-testid=stream-canvas]")["colours"] > 8
            fallback.close()

            # Compare page and phone width.
            scene_id = page.evaluate(
                f"""async () => (await (await fetch('/api/v1/jobs/{job_id}', {{headers: {{Authorization:
                'Bearer ' + localStorage.getItem('photofield.token')}}}})).json()).scene_id""")
            page.goto(live_server.url + f"/#/compare/{scene_id}")
            expect(page.locator("[data-testid=chart-speed]")).to_be_visible()
            shot(page, "compare")
            page.set_viewport_size({"width": 390, "height": 844})
            page.goto(live_server.url + f"/#/view/{job_id}")
            page.wait_for_function(
                "() => Number(document.querySelector('[data-testid=stream-canvas]')?.dataset.frames || 0) >= 1",
                timeout=60_000)
            page.wait_for_timeout(500)
            shot(page, "viewer-phone")
            overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
            assert overflow <= 1, f"the viewer scrolls sideways at phone width by {overflow}px"
            page.goto(live_server.url + "/#/jobs")
            expect(page.locator(f'tr[data-job="{job_id}"]')).to_be_visible()
            shot(page, "jobs-phone")
        finally:
            ctx.close()
    assert not errors, "console errors:\n" + "\n".join(errors)


def test_browser_resumable_upload(live_server, datasets, tmp_path):
    """A zip sent in 1 MiB parts; the connection drops on a part; after a reload, choosing the file again
    resumes the same session (only the missing parts are sent) and the zip's 16 images are accepted."""
    import zipfile

    from playwright.sync_api import expect, sync_playwright

    ensure_web_built()
    archive = tmp_path / "temple.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as z:
        for png in sorted((datasets / "middlebury_templeSparseRing").glob("*.png")):
            z.write(png, png.name)
    assert archive.stat().st_size > 3 * 1024 * 1024
    sent: list[str] = []
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=str(CHROMIUM), args=ARGS, headless=True,
            viewport={"width": 1280, "height": 800})
        try:
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            page.set_default_timeout(30_000)
            page.on("request", lambda r: sent.append(f"{r.method} {r.url.split('/api/v1')[-1]}")
                    if "/uploads" in r.url else None)
            page.goto(live_server.url + "/")
            page.fill("#token", live_server.token)
            page.keyboard.press("Enter")
            page.locator("#nav").wait_for()
            page.evaluate("localStorage.setItem('photofield.chunkBytes', String(1024 * 1024))")
            page.goto(live_server.url + "/#/upload")
            dropped = {"n": 0}

            def drop_once(route):
                if dropped["n"] == 0:
                    dropped["n"] = 1
                    route.abort()
                else:
                    route.continue_()

            page.route("**/parts/2", drop_once)
            page.set_input_files("[data-testid=file-input]", [str(archive)])
            row = page.locator('li[data-name="temple.zip"][data-state=rejected]')
            expect(row).to_contain_text("choose the file again to resume", timeout=60_000)
            assert "/upload/" in page.url  # the scene exists; the page can be reloaded
            page.reload()
            page.set_input_files("[data-testid=file-input]", [str(archive)])
            expect(page.locator("li[data-state=accepted]")).to_have_count(16, timeout=60_000)
        finally:
            ctx.close()
    puts = [r for r in sent if r.startswith("PUT")]
    sessions = {r.split("/")[2] for r in puts}
    assert len(sessions) == 1, f"the upload did not resume its session: {sent}"
    assert [r.rsplit("/", 1)[-1] for r in puts] == ["0", "1", "2", "2", "3"], sent
    assert sum(r.startswith("POST") and r.endswith("/commit") for r in sent) == 1


def test_web_client_is_served(live_server):
    """`photofield serve` answers the built client at /."""
    import httpx

    ensure_web_built()
    r = httpx.get(live_server.url + "/", timeout=10)
    assert r.status_code == 200 and '<main id="main"' in r.text, r.text[:300]
