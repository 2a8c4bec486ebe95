"""The web demo in a real browser: headless Chromium (Debian's package) driven by Playwright.

A person's path through the page: type a prompt, press Generate, see the motion in the 3D
viewer (three.js, drawing with WebGL: Chromium's software renderer here), pause it, scrub it,
download the BVH; an empty prompt shows a message and leaves the last result on the page. Every
request the page and its viewer make is checked to stay on the demo's own address (the page
works offline).

`DCMOTION_SERVE_SCREENSHOT=docs/clips/serve.png pytest tests/test_browser.py` also saves the
page after the generation (the README's picture), and the viewer alone beside it (`-viewer.png`).
"""

from __future__ import annotations

import io
import os
import shutil

import numpy as np
import pytest

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
pytest.importorskip("gradio")
sync_api = pytest.importorskip("playwright.sync_api")

from dcmotion.io.bvh import read_bvh  # noqa: E402
from tests.test_serve import pipe, server  # noqa: E402,F401 - the module's server fixtures

pytestmark = pytest.mark.filterwarnings("ignore::Warning:gradio.queueing")

PROMPT = "a person walks forward and turns left."
TIMEOUT_MS = 60_000


@pytest.fixture(scope="module")
def browser():
    executable = shutil.which("chromium") or shutil.which("chromium-browser")
    if executable is None:
        pytest.skip(
            "chromium not installed: apt-get install -y chromium (Debian's package; "
            ".ci/run installs it when missing)"
        )
    with sync_api.sync_playwright() as p:
        # --no-sandbox: CI runs as root, where Chromium's sandbox refuses to start;
        # SwiftShader: WebGL on the CPU, since headless machines have no GPU to draw with
        args = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
        b = p.chromium.launch(executable_path=executable, headless=True, args=args)
        yield b
        b.close()


@pytest.fixture
def page(browser, server):
    """A fresh browser session on the demo; records any request that leaves the demo's host."""
    url = server[0]
    context = browser.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True)
    outside: list[str] = []

    def only_local(route):
        target = route.request.url
        if target.startswith((url.rstrip("/"), "data:", "blob:")):
            route.continue_()
        else:
            outside.append(target)
            route.abort()

    context.route("**/*", only_local)
    pg = context.new_page()
    pg.set_default_timeout(TIMEOUT_MS)
    pg.goto(url)
    pg.locator("#prompt textarea").wait_for()
    yield pg
    context.close()
    assert outside == [], f"the page fetched from other hosts: {outside}"


def test_generate_in_the_browser_then_download_the_bvh(page, tmp_path):
    page.locator("#prompt textarea").fill(PROMPT)
    page.locator("#seconds input").fill("2")
    page.locator("#generate").click()

    status = page.locator("#status", has_text="40 frames (2.0 s at 20 fps)")
    status.wait_for()
    _viewer(page)  # the 3D viewer plays it (test_the_3d_viewer_... below looks closer)
    page.get_by_text("Animation (GIF)").click()  # the GIF, in its folded section
    animation = page.locator("#animation img")
    animation.wait_for(state="visible")
    assert ".gif" in animation.get_attribute("src")
    links = page.locator("#downloads a[download]")
    names = sorted(links.evaluate_all("els => els.map(e => e.getAttribute('download'))"))
    assert [n.rsplit(".", 1)[1] for n in names] == ["bvh", "gif", "glb", "json", "npy", "npy"]

    bvh_link = page.locator("#downloads a[download$='.bvh']")
    with page.expect_download() as info:
        bvh_link.click()
    target = tmp_path / info.value.suggested_filename
    info.value.save_as(target)
    assert target.name == "000_a_person_walks_forward_and_turns_left.bvh"
    bvh = read_bvh(target)
    assert bvh.values.shape[0] == 40 and len(bvh.joint_names) == 22

    shot = os.environ.get("DCMOTION_SERVE_SCREENSHOT")
    if shot:
        page.wait_for_timeout(1500)  # a frame or so into the walk
        page.screenshot(path=shot, full_page=True)


def test_an_empty_prompt_shows_a_message_and_keeps_the_last_result(page):
    page.locator("#prompt textarea").fill("a person raises both hands.")
    page.locator("#seconds input").fill("2")
    page.locator("#generate").click()
    page.locator("#status", has_text="a person raises both hands.").wait_for()
    page.locator("#viewer iframe[src*='.glb']").wait_for()
    shown = page.locator("#viewer iframe").get_attribute("src")

    page.locator("#prompt textarea").fill("   ")
    page.locator("#generate").click()
    message = page.get_by_text("the prompt is empty; describe a motion")
    message.wait_for(state="visible")
    assert page.locator("#viewer iframe").get_attribute("src") == shown  # still shown
    assert "a person raises both hands." in page.locator("#status").inner_text()

    # the server answers the next request as usual
    page.locator("#prompt textarea").fill("a person bows politely.")
    page.locator("#generate").click()
    page.locator("#status", has_text="a person bows politely.").wait_for()


def test_edit_the_last_motion_and_refuse_an_upload_that_is_not_a_motion(page, tmp_path):
    import numpy as np

    page.locator("#prompt textarea").fill("a person walks forward.")
    page.locator("#seconds input").fill("3")
    page.locator("#generate").click()
    page.locator("#status", has_text="a person walks forward.").wait_for()

    page.get_by_role("tab", name="Edit").click()
    page.get_by_text("Editing the last motion made in this browser tab").wait_for()
    page.locator("#edit-prompt textarea").fill("a person raises both hands.")
    page.locator("#edit").click()
    page.get_by_text(
        "the session's last motion (“a person walks forward.”): 1–2 s regenerated"
    ).wait_for()
    # the Edit tab's viewer plays the edited motion
    page.locator("#edit-viewer iframe[src*='.glb']").wait_for()

    table = tmp_path / "table.npy"
    np.save(table, np.zeros((4, 5), np.float32))
    page.locator("#upload input[type=file]").set_input_files(str(table))
    page.locator("#upload", has_text="table.npy").wait_for()
    page.locator("#edit").click()
    page.get_by_text("table.npy: shape (4, 5) is not a motion", exact=False).wait_for()


def _viewer(page):
    """The viewer's frame once it has loaded a motion (body[data-state] is set by viewer.js)."""
    page.locator("#viewer iframe[src*='.glb']").wait_for()
    frame = page.frame_locator("#viewer iframe")
    frame.locator("body[data-state='ready'], body[data-state='error']").wait_for(state="attached")
    handle = page.locator("#viewer iframe").element_handle().content_frame()
    assert handle.evaluate("document.body.dataset.state") == "ready", handle.evaluate(
        "document.getElementById('message').textContent"
    )
    return frame, handle


def _pixels(locator) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(locator.screenshot())).convert("RGB"), np.int16)


def test_the_3d_viewer_draws_the_generated_motion_and_plays_pauses_and_scrubs(page, tmp_path):
    page.locator("#prompt textarea").fill(PROMPT)
    page.locator("#seconds input").fill("2")
    page.locator("#generate").click()
    page.locator("#status", has_text="40 frames").wait_for()
    frame, handle = _viewer(page)
    assert handle.evaluate("[dcmotionViewer.frames, dcmotionViewer.fps]") == [40, 20]  # 2 s
    assert abs(handle.evaluate("dcmotionViewer.duration") - 39 / 20) < 1e-3

    # it plays on its own; the button pauses it and the clock stops
    assert frame.locator("#play").inner_text() == "Pause"
    frame.locator("#play").click()
    assert frame.locator("#play").inner_text() == "Play"
    paused = handle.evaluate("dcmotionViewer.time()")
    page.wait_for_timeout(300)
    assert handle.evaluate("dcmotionViewer.time()") == paused

    # the canvas draws: against the flat background, the ground, grid, path and figure
    canvas = frame.locator("#stage canvas")
    frame.locator("#time").fill("0")
    page.wait_for_timeout(200)
    start = _pixels(canvas)
    background = np.array([0xF6, 0xF6, 0xF6])
    drawn = np.abs(start - background).max(axis=-1) > 8
    assert drawn.mean() > 0.2, f"only {drawn.mean():.1%} of the canvas differs from the background"

    # scrubbing moves the figure: the frame at 1.5 s differs from the first where the body is
    frame.locator("#time").fill("1.5")
    assert abs(handle.evaluate("dcmotionViewer.time()") - 1.5) < 1e-6
    assert frame.locator("#clock").inner_text() == "1.50 / 1.95 s"
    page.wait_for_timeout(200)
    later = _pixels(canvas)
    moved = np.abs(later - start).max(axis=-1) > 24
    assert moved.sum() > 200, f"{moved.sum()} pixels changed between 0 s and 1.5 s"

    # the files behind it are offered too: GIF, BVH, GLB and the .npy files
    links = page.locator("#downloads a[download]")
    names = links.evaluate_all("els => els.map(e => e.getAttribute('download'))")
    assert {n.rsplit(".", 1)[1] for n in names} >= {"gif", "bvh", "glb", "npy"}

    shot = os.environ.get("DCMOTION_SERVE_SCREENSHOT")
    if shot:
        canvas.screenshot(path=shot.replace(".png", "-viewer.png"))
