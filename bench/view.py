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
  interval between animation frames); ``long_frames_ms``: per change, the page's animation
  frames that took over 50 ms (the page busy: the GLB's parse, the texture's upload, software
  WebGL's drawing), whose sum is the browser's part of ``shown_ms``; ``drawn_ms``, measured in
  the page without screenshots: the key press (a keydown listener) until the end of the first
  render call (three.js' devtools hook wraps the renderer) that draws a head mesh not drawn
  before the key press (the new pose, parsed), and ``drawn_gpu_ms`` until the GPU finished that
  frame (a WebGL2 fence after it; in software WebGL the drawing happens there, not in the call,
  whose own time is ``render_ms``).

``--checkout DIR`` (repeatable) times ``hew view`` from other checkouts of hew (another
commit, e.g. ``git worktree add /tmp/before COMMIT``) in the same run and browser, one after
another, so that before and after are measured side by side on the same load.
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


def _measure(driver, args, port: int, checkout: str | None) -> dict:
    """One ``hew view`` process (from ``checkout``, else this one) timed in ``driver``."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    env = dict(os.environ, PYTHONUNBUFFERED="1", HEW_VIEW_TIMING="1")
    cwd = None
    if checkout is not None:  # its hew first on the path; run from there as a user would
        cwd = os.path.abspath(checkout)
        env["PYTHONPATH"] = cwd + os.pathsep + env.get("PYTHONPATH", "")
    commit = subprocess.run(["git", "-C", cwd or os.getcwd(), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip()
    driver.get("about:blank")
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "hew", "view", os.path.abspath(args.source),
                             "--port", str(port)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
    report: dict = {"source": args.source, "checkout": checkout or os.getcwd(),
                    "commit": commit or None}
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
        if args.shots:  # the picture each checkout draws, to compare by eye
            from PIL import Image

            time.sleep(2.0)
            name = os.path.basename(os.path.abspath(checkout or os.getcwd()))
            os.makedirs(args.shots, exist_ok=True)
            Image.fromarray(_shot(driver).astype(np.uint8)).save(
                os.path.join(args.shots, f"{name}.png"))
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
        shown, long_frames, drawn = [], [], []
        for i in range(args.changes):
            before = _shot(driver)[region]
            driver.execute_script(FRAMES_START)
            start = time.perf_counter()
            thumb.send_keys(Keys.END if i % 2 == 0 else Keys.HOME)
            while (np.abs(_shot(driver)[region] - before).max(2) > 30).sum() < 200:
                if time.perf_counter() - start > 30:
                    raise SystemExit("a slider change did not show within 30 s")
            shown.append((time.perf_counter() - start) * 1e3)
            time.sleep(2.0)  # the change's frames all drawn
            long_frames.append(driver.execute_script(FRAMES_READ))
            drawn.append(driver.execute_script(DRAWN_READ) or [None, None])
        report["shown_ms"] = shown
        report["drawn_ms"] = [d[0] for d in drawn]
        report["drawn_gpu_ms"] = [d[1] for d in drawn]
        report["render_ms"] = driver.execute_script("return window.__hewRenderMs")
        report["long_frames_ms"] = long_frames
        report["long_frames_sum_ms"] = [round(sum(f), 1) for f in long_frames]
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:  # a loaded machine: the numbers are taken already
            proc.kill()
            proc.wait()
    server = [float(line.split()[-2]) for line in proc.stderr.read().splitlines()
              if line.startswith("hew view: update")]
    report["server_ms"] = server
    for key in ("shown_ms", "drawn_ms", "drawn_gpu_ms", "render_ms", "server_ms",
                "screenshot_ms", "frame_ms", "long_frames_sum_ms"):
        if report.get(key) and None not in report[key]:
            report[key + "_median"] = float(np.median(report[key]))
    return report


# the page's renders (three.js announces its renderer to window.__THREE_DEVTOOLS__ when one
# exists): for each, when it ended and the ids of the head-sized meshes it drew; the key presses
RENDER_HOOK = """
window.__hewRenders = []; window.__hewRenderMs = []; window.__hewKey = null;
document.addEventListener("keydown", () => { window.__hewKey = performance.now(); }, true);
window.__THREE_DEVTOOLS__ = new EventTarget();
window.__THREE_DEVTOOLS__.addEventListener("observe", (event) => {
  const r = event.detail;
  if (!r || !r.isWebGLRenderer || r.__hewTimed) return;
  r.__hewTimed = true;
  const render = r.render;
  r.render = function (scene, camera) {
    const t = performance.now();
    render.call(this, scene, camera);
    if (this.getRenderTarget() !== null) return;
    const end = performance.now(), ids = [];
    scene.traverse((o) => { if (o.isMesh && o.geometry.attributes.position.count > 1000)
                              ids.push(o.geometry.uuid); });
    const entry = [end, ids, null];
    window.__hewRenders.push(entry);
    window.__hewRenderMs.push(Math.round(end - t));
    if (window.__hewRenders.length > 2000) window.__hewRenders.shift();
    // when the GPU (software WebGL's own threads) has finished the frame: a fence, polled
    const gl = this.getContext();
    if (gl.fenceSync) {
      pending.push([entry, gl.fenceSync(gl.SYNC_GPU_COMMANDS_COMPLETE, 0)]);
      gl.flush();
      if (!poller) poller = setInterval(() => {
        for (let i = pending.length - 1; i >= 0; i--) {
          if (gl.getSyncParameter(pending[i][1], gl.SYNC_STATUS) === gl.SIGNALED) {
            pending[i][0][2] = performance.now();
            gl.deleteSync(pending[i][1]);
            pending.splice(i, 1);
          }
        }
      }, 2);
    }
  };
  const pending = []; let poller = null;
});
"""
# ms from the last key press to the first render drawing a head mesh new since it: [its
# render call ended, the GPU finished drawing it]
DRAWN_READ = """
const key = window.__hewKey, renders = window.__hewRenders;
const before = renders.filter((r) => r[0] <= key);
const old = new Set(before.length ? before[before.length - 1][1] : []);
const first = renders.find((r) => r[0] > key && r[1].some((id) => !old.has(id)));
return first ? [Math.round(first[0] - key), first[2] && Math.round(first[2] - key)] : null;"""

# animation frames of the page after a change: those over 50 ms are the page at work
FRAMES_START = """window.__hewFrames = []; const tick = (now) => { window.__hewFrames.push(now);
    if (window.__hewFrames.length < 5000) requestAnimationFrame(tick); };
    requestAnimationFrame(tick);"""
FRAMES_READ = """const f = window.__hewFrames; window.__hewFrames = [];
    return f.slice(1).map((x, i) => Math.round(x - f[i])).filter((g) => g > 50);"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("source", help="run folder or mesh file with a jawOpen morph target")
    ap.add_argument("--changes", type=int, default=10, help="slider changes to time (10)")
    ap.add_argument("--size", default="1200,700", help="browser window (1200,700)")
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument("--shots", metavar="DIR",
                    help="save each checkout's neutral head as DIR/<checkout folder>.png")
    ap.add_argument("--checkout", action="append", default=[], metavar="DIR",
                    help="also time hew view from this checkout of hew, in the same browser")
    args = ap.parse_args()
    chromium, driver_path = shutil.which("chromium"), shutil.which("chromedriver")
    if chromium is None or driver_path is None:
        print("needs chromium and chromedriver: apt-get install -y chromium chromium-driver",
              file=sys.stderr)
        return 2
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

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
    driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": RENDER_HOOK})
    driver.get("about:blank")
    browser_s = time.perf_counter() - t0
    reports = []
    try:
        for checkout in [None, *args.checkout]:
            report = _measure(driver, args, port, checkout)
            report["browser_s"] = browser_s
            reports.append(report)
    finally:
        driver.quit()
    report = reports[0] if len(reports) == 1 else {"runs": reports}
    print(json.dumps(report, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
