"""End to end in headless Chromium (Debian's /usr/bin/chromium, driven by Playwright): the
page shows frames, answers a question with its bars, and the answer appears in the log."""

import socket
import threading
import time
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
pytest.importorskip("playwright.sync_api")
pytest.importorskip("uvicorn")
pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="apt-get install chromium")



def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory, checkpoint):
    import uvicorn

    from whydrive.serve.app import create_app

    root = tmp_path_factory.mktemp("browser")
    app = create_app("expert", checkpoint, "town01", root / "f.db",
                     width=320, height=240)
    port = _free_port()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 60
    while not srv.started and time.monotonic() < deadline:
        time.sleep(0.1)
    assert srv.started
    yield f"http://127.0.0.1:{port}"
    srv.should_exit = True
    t.join(timeout=20)


def test_page_shows_frames_answers_and_logs(server):
    from playwright.sync_api import expect, sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                    args=["--headless", "--no-sandbox", "--disable-gpu",
                                          "--disable-background-networking"])
        page = browser.new_page()
        page.goto(server)
        page.wait_for_function("parseInt(document.getElementById('frames').textContent) >= 5",
                               timeout=20_000)
        t0, n0 = time.monotonic(), int(page.text_content("#frames"))
        page.wait_for_timeout(2000)
        fps = (int(page.text_content("#frames")) - n0) / (time.monotonic() - t0)
        assert fps >= 5, fps  # >= 10 on an idle machine; the bar is checked in test_serve
        expect(page.locator("#camera")).to_have_attribute("src", __import__("re").compile(
            "^blob:"))
        page.fill("#question", "What is the road ahead like?")
        page.click("#ask button[type=submit]")
        expect(page.locator("#answer")).to_be_visible(timeout=20_000)
        assert page.locator("#bars .bar").count() == 5
        answer = page.text_content("#answer-text")
        assert answer
        assert page.text_content("#answer-action") in (
            "go_straight", "turn_left", "turn_right", "turn_left_at_junction",
            "turn_right_at_junction")
        row = page.locator("#log tr", has_text="What is the road ahead like?")
        # 30 s: with four CPU-bound jobs on this machine's two cores the page polled the log
        # too slowly for 10 s once (the dashboard ran at 4 frames/s).
        expect(row.first).to_be_visible(timeout=30_000)
        expect(row.first).to_contain_text(answer)
        page.click(".suggest >> nth=0")
        expect(page.locator("#log tr", has_text="Why is the car doing this?").first
               ).to_be_visible(timeout=30_000)
        browser.close()


def test_load_client_gets_answers_from_the_live_server(server):
    """benchmarks/serve_load.py's client, briefly, against a real uvicorn server."""
    import asyncio

    from whydrive.serve.load import run_load

    res = asyncio.run(run_load(server, clients=3, duration_s=2.0))
    assert res["errors"] == 0, res["first_errors"]
    assert res["requests"] >= 3
    assert 0 < res["latency_ms_p50"] <= res["latency_ms_p95"] <= res["latency_ms_max"]
