"""Screenshot of the live map during a run: headless Chromium (Debian's ``chromium`` and
``chromium-driver``, through selenium) opens ``/ui`` and saves the page once it shows
``--points`` fixes of live sessions.

    .venv/bin/hynn serve --models models --port 8000 &
    .venv/bin/hynn simulate --cases TC3 --antennas 16 --noise low --kalman tuned --pace 2 &
    .venv/bin/hynn simulate --cases TC2 --antennas 8 --noise none --kalman tuned --pace 2 &
    .venv/bin/python docs/screenshot_live_map.py --url http://127.0.0.1:8000 --points 250

The page must be open while the robots move: it draws what the feed sent since it connected
(and, for a session already running, the last rows its trail holds).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the service")
    p.add_argument("--points", type=int, default=250, help="fixes on the map before the shot")
    p.add_argument("--timeout", type=float, default=120.0, help="give up after this many s")
    p.add_argument("--fit", action="store_true", help="zoom to the robots")
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("live-map.png"))
    p.add_argument("--size", default="1500,1000", help="window width,height in pixels")
    args = p.parse_args()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--hide-scrollbars",
        f"--window-size={args.size}",
    ):
        options.add_argument(flag)
    driver_path = shutil.which("chromedriver") or "/usr/bin/chromedriver"
    driver = webdriver.Chrome(options=options, service=Service(executable_path=driver_path))
    try:
        driver.get(args.url.rstrip("/") + "/ui" + ("?fit=1" if args.fit else ""))
        counters = driver.find_element(By.ID, "counters")
        deadline = time.monotonic() + args.timeout
        while int(counters.get_attribute("data-points") or 0) < args.points or not int(
            counters.get_attribute("data-sessions") or 0
        ):
            if time.monotonic() > deadline:
                raise SystemExit(
                    f"fewer than {args.points} fixes of live sessions after {args.timeout} s"
                )
            time.sleep(0.2)
        driver.save_screenshot(str(args.out))
    finally:
        driver.quit()
    print(f"wrote {args.out} ({args.out.stat().st_size / 1000:.0f} kB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
