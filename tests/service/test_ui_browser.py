"""The live map in a real browser: headless Chromium (Debian's ``chromium`` and
``chromium-driver``, driven by selenium with the driver's path given, so nothing is downloaded)
watches ``/ui`` of a live ``hynn serve`` while the simulator's HTTP client drives TC3, the
paper's route with a kidnapping, through a session; and on a server with API keys the page asks
for one and shows only that key's sessions."""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import numpy as np
import pytest

from csi.store import CsiStore
from simulator_client.client import KalmanSpec, LocateClient
from simulator_client.csi_source import open_source, route_frames
from simulator_client.experiment import arena_polygon
from simulator_client.route import simulate
from simulator_client.world import load_case
from tests.conftest import eventually, need
from tests.service.conftest import Server, ServerFactory

pytestmark = pytest.mark.slow
T = TypeVar("T")

#: The 16-antenna k-NN bundle: its fixes agree closely enough for the filter to re-localise
#: after TC3's kidnapping (the 8-antenna one's scatter more than its R says: the gate only
#: slides the track over).
KNN16 = "ula-16-knn"
#: The page's first session colour (map.js COLOURS[0]) as RGB, to find its marks on the canvas.
FIRST_COLOUR = (0x1F, 0x77, 0xB4)
TABLE = """
return [...document.querySelectorAll("#sessions tbody tr")].map((tr) => ({
  ...tr.dataset, cells: [...tr.cells].map((td) => td.textContent),
}));
"""
MODELS = """
return [...document.querySelectorAll("#models tbody tr")].map((tr) => ({
  ...tr.dataset, cells: [...tr.cells].map((td) => td.textContent),
  colour: getComputedStyle(tr.cells[0]).color,
}));
"""
COUNT_COLOUR = """
const [r, g, b] = arguments[0];
const c = document.getElementById("map");
const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
let n = 0;
for (let i = 0; i < d.length; i += 4)
  if (Math.abs(d[i] - r) + Math.abs(d[i + 1] - g) + Math.abs(d[i + 2] - b) < 90 && d[i + 3] > 100)
    n++;
return n;
"""


def _browser_paths() -> tuple[str, str]:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    need(
        chromium is not None and driver is not None,
        "chromium and chromium-driver (apt-get install chromium chromium-driver)",
    )
    assert chromium is not None and driver is not None
    return chromium, driver


@pytest.fixture
def browser() -> Iterator[Any]:
    """Headless Chromium through Debian's chromedriver (selenium-manager never runs)."""
    chromium, driver_path = _browser_paths()
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        need(False, "selenium (the dev extra: pip install -e '.[dev]')")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"):
        options.add_argument(flag)
    options.add_argument("--window-size=1500,1000")
    driver = webdriver.Chrome(options=options, service=Service(executable_path=driver_path))
    driver.set_page_load_timeout(20)
    try:
        yield driver
    finally:
        driver.quit()


def wait_for(what: str, check: Callable[[], T | None]) -> T:
    """``eventually`` at the page's pace: it redraws every 0.1 s."""
    return eventually(check, timeout_s=15.0, what=f"the page showing {what}", interval_s=0.1)


def test_live_map_shows_a_robot_moving_and_its_kidnapping(
    server: Server, browser: Any, tiny_store: CsiStore
) -> None:
    from selenium.webdriver.common.by import By

    case = load_case("TC3")
    setup = open_source("channel", tiny_store.path)
    frames = route_frames(simulate(case), setup.source, 16, None, 5.0, np.random.default_rng(0))
    assert case.kidnap_t_s is not None
    kidnap = int(np.searchsorted(frames.t_s, case.kidnap_t_s))

    browser.get(f"{server.url}/ui?interval=0.1")
    wait_for(
        "the feed connected",
        lambda: browser.find_element(By.ID, "status").get_attribute("data-state") == "live",
    )

    def counters() -> dict[str, Any]:
        return dict(
            browser.execute_script('return {...document.getElementById("counters").dataset};')
        )

    def row() -> dict[str, Any]:
        """The table's one row as the page shows it now, read in one go (the page redraws
        it), or {} while the table has not exactly one row."""
        rows = browser.execute_script(TABLE)
        return dict(rows[0]) if len(rows) == 1 else {}

    def number(values: dict[str, Any], name: str) -> float:
        return float(values.get(name, "nan"))

    with LocateClient(server.url) as client:
        session = client.create_session(
            16,
            KalmanSpec.named("tuned"),
            model=KNN16,
            initial_pose=(case.start.x, case.start.y),
            area=arena_polygon(case),
        )
        wait_for("the new session", lambda: row().get("sessionId") == session)
        assert row()["cells"][2] == KNN16

        for i in range(kidnap):  # before the kidnapping: the track grows, smoothly
            client.locate(frames.features[i], float(frames.t_s[i]), session)
            time.sleep(0.01)
        wait_for("every fix before the kidnapping", lambda: number(row(), "points") == kidnap)
        before_step = number(row(), "maxStep")
        assert before_step < 0.25, "no jump yet"
        assert number(counters(), "relocalisations") == 0
        ink_before = browser.execute_script(COUNT_COLOUR, FIRST_COLOUR)
        assert ink_before > 200, "the track is drawn in the session's colour"

        for i in range(kidnap, len(frames)):  # the robot is carried off, then moves on
            client.locate(frames.features[i], float(frames.t_s[i]), session)
            time.sleep(0.01)
        wait_for("every fix", lambda: number(row(), "points") == len(frames))
        wait_for("a re-localisation", lambda: number(counters(), "relocalisations") >= 1)
        jump = float(np.hypot(*(frames.xy_m[kidnap] - frames.xy_m[kidnap - 1])))
        assert number(row(), "maxStep") > 0.5 * jump > 0.25, "the kidnapping shows as a jump"
        assert number(row(), "relocalised") >= 1 and number(row(), "frames") == len(frames)
        cells = row()["cells"]
        assert int(cells[5]) >= 1  # the service's own count of re-localisations
        assert float(cells[6]) > 0 and float(cells[7]) > 0  # rate and latency
        assert browser.execute_script(COUNT_COLOUR, FIRST_COLOUR) > ink_before  # it grew
        health = wait_for("the model's health", lambda: _health_row(browser, KNN16))
        (served,) = (m for m in client.models() if m["model_id"] == KNN16 and m["current"])
        assert health["model"] == f"{KNN16}@{served['version']}"
        assert int(health["fixes"]) > 0 and float(health["meanNis"]) > 0
        assert 0 < float(health["inside"]) <= 1
        # the service's verdict, marked in red when it drifts
        verdict = served["live_calibration"]["verdict"]
        assert health["verdict"] == verdict
        assert (health["colour"] == "rgb(170, 51, 51)") == (verdict == "drifting")
        if os.environ.get("HYNN_UI_SCREENSHOT"):
            browser.save_screenshot(os.environ["HYNN_UI_SCREENSHOT"])

        client.delete_session(session)
        wait_for("the session ended", lambda: row().get("state") == "ended")
        assert number(counters(), "sessions") == 0


def test_live_map_draws_an_mcl_sessions_cloud(
    server: Server, browser: Any, tiny_store: CsiStore
) -> None:
    """A particle filter's session: the page holds the 64 points of its latest cloud and draws
    them (more of the session's colour on the canvas than its track alone)."""
    from selenium.webdriver.common.by import By

    case = load_case("TC1")
    setup = open_source("channel", tiny_store.path)
    frames = route_frames(simulate(case), setup.source, 16, None, 5.0, np.random.default_rng(1))
    browser.get(f"{server.url}/ui?interval=0.1")
    wait_for(
        "the feed connected",
        lambda: browser.find_element(By.ID, "status").get_attribute("data-state") == "live",
    )
    with LocateClient(server.url) as client:
        session = client.create_session(16, KalmanSpec.named("mcl"), model=KNN16)
        for i in range(12):
            client.locate(frames.features[i], float(frames.t_s[i]), session)

        def rows() -> list[dict[str, Any]]:
            return [r for r in browser.execute_script(TABLE) if r.get("sessionId") == session]

        wait_for(
            "every fix and the cloud's points",
            lambda: rows() and rows()[0].get("points") == "12" and rows()[0].get("cloud") == "64",
        )
        assert browser.execute_script(COUNT_COLOUR, FIRST_COLOUR) > 0
        client.delete_session(session)


def _health_row(browser: Any, model_id: str, live: bool = True) -> dict[str, Any] | None:
    """The model health table's row of ``model_id`` (``live``: once it has live figures)."""
    for row in browser.execute_script(MODELS):
        if str(row.get("model", "")).startswith(f"{model_id}@") and (row.get("fixes") or not live):
            return dict(row)
    return None


def test_the_page_asks_for_a_key_and_shows_only_that_keys_sessions(
    server_factory: ServerFactory, browser: Any
) -> None:
    from selenium.webdriver.common.by import By

    server = server_factory(api_keys=["alpha", "beta"])
    browser.get(f"{server.url}/ui?interval=0.1")
    status = browser.find_element(By.ID, "status")
    wait_for("the key form", lambda: status.get_attribute("data-state") == "key")
    field = browser.find_element(By.ID, "api-key")
    field.send_keys("gamma\n")
    wait_for("the wrong key refused", lambda: status.text == "wrong API key")
    field.clear()
    field.send_keys("alpha\n")
    wait_for("the feed connected", lambda: status.get_attribute("data-state") == "live")
    frame = np.zeros(16 * 200, dtype=np.float32)
    sessions = {}
    for key in ("alpha", "beta"):
        with LocateClient(server.url, api_key=key) as client:
            sessions[key] = client.create_session(16, KalmanSpec.named("tuned"), model=KNN16)
            client.locate(frame, 0.0, sessions[key])
    wait_for(
        "alpha's session",
        lambda: [r.get("sessionId") for r in browser.execute_script(TABLE)] == [sessions["alpha"]],
    )
    with LocateClient(server.url, api_key="alpha") as client:
        client.locate(frame, 1.0, sessions["alpha"])

    def after_alphas_second_frame() -> list[dict[str, Any]] | None:
        rows: list[dict[str, Any]] = browser.execute_script(TABLE)
        seen = any(r.get("sessionId") == sessions["alpha"] and r.get("frames") == "2" for r in rows)
        return rows if seen else None

    # a poll that came after beta's session existed still shows alpha's alone
    rows = wait_for("alpha's second frame", after_alphas_second_frame)
    assert [r.get("sessionId") for r in rows] == [sessions["alpha"]]
    # GET /models with the key the page was given: the model in view has its health row
    wait_for("the model's health", lambda: _health_row(browser, KNN16, live=False))
