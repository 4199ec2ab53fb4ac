"""How fast ``hew view`` opens and how fast a blendshape slider's change shows, in a headless
Chromium (Debian's ``chromium`` + ``chromium-driver``; software WebGL where there is no GPU).

    python bench/view.py /tmp/view_demo --changes 10 --json out.json

Times, each from one ``hew view`` process started here:
- ``url_s``: the process start until it prints its URL (Python imports, the source loaded, the
  server up);
- ``page_s``: the process start until the page has drawn the head (Chromium started and the
  page loaded in between, as a user's browser would be already running: ``browser_s`` is
  subtracted and reported apart);
- per slider change (``jawOpen`` set by the page's own slider, alternately to 1 and 0 with the
  keyboard): ``server_ms``, the viewer's update (posing, normals, the GLB; measured in the
  process and printed to stderr by ``HEW_VIEW_TIMING=1``), and ``shown_ms``, the key press until
  a screenshot of the canvas differs (an upper bound: a screenshot also waits for a frame;
  ``screenshot_ms`` is what one costs with nothing changing, ``frame_ms`` the page's own
  interval between animation frames).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np


def _shot(driver) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"),
                      dtype=np.int16)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("source", help="run folder or mesh file with a jawOpen morph target")
    ap.add_argument("--changes", type=int, default=10, help="slider changes to time (10)")
    ap.add_argument("--size", default="1200,700", help="browser window (1200,700)")
    ap.add_argument("--json", help="write the numbers here")
    args = ap.parse_args()
    chromium, driver_path = shutil.which("chromium"), shutil.which("chromedriver")
    if chromium is None or driver_path is None:
        print("needs chromium and chromedriver: apt-get install -y chromium chromium-driver",
              file=sys.stderr)
        return 2
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                f"--window-size={args.size}", "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader"):
        options.add_argument(arg)
    t0 = time.perf_counter()
    driver = webdriver.Chrome(service=Service(driver_path), options=options)
    driver.get("about:blank")
    browser_s = time.perf_counter() - t0
    env = dict(os.environ, PYTHONUNBUFFERED="1", HEW_VIEW_TIMING="1")
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "hew", "view", args.source, "--port",
                             str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    report: dict = {"source": args.source, "browser_s": browser_s}
    try:
        url = None
        for line in proc.stdout:
            if "Ctrl-C" in line:
                url = line.split()[2]  # "hew view: URL (Ctrl-C ...": the port bound
                break
        if url is None:
            raise SystemExit(f"hew view did not start: {proc.stderr.read()}")
        report["url_s"] = time.perf_counter() - t0
        driver.get(url)
        height, width = _shot(driver).shape[:2]
        region = (slice(height // 4, height), slice(width // 4, width // 2 + width // 8))
        while True:  # the head drawn: the middle of the canvas is no longer background
            image = _shot(driver)
            centre = image[region]
            if (np.abs(centre - image[height // 2, 4]).max(2) > 20).mean() > 0.2:
                break
            if time.perf_counter() - t0 > 120:
                raise SystemExit("the head was not drawn within 120 s")
        report["page_s"] = time.perf_counter() - t0
        label = driver.find_element(By.XPATH, "//label[text()='jawOpen']")
        thumb = driver.find_element(By.CSS_SELECTOR,
                                    f"[id='{label.get_attribute('for')}'] [role=slider]")
        time.sleep(1.0)
        idle = []  # what one screenshot costs with nothing changing (software WebGL)
        for _ in range(3):
            start = time.perf_counter()
            _shot(driver)
            idle.append((time.perf_counter() - start) * 1e3)
        report["screenshot_ms"] = idle
        # the page's own frame interval (requestAnimationFrame), screenshots not involved: no
        # change can show faster than one frame
        driver.set_script_timeout(60)
        report["frame_ms"] = driver.execute_async_script("""
            const done = arguments[arguments.length - 1], t = [];
            function tick(now) { t.push(now); if (t.length < 11) requestAnimationFrame(tick);
                                 else done(t.slice(1).map((x, i) => x - t[i])); }
            requestAnimationFrame(tick);""")
        shown = []
        for i in range(args.changes):
            before = _shot(driver)[region]
            start = time.perf_counter()
            thumb.send_keys(Keys.END if i % 2 == 0 else Keys.HOME)
            while (np.abs(_shot(driver)[region] - before).max(2) > 30).sum() < 200:
                if time.perf_counter() - start > 30:
                    raise SystemExit("a slider change did not show within 30 s")
            shown.append((time.perf_counter() - start) * 1e3)
            time.sleep(0.5)
        report["shown_ms"] = shown
    finally:
        driver.quit()
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
    server = [float(line.split()[-2]) for line in proc.stderr.read().splitlines()
              if line.startswith("hew view: update")]
    report["server_ms"] = server
    for key in ("shown_ms", "server_ms", "screenshot_ms", "frame_ms"):
        if report[key]:
            report[key + "_median"] = float(np.median(report[key]))
    print(json.dumps(report, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
