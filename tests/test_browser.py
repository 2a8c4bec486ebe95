"""The web demo in a real browser: headless Chromium (Debian's package) driven by Playwright.

A person's path through the page: type a prompt, press Generate, see the animation, download
the BVH; an empty prompt shows a message and leaves the last result on the page. Every request
the page makes is checked to stay on the demo's own address (the page works offline).

`DCMOTION_SERVE_SCREENSHOT=docs/clips/serve.png pytest tests/test_browser.py` also saves the
page after the generation (the README's picture).
"""

from __future__ import annotations

import os
import shutil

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
        pytest.skip("chromium not installed: apt-get install -y chromium (Debian's package; "
                    ".ci/run installs it when missing)")  # fmt: skip
    with sync_api.sync_playwright() as p:
        # --no-sandbox: CI runs as root, where Chromium's sandbox refuses to start
        b = p.chromium.launch(executable_path=executable, headless=True, args=["--no-sandbox"])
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

    animation = page.locator("#animation img")
    animation.wait_for(state="visible")
    assert ".gif" in animation.get_attribute("src")
    status = page.locator("#status")
    assert "40 frames (2.0 s at 20 fps)" in status.inner_text()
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
    page.locator("#animation img").wait_for(state="visible")

    page.locator("#prompt textarea").fill("   ")
    page.locator("#generate").click()
    message = page.get_by_text("the prompt is empty; describe a motion")
    message.wait_for(state="visible")
    assert page.locator("#animation img").is_visible()  # the last motion is still shown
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
    page.locator("#animation img").wait_for(state="visible")

    page.get_by_role("tab", name="Edit").click()
    page.get_by_text("Editing the last motion of this session").wait_for()
    page.locator("#edit-prompt textarea").fill("a person raises both hands.")
    page.locator("#edit").click()
    page.get_by_text("the session's last motion (“a person walks forward.”): 1–2 s "
                     "regenerated").wait_for()

    table = tmp_path / "table.npy"
    np.save(table, np.zeros((4, 5), np.float32))
    page.locator("#upload input[type=file]").set_input_files(str(table))
    page.locator("#upload", has_text="table.npy").wait_for()
    page.locator("#edit").click()
    page.get_by_text("table.npy: shape (4, 5); expected t2m features (T, 263)").wait_for()
