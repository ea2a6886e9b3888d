"""End to end in Debian's Chromium (driven by Playwright, never `playwright install`):
answer 5 queries by keyboard and 5 by clicking, see both videos play, kill the server
with SIGKILL, restart it on the same store and find the same 10 answers and posterior.

Skips cleanly without /usr/bin/chromium or the playwright package."""

from __future__ import annotations

import shutil

import pytest

from apphelpers import free_port, server_args, start_server

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--disable-quic"]

pytestmark = pytest.mark.slow

PLAYING = """() => ['left', 'right'].every((s) => {
  const v = document.querySelector(`[data-testid=segment-${s}]`);
  return v && v.tagName === 'VIDEO' && !v.paused && v.currentTime > 0 && v.readyState >= 2;
})"""
STATE = "async () => (await fetch('/api/state?annotator=web')).json()"


@pytest.fixture(scope="module")
def browser():
    if not shutil.which("chromium") and not __import__("os").path.exists(CHROMIUM):
        pytest.skip("Debian's chromium is not installed (apt-get install -y chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        yield b
        b.close()


def test_answer_in_the_browser_kill_restart_and_continue(browser, cheetah_file, server_env, tmp_path):
    port = free_port()
    args = server_args(cheetah_file, tmp_path / "web.db", "--annotator", "web", "--media-dir", str(tmp_path / "media"))
    env = server_env
    server = start_server(args, port, env)
    try:
        page = browser.new_page()
        page.goto(f"http://127.0.0.1:{port}/")
        progress = page.get_by_test_id("progress")
        progress.wait_for()
        assert progress.inner_text() == "0 / 15"
        page.wait_for_function(PLAYING, timeout=90_000)

        def answered(n):
            page.wait_for_function(f"() => document.querySelector('[data-testid=progress]').textContent === '{n} / 15'")
            page.wait_for_selector("button[data-answer=left]:not([disabled])", timeout=90_000)

        for i, key in enumerate(["ArrowLeft", "ArrowRight", "ArrowUp", "ArrowLeft", "ArrowDown"]):
            page.keyboard.press(key)
            answered(i + 1)
        for i, which in enumerate(["right", "left", "equal", "right", "left"]):
            page.click(f"button[data-answer={which}]")
            answered(6 + i)
        assert progress.inner_text() == "10 / 15"
        page.wait_for_function(PLAYING, timeout=90_000)
        before = page.evaluate(STATE)
        assert before["num_answers"] == 10 and before["posterior_digest"]
        assert "The model had given the left one" in page.inner_text("#last")

        server.kill()  # SIGKILL: no shutdown code runs
        server.wait(30)
        server = start_server(args, port, env)
        page.reload()
        page.wait_for_function("() => document.querySelector('[data-testid=progress]').textContent === '10 / 15'", timeout=90_000)
        after = page.evaluate(STATE)
        assert after["num_answers"] == 10 and after["posterior_digest"] == before["posterior_digest"]
        page.wait_for_function(PLAYING, timeout=90_000)
        page.close()
    finally:
        server.kill()
        server.wait(30)
