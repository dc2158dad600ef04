"""The web page in headless Chromium (Selenium), served by `egoavatar stack up` with the real stages: upload the
sample with progress, wait for the job, play the result and check the player shows the rendered avatar; watch
a live headset session and orbit its camera with the mouse. Screenshots go to docs/media/."""

from __future__ import annotations

import os
import secrets
import shutil
import tempfile
import threading
import time
from pathlib import Path

import pytest
import redis
from gateway_harness import stack_process

from clients.headset import stream
from egoavatar.cli.stack import redis_process

webdriver = pytest.importorskip("selenium.webdriver", reason="pip install selenium (make setup)")
from selenium.webdriver.chrome.options import Options  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
# screenshots refresh the committed ones only on request (EGOAVATAR_UPDATE_MEDIA=1); else a temp dir
MEDIA = ROOT / "docs" / "media" if os.environ.get("EGOAVATAR_UPDATE_MEDIA") == "1" else Path(tempfile.mkdtemp())
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
A = "tokA-test-0001"
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not (CHROMIUM and DRIVER), reason="apt-get install chromium chromium-driver (make setup)")]


@pytest.fixture(scope="module")
def gw(tmp_path_factory):
    """The whole topology with the committed S1 models; our own Redis, so the test can read the viewer camera."""
    with redis_process(secrets.token_hex(12)) as redis_url, \
            stack_process(tmp_path_factory.mktemp("logs"), {"tenantA": A}, redis_url=redis_url,
                          env={"EGOAVATAR_LIVE_DRAIN_S": "30"}) as s:
        yield s


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    opts = Options()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", "--window-size=1400,1100",
                 f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


def log_tails(logs: Path, lines: int = 15) -> str:
    """The last lines of every service log (what a failed job's assertion shows)."""
    return "\n".join(f"--- {p.name}\n" + "\n".join(p.read_text(errors="replace").splitlines()[-lines:])
                     for p in sorted(logs.glob("*")) if p.is_file())


def js(driver, script: str, *args):
    return driver.execute_script(script, *args)


# the fraction of an element's pixels brighter than the black background, drawn through a canvas
COVERAGE = """const el = arguments[0], w = el.videoWidth || el.naturalWidth, h = el.videoHeight || el.naturalHeight;
const c = document.createElement("canvas"); c.width = w; c.height = h;
const g = c.getContext("2d"); g.drawImage(el, 0, 0);
const px = g.getImageData(0, 0, w, h).data; let n = 0;
for (let i = 0; i < px.length; i += 4) if (Math.max(px[i], px[i + 1], px[i + 2]) > 40) n++;
return n / (w * h);"""


def test_upload_progress_and_player(gw, browser):
    d = browser
    d.get(gw.url)
    d.find_element(By.ID, "token").send_keys(A)
    d.find_element(By.CSS_SELECTOR, "#token-form button").click()
    WebDriverWait(d, 20).until(lambda d: d.find_element(By.ID, "token-state").text == "ok")
    options = [o.text for o in d.find_elements(By.CSS_SELECTOR, "#avatar option")]
    assert options == ["s1", "s2", "s3"]
    d.find_element(By.ID, "video").send_keys(str(SAMPLE / "ego.mp4"))
    d.find_element(By.ID, "head_pose").send_keys(str(SAMPLE / "head_pose.csv"))
    d.find_element(By.ID, "upload-button").click()
    WebDriverWait(d, 900).until(lambda d: d.find_element(By.ID, "job-status").get_attribute("data-state") in ("done", "failed"))
    status = d.find_element(By.ID, "job-status").text
    assert d.find_element(By.ID, "job-status").get_attribute("data-state") == "done", f"{status}\n{log_tails(gw.logs)}"
    assert "300/300 frames" in status and "frames/s" in status
    assert float(d.find_element(By.ID, "upload-progress").get_attribute("value")) == 100
    assert float(d.find_element(By.ID, "job-progress").get_attribute("value")) == 100
    player = d.find_element(By.ID, "player")
    WebDriverWait(d, 30).until(lambda d: js(d, "return arguments[0].readyState", player) >= 2)
    duration, width, height = js(d, "const v = arguments[0]; return [v.duration, v.videoWidth, v.videoHeight]", player)
    assert abs(duration - 12.0) < 0.2 and (width, height) == (256, 256)  # 300 frames at 25 fps, the front view
    js(d, "arguments[0].pause(); arguments[0].currentTime = 6.0", player)
    WebDriverWait(d, 10).until(lambda d: js(d, "return !arguments[0].seeking && arguments[0].readyState >= 2", player))
    time.sleep(0.5)  # let the player draw the frame before the screenshot
    covered = js(d, COVERAGE, player)
    assert 0.01 < covered < 0.6, covered  # the rendered avatar on black, not an empty or uniform frame
    assert len(d.find_elements(By.CSS_SELECTOR, "#downloads a")) == 4
    MEDIA.mkdir(parents=True, exist_ok=True)
    d.save_screenshot(str(MEDIA / "gateway_web.png"))


def test_live_viewer_with_mouse_orbit(gw, browser):
    d = browser
    if not d.current_url.startswith(gw.url):
        d.get(gw.url)
    done: dict = {}
    t = threading.Thread(target=lambda: done.update(stats=stream(gw.grpc_target, A, SAMPLE / "ego.mp4", max_frames=300,
                                                                views=("front",))))
    t.start()
    deadline = time.monotonic() + 20
    while not js(d, "return document.querySelector('#sessions [data-watch]') !== null"):
        assert time.monotonic() < deadline, "the session never showed up"
        d.find_element(By.ID, "refresh-sessions").click()
        time.sleep(0.3)
    time.sleep(0.3)  # let a refresh in flight re-render the table before clicking in it
    sid = js(d, "const b = document.querySelector('#sessions [data-watch]'); b.click(); return b.dataset.watch")
    frames = lambda d: int(d.find_element(By.ID, "live-frame").get_attribute("data-frames") or 0)  # noqa: E731
    WebDriverWait(d, 20).until(lambda d: frames(d) >= 5)
    view = d.find_element(By.ID, "live-view")
    ActionChains(d).move_to_element(view).click_and_hold().move_by_offset(120, 20).move_by_offset(60, 0).release().perform()
    r = redis.Redis.from_url(gw.redis_url)
    deadline = time.monotonic() + 10
    while (orbit := r.get(f"ea:gw:viewer:{sid}")) is None:
        assert time.monotonic() < deadline, "the orbit never reached the session"
        time.sleep(0.1)
    azimuth = float(orbit.decode().split(",")[0])
    assert abs(azimuth) > 0.5  # dragging 180 px turned the camera
    WebDriverWait(d, 20).until(lambda d: d.find_element(By.ID, "live-frame").get_attribute("data-view") == "viewer")
    seen = frames(d)
    time.sleep(1.0)
    assert frames(d) > seen  # frames keep coming after the orbit
    assert "frame" in d.find_element(By.ID, "live-status").text
    assert 0.01 < js(d, COVERAGE, d.find_element(By.ID, "live-frame")) < 0.6  # the avatar, seen by the orbit camera
    d.save_screenshot(str(MEDIA / "gateway_live.png"))
    t.join(120)
    assert done["stats"].views["viewer"] > 0  # the headset's results now carry the viewer's camera
